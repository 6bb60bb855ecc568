//! [`HttpVlm`]: the [`Vlm`] over an OpenAI-compatible server.

use std::fmt;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use ambres_core::model::{
    Capabilities, Capability, ChatReply, ChatRequest, Content, FinishReason, Vlm,
};
use ambres_core::{Error, Result};
use async_trait::async_trait;
use bytes::Bytes;
use reqwest::header::{AUTHORIZATION, CONNECTION, CONTENT_TYPE, HeaderValue, RETRY_AFTER};
use serde_json::Value;
use tokio::sync::{OnceCell, Semaphore};

use crate::config::{ApiKey, ENV_BASE_URL, Endpoints, HttpVlmBuilder};
use crate::failure::{Failure, FailureKind, TransportOutcome, classify, server_message};
use crate::images::{ImageCache, ImageEncoding, encode};
use crate::retry::{Backoff, Decision, parse_retry_after};
use crate::server::{self, ModelList, OwnerKind, ServerKind};
use crate::validate::CheckerCache;
use crate::wire::{self, ImageTable, WireFinish};

/// What detection (or the settings) decided about the server.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Resolved {
    kind: ServerKind,
    model: String,
    /// Whether it gives top log-probabilities (the setting, else what the kind or its version says).
    logprobs: bool,
}

/// A [`Vlm`] served over HTTP by an OpenAI-compatible server: vLLM (e.g. Molmo), llama.cpp's
/// `llama-server`, Ollama, or OpenAI itself.
///
/// Every request is sent with the server's form of constrained output and every reply is validated against
/// the constraint before it is returned (a server that ignores it yields `Error::SchemaViolation` with the
/// raw text). Requests are limited to `max_concurrent` in flight, retried per the
/// [`RetryPolicy`](crate::RetryPolicy), and cancelled when their future is dropped (the connection is closed, the slot
/// freed). Cheap to share: hold it in an `Arc`.
///
/// Its [`Capabilities`] are fixed when it is built ([`HttpVlmBuilder::build`] from the settings,
/// [`HttpVlmBuilder::connect`] after detection), so what they lack is refused with `Error::Unsupported`
/// before any request, and they never change.
pub struct HttpVlm {
    http: reqwest::Client,
    endpoints: Endpoints,
    auth: Option<HeaderValue>,
    key: Option<ApiKey>,
    model: Option<String>,
    kind: Option<ServerKind>,
    logprobs: Option<bool>,
    /// Fixed at construction: [`HttpVlm::capabilities`] returns it unchanged for the client's life.
    capabilities: Capabilities,
    /// The kind `capabilities` were fixed with: configured, or detected by [`HttpVlmBuilder::connect`]
    /// (a later detection on a client built without a kind does not change them).
    known_kind: Option<ServerKind>,
    resolved: OnceCell<Resolved>,
    limit: Semaphore,
    backoff: Backoff,
    checkers: CheckerCache,
    images: ImageCache,
    image_downscale: u32,
    image_encoding: ImageEncoding,
    image_input: bool,
    connect_timeout: Duration,
    timeout: Duration,
    probe_timeout: Duration,
}

impl fmt::Debug for HttpVlm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HttpVlm")
            .field("base_url", &self.endpoints.api)
            .field("model", &self.model)
            .field("server_kind", &self.kind)
            .field("capabilities", &self.capabilities)
            .field("api_key", &self.key.as_ref().map(|_| "<redacted>"))
            .field("max_concurrent", &self.limit.available_permits())
            .finish_non_exhaustive()
    }
}

/// Makes `ring` the process's rustls crypto provider unless one is installed already. reqwest is built
/// without a provider of its own (`rustls-no-provider`, so no aws-lc-sys and no cmake) and panics when a
/// client is built with none. [`HttpVlm`]'s builder calls this; call it yourself before building a
/// `reqwest::Client` of your own in the same process.
///
/// rustls 0.23.48 deprecated its ring provider because it has no post-quantum key exchange; classical
/// X25519/ECDHE is what it offers. An application that wants post-quantum key exchange installs the
/// aws-lc-rs provider (`rustls::crypto::aws_lc_rs::default_provider().install_default()`) before building
/// a client, and that one is used.
pub fn install_crypto_provider() {
    if rustls::crypto::CryptoProvider::get_default().is_none() {
        // Another thread may install one between the check and here: then theirs stays, which is as good.
        #[allow(deprecated)]
        let ring = rustls::crypto::ring::default_provider();
        let _ = ring.install_default();
    }
}

/// How one attempt failed.
enum AttemptError {
    Timeout { connecting: bool },
    Failed(Failure, Option<Duration>),
}

impl HttpVlm {
    /// A builder with the defaults.
    pub fn builder() -> HttpVlmBuilder {
        HttpVlmBuilder::new()
    }

    /// A client configured from `AMBRES_HTTP_BASE_URL`, `AMBRES_HTTP_API_KEY`, `AMBRES_HTTP_MODEL` (and
    /// `AMBRES_HTTP_SERVER_KIND`).
    pub fn from_env() -> Result<HttpVlm> {
        HttpVlmBuilder::from_env()?.build()
    }

    pub(crate) fn from_builder(b: HttpVlmBuilder) -> Result<HttpVlm> {
        b.check()?;
        let Some(base_url) = b.base_url.as_deref() else {
            return Err(Error::config(format!(
                "no server base URL; set {ENV_BASE_URL} (e.g. http://localhost:8000/v1)"
            )));
        };
        let endpoints = Endpoints::parse(base_url)?;
        let auth = match &b.api_key {
            Some(key) => {
                let mut value = HeaderValue::from_str(&format!("Bearer {}", key.expose()))
                    .map_err(|_| {
                        Error::config("the API key holds characters not allowed in an HTTP header")
                    })?;
                value.set_sensitive(true);
                Some(value)
            }
            None => None,
        };
        install_crypto_provider();
        let http = reqwest::Client::builder()
            .connect_timeout(b.connect_timeout)
            .timeout(b.timeout)
            .pool_max_idle_per_host(b.max_concurrent)
            .user_agent(concat!("ambres-http/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| {
                Error::config(format!(
                    "could not set up the HTTP client: {}",
                    e.without_url()
                ))
            })?;
        let resolved = OnceCell::new();
        if let (Some(kind), Some(model)) = (b.server_kind, &b.model) {
            // Both known: nothing to detect.
            let _ = resolved.set(Resolved {
                kind,
                model: model.clone(),
                logprobs: b.logprobs.unwrap_or(server::gives_logprobs(kind, None)),
            });
        }
        // Without a kind nothing is known yet: only what every kind has (and what was said outright).
        let capabilities = capabilities_of(
            b.image_input,
            b.server_kind.is_some_and(ServerKind::enforces_regex),
            b.logprobs.unwrap_or(
                b.server_kind
                    .is_some_and(|kind| server::gives_logprobs(kind, None)),
            ),
        );
        Ok(HttpVlm {
            http,
            endpoints,
            auth,
            key: b.api_key,
            model: b.model,
            kind: b.server_kind,
            logprobs: b.logprobs,
            capabilities,
            known_kind: b.server_kind,
            resolved,
            limit: Semaphore::new(b.max_concurrent),
            backoff: Backoff::new(b.retry, b.jitter_seed),
            checkers: CheckerCache::default(),
            images: ImageCache::default(),
            image_downscale: b.image_downscale,
            image_encoding: b.image_encoding,
            image_input: b.image_input,
            connect_timeout: b.connect_timeout,
            timeout: b.timeout,
            probe_timeout: b.probe_timeout,
        })
    }

    /// Builds with [`HttpVlmBuilder::connect`]: detects, then fixes the capabilities to what was found.
    pub(crate) async fn connect(b: HttpVlmBuilder) -> Result<HttpVlm> {
        let mut vlm = HttpVlm::from_builder(b)?;
        let resolved = vlm.resolve().await?.clone();
        vlm.capabilities = capabilities_of(
            vlm.image_input,
            resolved.kind.enforces_regex(),
            resolved.logprobs,
        );
        vlm.known_kind = Some(resolved.kind);
        Ok(vlm)
    }

    /// The server kind in use, detecting it now when it was not set (see [`crate::server`] for the probes).
    /// On a client built without a kind by [`HttpVlmBuilder::build`] this chooses the request form only:
    /// the capabilities stay as they were built ([`HttpVlmBuilder::connect`] detects before fixing them).
    pub async fn detect(&self) -> Result<ServerKind> {
        Ok(self.resolve().await?.kind)
    }

    /// The model name in use (configured, or the first the server lists).
    pub async fn model(&self) -> Result<String> {
        Ok(self.resolve().await?.model.clone())
    }

    async fn resolve(&self) -> Result<&Resolved> {
        self.resolved
            .get_or_try_init(|| async {
                let (kind, listed, detected_logprobs) = match self.kind {
                    Some(kind) => (kind, None, server::gives_logprobs(kind, None)),
                    None => {
                        let detected = self.probe_kind().await?;
                        tracing::info!(
                            server = %self.endpoints.target,
                            kind = %detected.kind,
                            logprobs = detected.logprobs,
                            "detected server kind"
                        );
                        (detected.kind, detected.models, detected.logprobs)
                    }
                };
                let model = match (&self.model, listed) {
                    (Some(model), _) => model.clone(),
                    (None, Some(list)) => first_model(list)?,
                    (None, None) => {
                        let list = match self.probe(&self.endpoints.models()).await? {
                            Some(json) => ModelList::from_json(&json),
                            None => ModelList::default(),
                        };
                        first_model(list)?
                    }
                };
                Ok(Resolved {
                    kind,
                    model,
                    logprobs: self.logprobs.unwrap_or(detected_logprobs),
                })
            })
            .await
    }

    async fn probe_kind(&self) -> Result<Detected> {
        let list = self
            .probe(&self.endpoints.models())
            .await?
            .map(|json| ModelList::from_json(&json));
        let owner = list.as_ref().and_then(ModelList::owner_kind);
        let mut ollama_version = None;
        let kind = match owner {
            Some(OwnerKind::Vllm) => {
                server::vllm_kind(self.probe(&self.endpoints.vllm_version()).await?.as_ref())
            }
            Some(OwnerKind::LlamaServer) => ServerKind::LlamaServer,
            None => {
                let ollama = self.probe(&self.endpoints.ollama_version()).await?;
                if server::is_ollama_version(ollama.as_ref()) {
                    ollama_version = ollama;
                    ServerKind::Ollama
                } else if server::is_llama_props(
                    self.probe(&self.endpoints.llama_props()).await?.as_ref(),
                ) {
                    ServerKind::LlamaServer
                } else {
                    ServerKind::OpenAi
                }
            }
        };
        Ok(Detected {
            kind,
            logprobs: server::gives_logprobs(kind, ollama_version.as_ref()),
            models: list,
        })
    }

    /// One detection `GET`: the JSON body on 2xx, `None` when not decisive, an error when nothing would work.
    async fn probe(&self, url: &str) -> Result<Option<Value>> {
        // Closed after the answer: `HttpVlmBuilder::connect` may probe on a runtime that ends before
        // the client's requests run, and no pooled connection should outlive it.
        let mut request = self
            .http
            .get(url)
            .timeout(self.probe_timeout)
            .header(CONNECTION, "close");
        if let Some(auth) = &self.auth {
            request = request.header(AUTHORIZATION, auth.clone());
        }
        let response = match request.send().await {
            Ok(response) => response,
            Err(e) => {
                return match classify(e, &self.endpoints.target) {
                    TransportOutcome::Timeout { .. } => Ok(None),
                    TransportOutcome::Failed(f) if f.kind == FailureKind::Transport => Ok(None),
                    TransportOutcome::Failed(f) => Err(f.into_error(1)),
                };
            }
        };
        let status = response.status().as_u16();
        if status == 401 || status == 403 {
            let body = response.bytes().await.unwrap_or_default();
            let message = format!(
                "{} refused the request with {status}: {}",
                self.endpoints.target,
                server_message(&body, self.secret())
            );
            return Err(Failure::new(FailureKind::HttpStatus, message)
                .with_status(status)
                .into_error(1));
        }
        if !response.status().is_success() {
            return Ok(None);
        }
        Ok(response
            .bytes()
            .await
            .ok()
            .and_then(|body| serde_json::from_slice(&body).ok()))
    }

    /// `Error::Unsupported` for what the fixed capabilities lack (core's `Capabilities::lacking`, the one
    /// check every backend makes), saying why for this client: images off, log-probabilities or regexes not
    /// given by the kind, or not known because no kind was set. Anything else it lacks gets core's generic
    /// message (none today: JSON Schemas are always enforced, see `capabilities_of`).
    fn refuse_unserved(&self, request: &ChatRequest) -> Result<()> {
        let unknown = "this client was built without a server kind, so it could not know before the \
                       first request; set with_server_kind (AMBRES_HTTP_SERVER_KIND) or build it with \
                       HttpVlmBuilder::connect, which detects first";
        let target = &self.endpoints.target;
        match self.capabilities.lacking(request) {
            None => Ok(()),
            Some(Capability::Images) => Err(Error::unsupported(
                "images: this server's model is configured as text-only (with_image_input(false))",
            )),
            Some(Capability::Logprobs) => {
                let why = match (self.logprobs, self.known_kind) {
                    (Some(false), _) => "configured with with_logprobs(Some(false))".to_string(),
                    (_, Some(kind)) => format!("this {kind} server does not give them"),
                    (_, None) => unknown.to_string(),
                };
                Err(Error::unsupported(format!(
                    "log-probabilities from {target}: {why}"
                )))
            }
            Some(Capability::Regex) => {
                let why = match self.known_kind {
                    Some(kind) => format!("a {kind} server does not enforce them (only vLLM does)"),
                    None => unknown.to_string(),
                };
                Err(Error::unsupported(format!(
                    "regex constraints on {target}: {why}"
                )))
            }
            Some(other) => Err(other.refusal(&self.name())),
        }
    }

    fn secret(&self) -> Option<&str> {
        self.key.as_ref().map(ApiKey::expose)
    }

    /// Encodes the request's images (each distinct observation once, from the cache when seen before) on a
    /// blocking thread.
    async fn encode_images(&self, request: &ChatRequest) -> Result<ImageTable> {
        let mut table = ImageTable::new();
        let mut missing: Vec<Arc<ambres_core::scene::Observation>> = Vec::new();
        for message in request.messages() {
            for part in &message.content {
                let Content::Image(observation) = part else {
                    continue;
                };
                let key = observation.id();
                if table.contains_key(&key) || missing.iter().any(|o| o.id() == key) {
                    continue;
                }
                match self.images.get(observation) {
                    Some(encoded) => {
                        table.insert(key, encoded);
                    }
                    None => missing.push(Arc::clone(observation)),
                }
            }
        }
        if missing.is_empty() {
            return Ok(table);
        }
        let (downscale, encoding) = (self.image_downscale, self.image_encoding);
        let encoded = ambres_core::model::run_blocking("http", move || {
            missing
                .into_iter()
                .map(|obs| encode(&obs, downscale, encoding).map(|e| (obs, Arc::new(e))))
                .collect::<Result<Vec<_>>>()
        })
        .await?;
        for (observation, image) in encoded {
            self.images.put(&observation, Arc::clone(&image));
            table.insert(observation.id(), image);
        }
        Ok(table)
    }

    /// One `POST`, holding a concurrency slot for its duration.
    async fn attempt(&self, url: &str, body: Bytes) -> Result<Bytes, AttemptError> {
        let _slot = self.limit.acquire().await.map_err(|_| {
            AttemptError::Failed(Failure::new(FailureKind::Transport, "client closed"), None)
        })?;
        let mut request = self
            .http
            .post(url)
            .header(CONTENT_TYPE, "application/json")
            .body(body);
        if let Some(auth) = &self.auth {
            request = request.header(AUTHORIZATION, auth.clone());
        }
        let transport = |e: reqwest::Error| match classify(e, &self.endpoints.target) {
            TransportOutcome::Timeout { connecting } => AttemptError::Timeout { connecting },
            TransportOutcome::Failed(f) => AttemptError::Failed(f, None),
        };
        let response = request.send().await.map_err(transport)?;
        let status = response.status();
        if status.is_success() {
            return response.bytes().await.map_err(transport);
        }
        let retry_after = response
            .headers()
            .get(RETRY_AFTER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| parse_retry_after(v, SystemTime::now()));
        let body = response.bytes().await.unwrap_or_default();
        let message = format!(
            "{} answered {status}: {}",
            self.endpoints.target,
            server_message(&body, self.secret())
        );
        Err(AttemptError::Failed(
            Failure::new(FailureKind::HttpStatus, message).with_status(status.as_u16()),
            retry_after,
        ))
    }

    /// Sends `body` to `url` with retries; the response body and the number of attempts.
    async fn exchange(&self, url: &str, body: Bytes) -> Result<(Bytes, u32)> {
        let mut retry = 0u32;
        loop {
            let failure = match self.attempt(url, body.clone()).await {
                Ok(bytes) => return Ok((bytes, retry + 1)),
                Err(AttemptError::Timeout { connecting: true }) => {
                    return Err(Error::timeout(
                        format!("connecting to {}", self.endpoints.target),
                        self.connect_timeout,
                    ));
                }
                Err(AttemptError::Timeout { connecting: false }) => {
                    return Err(Error::timeout(
                        format!("chat completion from {}", self.endpoints.target),
                        self.timeout,
                    ));
                }
                Err(AttemptError::Failed(failure, retry_after)) => {
                    if !failure.retryable() {
                        return Err(failure.into_error(retry + 1));
                    }
                    match self.backoff.decide(retry, retry_after) {
                        Decision::RetryAfter(wait) => {
                            tracing::warn!(
                                server = %self.endpoints.target,
                                attempt = retry + 1,
                                status = failure.status,
                                kind = %failure.kind,
                                wait_ms = wait.as_millis() as u64,
                                "chat completion failed; retrying"
                            );
                            tokio::time::sleep(wait).await;
                            retry += 1;
                            continue;
                        }
                        Decision::Exhausted => failure,
                        Decision::TooLongAsked(asked) => Failure {
                            message: format!(
                                "{} (the server asked to retry after {} s, more than max_retry_after)",
                                failure.message,
                                asked.as_secs()
                            ),
                            ..failure
                        },
                    }
                }
            };
            return Err(failure.into_error(retry + 1));
        }
    }
}

/// What the probes found.
struct Detected {
    kind: ServerKind,
    logprobs: bool,
    /// The `/v1/models` listing, when it answered.
    models: Option<ModelList>,
}

/// An HTTP client's capabilities: JSON Schemas always (every kind enforces them), never deterministic
/// (a server's seeded sampling is not guaranteed to repeat across batches).
fn capabilities_of(images: bool, regex: bool, logprobs: bool) -> Capabilities {
    Capabilities::default()
        .with_images(images)
        .with_logprobs(logprobs)
        .with_json_schema(true)
        .with_regex(regex)
        .with_deterministic(false)
}

fn first_model(list: ModelList) -> Result<String> {
    list.ids.into_iter().next().ok_or_else(|| {
        Error::config(
            "no model name was given and the server lists none; set AMBRES_HTTP_MODEL (or with_model)",
        )
    })
}

#[async_trait]
impl Vlm for HttpVlm {
    fn name(&self) -> String {
        match (self.resolved.get(), &self.model) {
            (Some(r), _) => format!("http:{}", r.model),
            (None, Some(model)) => format!("http:{model}"),
            (None, None) => format!("http:{}", self.endpoints.target),
        }
    }

    /// Fixed when the client was built: JSON Schemas always, images unless configured off, regexes on
    /// vLLM, log-probabilities where the kind (or the setting) gives them; a client built without a kind
    /// by [`HttpVlmBuilder::build`] claims neither regexes nor log-probabilities (see [`crate::server`]).
    fn capabilities(&self) -> Capabilities {
        self.capabilities
    }

    async fn chat(&self, request: ChatRequest) -> Result<ChatReply> {
        request.validate()?;
        // What the capabilities lack is refused here, before detection and before anything is sent.
        self.refuse_unserved(&request)?;
        let checker = match request.constraint() {
            Some(constraint) => Some(self.checkers.get(constraint)?),
            None => None,
        };
        // Detection (a few GETs when the kind is not configured) only picks the request form here.
        let resolved = self.resolve().await?;
        let images = self.encode_images(&request).await?;
        let (url, body) = match resolved.kind {
            ServerKind::Ollama => (
                self.endpoints.ollama_chat(),
                wire::ollama_body(&resolved.model, &request, &images),
            ),
            kind => (
                self.endpoints.chat_completions(),
                wire::openai_body(kind, &resolved.model, &request, &images),
            ),
        };
        drop(images);
        let (bytes, attempts) = self.exchange(&url, Bytes::from(body)).await?;
        let parsed = match resolved.kind {
            ServerKind::Ollama => wire::parse_ollama(&bytes),
            _ => wire::parse_openai(&bytes, self.secret()),
        }
        .map_err(|f| f.into_error(attempts))?;
        let finish = match parsed.finish {
            WireFinish::Done(finish) => finish,
            WireFinish::Length => FinishReason::Length,
            WireFinish::Other(reason) => {
                return Err(Failure::new(
                    FailureKind::Refused,
                    format!("the server stopped the reply with finish_reason {reason:?}"),
                )
                .into_error(attempts));
            }
        };
        if let Some(checker) = checker
            && let Err(violation) = checker.check(&parsed.text)
        {
            // As in core's local loop: hitting the limit is an error only when it left a constrained
            // reply incomplete; an unconstrained reply (e.g. KnowNo's one-token answer) ends with `Length`.
            return Err(if finish == FinishReason::Length {
                Error::truncated(request.max_tokens(), parsed.text)
            } else {
                violation
            });
        }
        let mut reply = ChatReply::new(parsed.text, finish);
        match parsed.logprobs {
            Some(steps) => reply = reply.with_logprobs(steps),
            None if request.top_logprobs().is_some() => {
                return Err(Failure::new(
                    FailureKind::MissingLogprobs,
                    format!(
                        "the {} server at {} sent no log-probabilities though they were asked for; \
                         if it cannot give them, build the client with with_logprobs(Some(false))",
                        resolved.kind, self.endpoints.target
                    ),
                )
                .into_error(attempts));
            }
            None => {}
        }
        if let Some(tokens) = parsed.generated_tokens {
            reply = reply.with_generated_tokens(tokens);
        }
        Ok(reply)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_https_client_builds_with_the_ring_provider() {
        // reqwest has no provider of its own here: without `install_crypto_provider` this build panics.
        let vlm = HttpVlm::builder()
            .with_base_url("https://api.example.invalid/v1")
            .build()
            .expect("an https client builds");
        assert!(format!("{vlm:?}").contains("api.example.invalid"));
        assert!(rustls::crypto::CryptoProvider::get_default().is_some());
    }
}
