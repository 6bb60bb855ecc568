//! Settings of an [`HttpVlm`](crate::HttpVlm): a builder with `with_*` setters, filled from the
//! environment by [`HttpVlmBuilder::from_env`], checked once by [`HttpVlmBuilder::build`].

use std::fmt;
use std::time::Duration;

use ambres_core::{Error, Result};

use crate::images::ImageEncoding;
use crate::retry::RetryPolicy;
use crate::server::ServerKind;

/// The server's base URL: the OpenAI API root, e.g. `http://gpu-box:8000/v1`.
pub const ENV_BASE_URL: &str = "AMBRES_HTTP_BASE_URL";
/// The API key, sent as `Authorization: Bearer …`; optional (vLLM, llama-server and Ollama need none
/// unless started with one).
pub const ENV_API_KEY: &str = "AMBRES_HTTP_API_KEY";
/// The model name as the server knows it (vLLM: the `serve` argument). Optional: the first model the
/// server lists is used.
pub const ENV_MODEL: &str = "AMBRES_HTTP_MODEL";
/// Optional: `auto` (default), `openai`, `vllm`, `vllm-legacy`, `llama-server` or `ollama`.
pub const ENV_SERVER_KIND: &str = "AMBRES_HTTP_SERVER_KIND";
/// Optional: divide each image side by this factor before sending (default 1; the AmbRes reference
/// feeds Molmo images reduced 4×).
pub const ENV_IMAGE_DOWNSCALE: &str = "AMBRES_HTTP_IMAGE_DOWNSCALE";

/// An API key. Its `Debug` never shows it, and this crate never logs it nor puts it in an error.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

impl ApiKey {
    /// Wraps a key.
    pub fn new(key: impl Into<String>) -> Self {
        ApiKey(key.into())
    }

    pub(crate) fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

/// Builds an [`HttpVlm`](crate::HttpVlm). Every setting has a documented default except the base URL.
#[derive(Clone, Debug)]
pub struct HttpVlmBuilder {
    pub(crate) base_url: Option<String>,
    pub(crate) api_key: Option<ApiKey>,
    pub(crate) model: Option<String>,
    pub(crate) server_kind: Option<ServerKind>,
    pub(crate) logprobs: Option<bool>,
    pub(crate) connect_timeout: Duration,
    pub(crate) timeout: Duration,
    pub(crate) probe_timeout: Duration,
    pub(crate) retry: RetryPolicy,
    pub(crate) max_concurrent: usize,
    pub(crate) image_downscale: u32,
    pub(crate) image_encoding: ImageEncoding,
    pub(crate) image_input: bool,
    pub(crate) jitter_seed: u64,
}

impl Default for HttpVlmBuilder {
    fn default() -> Self {
        HttpVlmBuilder {
            base_url: None,
            api_key: None,
            model: None,
            server_kind: None,
            logprobs: None,
            connect_timeout: Duration::from_secs(10),
            timeout: Duration::from_secs(120),
            probe_timeout: Duration::from_secs(5),
            retry: RetryPolicy::default(),
            max_concurrent: 16,
            image_downscale: 1,
            image_encoding: ImageEncoding::Png,
            image_input: true,
            jitter_seed: std::process::id().into(),
        }
    }
}

impl HttpVlmBuilder {
    /// A builder with the defaults and no base URL.
    pub fn new() -> Self {
        HttpVlmBuilder::default()
    }

    /// A builder filled from [`ENV_BASE_URL`], [`ENV_API_KEY`], [`ENV_MODEL`], [`ENV_SERVER_KIND`] and
    /// [`ENV_IMAGE_DOWNSCALE`] (empty values count as unset); setters called afterwards override them.
    pub fn from_env() -> Result<Self> {
        HttpVlmBuilder::from_lookup(|name| std::env::var(name).ok())
    }

    /// Like [`HttpVlmBuilder::from_env`], reading variables through `lookup`.
    pub fn from_lookup(lookup: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let get = |name: &str| lookup(name).filter(|v| !v.trim().is_empty());
        let mut builder = HttpVlmBuilder {
            base_url: get(ENV_BASE_URL),
            api_key: get(ENV_API_KEY).map(|k| ApiKey::new(k.trim())),
            model: get(ENV_MODEL),
            ..HttpVlmBuilder::default()
        };
        if let Some(kind) = get(ENV_SERVER_KIND) {
            builder.server_kind = ServerKind::parse_setting(&kind)
                .map_err(|e| Error::config(format!("{ENV_SERVER_KIND}: {e}")))?;
        }
        if let Some(factor) = get(ENV_IMAGE_DOWNSCALE) {
            builder.image_downscale = factor.trim().parse().map_err(|_| {
                Error::config(format!(
                    "{ENV_IMAGE_DOWNSCALE} must be a whole number like 4, not {factor:?}"
                ))
            })?;
        }
        Ok(builder)
    }

    /// The server's OpenAI API root, e.g. `http://localhost:8000/v1`; a URL with an empty path gets `/v1`.
    pub fn with_base_url(mut self, url: impl Into<String>) -> Self {
        self.base_url = Some(url.into());
        self
    }

    /// The API key (default none).
    pub fn with_api_key(mut self, key: ApiKey) -> Self {
        self.api_key = Some(key);
        self
    }

    /// The model name (default: the first model the server lists).
    pub fn with_model(mut self, model: impl Into<String>) -> Self {
        self.model = Some(model.into());
        self
    }

    /// The server kind, or `None` to auto-detect (the default; see [`crate::server`]).
    pub fn with_server_kind(mut self, kind: Option<ServerKind>) -> Self {
        self.server_kind = kind;
        self
    }

    /// Whether the server gives top log-probabilities: `Some` says so, whatever the kind; `None` (the
    /// default) lets the configured or detected kind decide (see [`crate::server`]). Capabilities follow
    /// from it before any request, so a request for log-probabilities the server cannot give is
    /// `Error::Unsupported` before anything is sent.
    pub fn with_logprobs(mut self, gives: Option<bool>) -> Self {
        self.logprobs = gives;
        self
    }

    /// Limit on establishing a connection (default 10 s).
    pub fn with_connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }

    /// Limit on one whole attempt, connect to last byte (default 120 s).
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// Limit on each detection probe (default 5 s).
    pub fn with_probe_timeout(mut self, timeout: Duration) -> Self {
        self.probe_timeout = timeout;
        self
    }

    /// The retry policy (default [`RetryPolicy::default`]: 3 retries).
    pub fn with_retry(mut self, policy: RetryPolicy) -> Self {
        self.retry = policy;
        self
    }

    /// At most this many requests in flight from this client at once (default 16).
    pub fn with_max_concurrent(mut self, n: usize) -> Self {
        self.max_concurrent = n;
        self
    }

    /// Divide each image side by this factor before sending (default 1; the AmbRes reference uses 4).
    pub fn with_image_downscale(mut self, factor: u32) -> Self {
        self.image_downscale = factor;
        self
    }

    /// How images are encoded (default PNG).
    pub fn with_image_encoding(mut self, encoding: ImageEncoding) -> Self {
        self.image_encoding = encoding;
        self
    }

    /// Whether the served model takes images (default true). Set false for a text-only model: capabilities
    /// then say so (the roles can leave images out) and a request with images is `Error::Unsupported`
    /// before anything is sent.
    pub fn with_image_input(mut self, yes: bool) -> Self {
        self.image_input = yes;
        self
    }

    /// Seed of the retry jitter (default: the process id, so separate processes spread out).
    pub fn with_jitter_seed(mut self, seed: u64) -> Self {
        self.jitter_seed = seed;
        self
    }

    /// Checks the settings and builds the client. Nothing is sent until the first request.
    ///
    /// Capabilities come from the settings alone and never change: without a server kind, the first
    /// request detects the kind for the request form, but the client claims neither regexes nor
    /// log-probabilities (unless [`HttpVlmBuilder::with_logprobs`] says so), because it could not know
    /// them when asked. Use [`HttpVlmBuilder::connect`] to detect first.
    pub fn build(self) -> Result<crate::HttpVlm> {
        crate::HttpVlm::from_builder(self)
    }

    /// Checks the settings, builds the client and detects now what was not configured (the kind, the
    /// model, whether log-probabilities are given; [`crate::server`] lists the probes), so its
    /// capabilities say what this server can do from the start and never change. With the kind and the
    /// model configured, nothing is sent.
    ///
    /// Errors: the settings' `Error::Config`; a refused connection, a DNS failure or 401/403 while probing
    /// is `Error::Remote` (see [`crate::failure_kind`]); no model configured and none listed is
    /// `Error::Config`. Probes that are merely not decisive (404, a timeout) fall back to
    /// [`ServerKind::OpenAi`].
    pub async fn connect(self) -> Result<crate::HttpVlm> {
        crate::HttpVlm::connect(self).await
    }

    /// The checks of [`HttpVlmBuilder::build`] on everything but the URL.
    pub(crate) fn check(&self) -> Result<()> {
        if self.max_concurrent == 0 {
            return Err(Error::config("max_concurrent must be at least 1"));
        }
        if self.image_downscale == 0 {
            return Err(Error::config("image_downscale must be at least 1"));
        }
        if let ImageEncoding::Jpeg { quality } = self.image_encoding
            && !(1..=100).contains(&quality)
        {
            return Err(Error::config(format!(
                "JPEG quality must be 1-100, not {quality}"
            )));
        }
        for (name, value) in [
            ("connect_timeout", self.connect_timeout),
            ("timeout", self.timeout),
            ("probe_timeout", self.probe_timeout),
        ] {
            if value.is_zero() {
                return Err(Error::config(format!("{name} must be above zero")));
            }
        }
        if let Some(model) = &self.model
            && model.trim().is_empty()
        {
            return Err(Error::config("the model name is empty"));
        }
        Ok(())
    }
}

/// The URLs of one server, derived from its base URL.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Endpoints {
    /// The OpenAI API root, no trailing slash (`http://h:8000/v1`).
    pub(crate) api: String,
    /// The server root: `api` without a trailing `/v1`.
    pub(crate) root: String,
    /// `host:port`, for messages.
    pub(crate) target: String,
}

impl Endpoints {
    /// Checks and splits a base URL. Messages never repeat the URL, which could carry secrets.
    pub(crate) fn parse(base_url: &str) -> Result<Endpoints> {
        let url = reqwest::Url::parse(base_url.trim()).map_err(|e| {
            Error::config(format!(
                "the base URL is not a valid URL ({e}); expected e.g. http://localhost:8000/v1"
            ))
        })?;
        if !matches!(url.scheme(), "http" | "https") {
            return Err(Error::config(format!(
                "the base URL must be http or https, not {}",
                url.scheme()
            )));
        }
        if !url.username().is_empty() || url.password().is_some() {
            return Err(Error::config(format!(
                "the base URL must not carry a user name or password; put the key in {ENV_API_KEY}"
            )));
        }
        if url.query().is_some() || url.fragment().is_some() {
            return Err(Error::config(
                "the base URL must not have a query or fragment",
            ));
        }
        let Some(host) = url.host_str() else {
            return Err(Error::config("the base URL has no host"));
        };
        let target = match url.port_or_known_default() {
            Some(port) => format!("{host}:{port}"),
            None => host.to_string(),
        };
        let mut api = url.as_str().trim_end_matches('/').to_string();
        if url.path() == "/" || url.path().is_empty() {
            api.push_str("/v1");
        }
        let root = api.strip_suffix("/v1").unwrap_or(&api).to_string();
        Ok(Endpoints { api, root, target })
    }

    pub(crate) fn chat_completions(&self) -> String {
        format!("{}/chat/completions", self.api)
    }

    pub(crate) fn ollama_chat(&self) -> String {
        format!("{}/api/chat", self.root)
    }

    pub(crate) fn models(&self) -> String {
        format!("{}/models", self.api)
    }

    pub(crate) fn vllm_version(&self) -> String {
        format!("{}/version", self.root)
    }

    pub(crate) fn ollama_version(&self) -> String {
        format!("{}/api/version", self.root)
    }

    pub(crate) fn llama_props(&self) -> String {
        format!("{}/props", self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn lookup(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let map: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |name| map.get(name).cloned()
    }

    #[test]
    fn environment_fills_the_three_settings_and_the_kind() {
        let b = HttpVlmBuilder::from_lookup(lookup(&[
            (ENV_BASE_URL, "http://gpu:8000/v1"),
            (ENV_API_KEY, " sk-123 "),
            (ENV_MODEL, "allenai/Molmo-7B-D-0924"),
            (ENV_SERVER_KIND, "vllm"),
            (ENV_IMAGE_DOWNSCALE, "4"),
        ]))
        .unwrap();
        assert_eq!(b.image_downscale, 4);
        assert_eq!(b.base_url.as_deref(), Some("http://gpu:8000/v1"));
        assert_eq!(b.api_key, Some(ApiKey::new("sk-123")));
        assert_eq!(b.model.as_deref(), Some("allenai/Molmo-7B-D-0924"));
        assert_eq!(b.server_kind, Some(ServerKind::Vllm));
        let empty =
            HttpVlmBuilder::from_lookup(lookup(&[(ENV_API_KEY, ""), (ENV_SERVER_KIND, "auto")]))
                .unwrap();
        assert!(empty.api_key.is_none() && empty.base_url.is_none() && empty.server_kind.is_none());
        let bad = HttpVlmBuilder::from_lookup(lookup(&[(ENV_SERVER_KIND, "tgi")])).unwrap_err();
        assert!(bad.to_string().contains(ENV_SERVER_KIND), "{bad}");
        let bad =
            HttpVlmBuilder::from_lookup(lookup(&[(ENV_IMAGE_DOWNSCALE, "quarter")])).unwrap_err();
        assert!(bad.to_string().contains(ENV_IMAGE_DOWNSCALE), "{bad}");
    }

    #[test]
    fn the_key_never_shows_in_debug() {
        let b = HttpVlmBuilder::new().with_api_key(ApiKey::new("sk-live-SECRET"));
        let shown = format!("{b:?} {:?}", ApiKey::new("sk-live-SECRET"));
        assert!(!shown.contains("SECRET"), "{shown}");
        assert!(shown.contains("<redacted>"));
    }

    #[test]
    fn endpoints_from_base_urls() {
        let e = Endpoints::parse("http://gpu:8000/v1/").unwrap();
        assert_eq!(e.chat_completions(), "http://gpu:8000/v1/chat/completions");
        assert_eq!(e.models(), "http://gpu:8000/v1/models");
        assert_eq!(e.vllm_version(), "http://gpu:8000/version");
        assert_eq!(e.ollama_chat(), "http://gpu:8000/api/chat");
        assert_eq!(e.target, "gpu:8000");
        let bare = Endpoints::parse("http://127.0.0.1:11434").unwrap();
        assert_eq!(bare.api, "http://127.0.0.1:11434/v1");
        assert_eq!(bare.ollama_version(), "http://127.0.0.1:11434/api/version");
        let https = Endpoints::parse("https://api.example.invalid/openai/v1").unwrap();
        assert_eq!(https.target, "api.example.invalid:443");
        assert_eq!(
            https.llama_props(),
            "https://api.example.invalid/openai/props"
        );
    }

    #[test]
    fn bad_base_urls_are_config_errors_without_secrets() {
        for (url, expect) in [
            ("gpu:8000", "http or https"),
            ("not a url", "not a valid URL"),
            ("ftp://gpu/v1", "http or https"),
            ("http://user:hunter2@gpu/v1", "user name or password"),
            ("http://gpu/v1?key=hunter2", "query"),
        ] {
            let err = Endpoints::parse(url).unwrap_err();
            assert!(matches!(err, Error::Config { .. }), "{url}: {err:?}");
            let text = format!("{err} {err:?}");
            assert!(text.contains(expect), "{url}: {text}");
            assert!(!text.contains("hunter2"), "{url}: {text}");
        }
    }

    #[test]
    fn bad_settings_are_config_errors() {
        let base = || HttpVlmBuilder::new().with_base_url("http://127.0.0.1:1/v1");
        for b in [
            base().with_max_concurrent(0),
            base().with_image_downscale(0),
            base().with_image_encoding(ImageEncoding::Jpeg { quality: 0 }),
            base().with_timeout(Duration::ZERO),
            base().with_model("  "),
        ] {
            assert!(matches!(b.check(), Err(Error::Config { .. })), "{b:?}");
        }
        base().check().unwrap();
    }
}
