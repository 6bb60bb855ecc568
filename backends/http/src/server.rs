//! Which server is on the other end, and so which request form asks it for constrained output.
//!
//! # Auto-detection
//!
//! When no [`ServerKind`] is set, the first request (or [`crate::HttpVlm::detect`]) probes the server with
//! up to four short `GET`s, in this order, and stops at the first that decides:
//!
//! 1. `{base}/models` (`/v1/models`): an entry `owned_by: "vllm"` means vLLM, then `{root}/version` tells
//!    its version (below 0.12 → [`ServerKind::VllmLegacy`], else or unknown → [`ServerKind::Vllm`]);
//!    `owned_by: "llamacpp"` means [`ServerKind::LlamaServer`]. The listed model ids are kept: when no model
//!    name was configured, the first one is used.
//! 2. `{root}/api/version` answering `{"version": …}` means [`ServerKind::Ollama`].
//! 3. `{root}/props` answering with `default_generation_settings` means [`ServerKind::LlamaServer`] (older
//!    builds that do not fill `owned_by`).
//! 4. Otherwise [`ServerKind::OpenAi`] (the standard `response_format`).
//!
//! `{root}` is the base URL without its trailing `/v1`. A probe that answers 404, times out or returns
//! something else is simply not decisive; a refused connection, a DNS failure, or 401/403 ends detection
//! with that error (nothing else would work either). The result is cached for the client's life.
//!
//! # Log-probabilities
//!
//! Whether the server gives top log-probabilities (`logprobs` / `top_logprobs`, which KnowNo needs) is
//! settled before any request, so a request for them that the server cannot serve is `Error::Unsupported`
//! before anything is sent, and [`crate::HttpVlm`]'s capabilities never change:
//!
//! - [`crate::HttpVlmBuilder::with_logprobs`] says so explicitly, whatever the kind;
//! - otherwise a configured or detected kind decides: every kind gives
//!   them (llama-server builds since December 2024, whose `/props` build number cannot tell, because a
//!   build from a source archive reports `b1`), except Ollama, where detection reads `/api/version`: 0.12.11
//!   and later give them; an older or unparsable version (source builds say `0.0.0`) does not;
//! - a client built without a kind by [`crate::HttpVlmBuilder::build`] has not detected anything when its
//!   capabilities are asked for, so it claims no log-probabilities (and no regexes) for its whole life;
//!   [`crate::HttpVlmBuilder::connect`] detects first and claims what the server has.
//!
//! A server that was said (or detected) to give them and then sends none is `Error::Remote` with
//! [`crate::FailureKind::MissingLogprobs`].

use std::fmt;
use std::str::FromStr;

use ambres_core::{Error, Result};
use serde_json::Value;

/// The kind of OpenAI-compatible server, which decides how constraints are sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ServerKind {
    /// OpenAI or any generic compatible server: `response_format: {type: "json_schema", …}`. No regex.
    OpenAi,
    /// vLLM 0.12 and later: `structured_outputs: {json | regex}` (JSON Schema and regex, e.g. Molmo's
    /// point syntax).
    Vllm,
    /// vLLM before 0.12: `guided_json` / `guided_regex` (later versions ignore these silently, which
    /// validation then reports as a schema violation).
    VllmLegacy,
    /// llama.cpp's `llama-server`: `json_schema`. No regex.
    LlamaServer,
    /// Ollama, through its native `/api/chat` with `format`. No regex.
    Ollama,
}

impl ServerKind {
    /// Every kind, in the order of [`ServerKind::as_str`] names listed in errors.
    pub const ALL: [ServerKind; 5] = [
        ServerKind::OpenAi,
        ServerKind::Vllm,
        ServerKind::VllmLegacy,
        ServerKind::LlamaServer,
        ServerKind::Ollama,
    ];

    /// The setting's name: `openai`, `vllm`, `vllm-legacy`, `llama-server`, `ollama`.
    pub fn as_str(self) -> &'static str {
        match self {
            ServerKind::OpenAi => "openai",
            ServerKind::Vllm => "vllm",
            ServerKind::VllmLegacy => "vllm-legacy",
            ServerKind::LlamaServer => "llama-server",
            ServerKind::Ollama => "ollama",
        }
    }

    /// Whether this server enforces regex constraints (only vLLM does; elsewhere a regex constraint is
    /// refused with `Error::Unsupported`).
    pub fn enforces_regex(self) -> bool {
        matches!(self, ServerKind::Vllm | ServerKind::VllmLegacy)
    }

    /// Parses a setting that may also be `auto` (→ `None`: detect).
    pub fn parse_setting(text: &str) -> Result<Option<ServerKind>> {
        if text.trim().eq_ignore_ascii_case("auto") {
            Ok(None)
        } else {
            text.parse().map(Some)
        }
    }
}

impl fmt::Display for ServerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ServerKind {
    type Err = Error;

    fn from_str(text: &str) -> Result<Self> {
        let lower = text.trim().to_ascii_lowercase();
        let kind = match lower.as_str() {
            "openai" | "generic" => ServerKind::OpenAi,
            "vllm" => ServerKind::Vllm,
            "vllm-legacy" => ServerKind::VllmLegacy,
            "llama-server" | "llamacpp" | "llama.cpp" | "llama-cpp" => ServerKind::LlamaServer,
            "ollama" => ServerKind::Ollama,
            _ => {
                let names: Vec<&str> = ServerKind::ALL.iter().map(|k| k.as_str()).collect();
                return Err(Error::config(format!(
                    "unknown server kind {text:?}; expected auto or one of {}",
                    names.join(", ")
                )));
            }
        };
        Ok(kind)
    }
}

/// What a probe of `/v1/models` says.
#[derive(Debug, Default, PartialEq, Eq)]
pub(crate) struct ModelList {
    /// `data[].id`, in order.
    pub(crate) ids: Vec<String>,
    /// `data[].owned_by`, in order, where present.
    pub(crate) owners: Vec<String>,
}

impl ModelList {
    pub(crate) fn from_json(json: &Value) -> ModelList {
        let mut list = ModelList::default();
        for entry in json
            .get("data")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            if let Some(id) = entry.get("id").and_then(Value::as_str) {
                list.ids.push(id.to_string());
            }
            if let Some(owner) = entry.get("owned_by").and_then(Value::as_str) {
                list.owners.push(owner.to_ascii_lowercase());
            }
        }
        list
    }

    /// The server kind the owners reveal, if they do.
    pub(crate) fn owner_kind(&self) -> Option<OwnerKind> {
        if self.owners.iter().any(|o| o == "vllm") {
            Some(OwnerKind::Vllm)
        } else if self
            .owners
            .iter()
            .any(|o| o == "llamacpp" || o == "llama.cpp")
        {
            Some(OwnerKind::LlamaServer)
        } else {
            None
        }
    }
}

/// A kind decided by `owned_by`, before vLLM's version is known.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum OwnerKind {
    Vllm,
    LlamaServer,
}

/// vLLM's request form from its `/version` reply (`{"version": "0.11.2"}`); unknown → the current one.
pub(crate) fn vllm_kind(version: Option<&Value>) -> ServerKind {
    let text = version
        .and_then(|v| v.get("version"))
        .and_then(Value::as_str)
        .unwrap_or("");
    let mut parts = text.split(['.', '+', '-']).map(|p| p.parse::<u32>());
    match (parts.next(), parts.next()) {
        (Some(Ok(0)), Some(Ok(minor))) if minor < 12 => ServerKind::VllmLegacy,
        _ => ServerKind::Vllm,
    }
}

/// Whether an `/api/version` reply is Ollama's.
pub(crate) fn is_ollama_version(reply: Option<&Value>) -> bool {
    reply
        .and_then(|v| v.get("version"))
        .is_some_and(Value::is_string)
}

/// The first Ollama release whose `/api/chat` returns log-probabilities.
pub(crate) const OLLAMA_LOGPROBS_SINCE: (u32, u32, u32) = (0, 12, 11);

/// Whether a server of `kind` gives top log-probabilities when nothing is said outright (the one place
/// this is decided; see the [module documentation](self)): every kind does (llama-server since its December
/// 2024 builds), except an Ollama whose `/api/version` reply was read (`ollama_version`) and is older than
/// 0.12.11. A kind configured without detection has no version read and is taken to be recent.
pub(crate) fn gives_logprobs(kind: ServerKind, ollama_version: Option<&Value>) -> bool {
    match (kind, ollama_version) {
        (ServerKind::Ollama, Some(reply)) => ollama_gives_logprobs(reply),
        _ => true,
    }
}

/// Whether the Ollama of this `/api/version` reply gives log-probabilities: 0.12.11 or later, a
/// pre-release of 0.12.11 (`0.12.11-rc1`) not counting as the release. A version that does not parse as
/// `major.minor.patch` (source builds report `0.0.0`, which parses and is older) counts as older:
/// [`crate::HttpVlmBuilder::with_logprobs`] overrides it.
fn ollama_gives_logprobs(reply: &Value) -> bool {
    let text = reply.get("version").and_then(Value::as_str).unwrap_or("");
    let text = text.strip_prefix('v').unwrap_or(text);
    // Semantic versioning: `-` starts a pre-release (before the release), `+` build metadata (ignored).
    let (release, pre_release) = match text.find(['-', '+']) {
        Some(at) => (&text[..at], text[at..].starts_with('-')),
        None => (text, false),
    };
    let mut parts = release.split('.').map(|p| p.parse::<u32>());
    match (parts.next(), parts.next(), parts.next()) {
        (Some(Ok(major)), Some(Ok(minor)), Some(Ok(patch))) if pre_release => {
            (major, minor, patch) > OLLAMA_LOGPROBS_SINCE
        }
        (Some(Ok(major)), Some(Ok(minor)), Some(Ok(patch))) => {
            (major, minor, patch) >= OLLAMA_LOGPROBS_SINCE
        }
        _ => false,
    }
}

/// Whether a `/props` reply is llama-server's.
pub(crate) fn is_llama_props(reply: Option<&Value>) -> bool {
    reply.is_some_and(|v| v.get("default_generation_settings").is_some())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn names_round_trip_and_bad_names_list_the_good_ones() {
        for kind in ServerKind::ALL {
            assert_eq!(kind.as_str().parse::<ServerKind>().unwrap(), kind);
            assert_eq!(
                ServerKind::parse_setting(&kind.to_string()).unwrap(),
                Some(kind)
            );
        }
        assert_eq!(ServerKind::parse_setting("AUTO").unwrap(), None);
        assert_eq!(
            "llama.cpp".parse::<ServerKind>().unwrap(),
            ServerKind::LlamaServer
        );
        let err = "tgi".parse::<ServerKind>().unwrap_err();
        assert!(matches!(err, Error::Config { .. }));
        assert!(err.to_string().contains("vllm-legacy"), "{err}");
    }

    #[test]
    fn owners_decide_vllm_and_llama_server() {
        let vllm = json!({"object": "list", "data": [{"id": "allenai/Molmo-7B-D-0924", "owned_by": "vllm"}]});
        let list = ModelList::from_json(&vllm);
        assert_eq!(list.ids, ["allenai/Molmo-7B-D-0924"]);
        assert_eq!(list.owner_kind(), Some(OwnerKind::Vllm));
        let llama = json!({"data": [{"id": "smol.gguf", "owned_by": "llamacpp"}]});
        assert_eq!(
            ModelList::from_json(&llama).owner_kind(),
            Some(OwnerKind::LlamaServer)
        );
        let ollama = json!({"data": [{"id": "llava:7b", "owned_by": "library"}]});
        assert_eq!(ModelList::from_json(&ollama).owner_kind(), None);
        assert_eq!(
            ModelList::from_json(&json!({"detail": "x"})),
            ModelList::default()
        );
    }

    #[test]
    fn vllm_versions() {
        assert_eq!(
            vllm_kind(Some(&json!({"version": "0.11.2"}))),
            ServerKind::VllmLegacy
        );
        assert_eq!(
            vllm_kind(Some(&json!({"version": "0.6.3.post1"}))),
            ServerKind::VllmLegacy
        );
        assert_eq!(
            vllm_kind(Some(&json!({"version": "0.12.0"}))),
            ServerKind::Vllm
        );
        assert_eq!(
            vllm_kind(Some(&json!({"version": "1.0.0"}))),
            ServerKind::Vllm
        );
        assert_eq!(
            vllm_kind(Some(&json!({"version": "0.13.0+cu128"}))),
            ServerKind::Vllm
        );
        assert_eq!(vllm_kind(None), ServerKind::Vllm);
    }

    #[test]
    fn ollama_and_llama_props() {
        assert!(is_ollama_version(Some(&json!({"version": "0.12.11"}))));
        assert!(!is_ollama_version(Some(&json!({"detail": "Not Found"}))));
        assert!(!is_ollama_version(None));
        assert!(is_llama_props(Some(
            &json!({"default_generation_settings": {}})
        )));
        assert!(!is_llama_props(Some(&json!({}))));
    }

    #[test]
    fn ollama_gives_logprobs_from_0_12_11() {
        for (version, gives) in [
            ("0.12.11", true),
            ("0.13.0", true),
            ("1.0.0", true),
            ("v0.12.11", true),
            ("0.12.11+cuda", true),
            ("0.12.12-rc1", true),
            // A pre-release comes before its release.
            ("0.12.11-rc1", false),
            ("0.12.11-rc1+cuda", false),
            ("0.12.10+0.12.11", false),
            ("0.12.10", false),
            ("0.11.99", false),
            ("0.0.0", false),
            ("0.12", false),
            ("dev", false),
            ("", false),
        ] {
            let reply = json!({ "version": version });
            assert_eq!(
                gives_logprobs(ServerKind::Ollama, Some(&reply)),
                gives,
                "{version}"
            );
        }
        assert!(!gives_logprobs(
            ServerKind::Ollama,
            Some(&json!({"version": 12}))
        ));
        // Nothing read: a configured kind is taken to be recent; the version matters for Ollama only.
        assert!(ServerKind::ALL.iter().all(|&k| gives_logprobs(k, None)));
        let old = json!({"version": "0.12.10"});
        assert!(gives_logprobs(ServerKind::LlamaServer, Some(&old)));
    }
}
