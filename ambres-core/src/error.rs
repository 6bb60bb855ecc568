//! The one error type of ambres.
//!
//! Every variant is something a caller can act on. Backends keep private error enums and map them into
//! [`Error`]; no backend type appears here.

use std::path::PathBuf;
use std::time::Duration;

/// A boxed error source, kept for `Error::source()` chains.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// The result type of ambres.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in ambres.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The backend or component cannot do what was asked (for example images on a text-only model).
    #[error("unsupported: {what}")]
    #[non_exhaustive]
    Unsupported {
        /// What was asked for.
        what: String,
    },

    /// The JSON Schema is not valid JSON Schema, or not valid JSON at all.
    #[error("invalid schema at `{pointer}`: {reason}")]
    #[non_exhaustive]
    InvalidSchema {
        /// JSON pointer of the offending part of the schema (`""` for the root).
        pointer: String,
        /// What is wrong.
        reason: String,
    },

    /// The schema uses a keyword that would change which instances are valid and that the compiler does not
    /// support. It is refused instead of silently ignored.
    #[error("unsupported schema keyword `{keyword}` at `{pointer}`")]
    #[non_exhaustive]
    UnsupportedSchemaKeyword {
        /// The keyword, e.g. `uniqueItems`.
        keyword: String,
        /// JSON pointer of the schema object holding it.
        pointer: String,
    },

    /// A documented resource limit of the decoding engine was exceeded (recursion depth, regex size, DFA
    /// states, index size).
    #[error("limit `{limit}` exceeded: {detail}")]
    #[non_exhaustive]
    LimitExceeded {
        /// Name of the limit, as in [`crate::decoding::CompileOptions`].
        limit: &'static str,
        /// What exceeded it, with the numbers.
        detail: String,
    },

    /// A regular expression (given directly or produced from a schema) could not be compiled.
    #[error("invalid regex: {reason}")]
    #[non_exhaustive]
    InvalidRegex {
        /// What the regex engine said.
        reason: String,
    },

    /// A vocabulary could not be built or does not fit the request (missing EOS, bad tokenizer file, …).
    #[error("vocabulary: {reason}")]
    #[non_exhaustive]
    Vocabulary {
        /// What is wrong.
        reason: String,
    },

    /// A token was fed to a guide that does not allow it in its current state.
    #[error("token {token} is not allowed in the current decoding state")]
    #[non_exhaustive]
    TokenRejected {
        /// The rejected token id.
        token: u32,
    },

    /// A model reply does not validate against the schema it was asked for. Carries the raw text.
    #[error("reply violates its schema: {reason}; raw reply: {raw:?}")]
    #[non_exhaustive]
    SchemaViolation {
        /// The raw text the model or server produced.
        raw: String,
        /// Why it is invalid.
        reason: String,
    },

    /// Model text that should be in a known format (JSON, Molmo points) could not be parsed.
    #[error("malformed model output: {reason}; text: {text:?}")]
    #[non_exhaustive]
    MalformedOutput {
        /// The text.
        text: String,
        /// What is wrong with it.
        reason: String,
    },

    /// The model or backend failed while running.
    #[error("{backend} backend: {message}")]
    #[non_exhaustive]
    Model {
        /// Which backend (e.g. `llama-cpp`).
        backend: &'static str,
        /// What happened.
        message: String,
        /// The underlying error, if any.
        #[source]
        source: Option<BoxError>,
    },

    /// A model file is missing, unreadable or of the wrong kind.
    #[error("model file {}: {reason}", path.display())]
    #[non_exhaustive]
    ModelFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// An image could not be decoded or is unsupported.
    #[error("image: {reason}")]
    #[non_exhaustive]
    Image {
        /// What is wrong.
        reason: String,
        /// The decoder's error, if any.
        #[source]
        source: Option<BoxError>,
    },

    /// An operation did not finish in time.
    #[error("timed out after {after:?}: {what}")]
    #[non_exhaustive]
    Timeout {
        /// What timed out.
        what: String,
        /// The limit that was hit.
        after: Duration,
    },

    /// A request was cancelled before it finished (its caller gave up; see
    /// [`LocalVlm::generate_cancellable`](crate::model::LocalVlm::generate_cancellable)).
    #[error("cancelled: {what}")]
    #[non_exhaustive]
    Cancelled {
        /// What was cancelled.
        what: String,
    },

    /// A remote server answered with an error or could not be reached. Never carries credentials.
    #[error("remote: {message}")]
    #[non_exhaustive]
    Remote {
        /// HTTP status, when the server answered.
        status: Option<u16>,
        /// What happened, including the server's own message when it sent one.
        message: String,
        /// Whether sending the same request again may succeed ([`Error::is_retryable`]): set from the status
        /// by [`Error::remote`], from what the backend knows by [`Error::with_retryable`].
        retryable: bool,
        /// The underlying error, if any.
        #[source]
        source: Option<BoxError>,
    },

    /// Generation stopped at the token limit before the output was complete.
    #[error("reply truncated at {max_tokens} tokens; partial text: {partial:?}")]
    #[non_exhaustive]
    Truncated {
        /// The limit.
        max_tokens: usize,
        /// What was generated.
        partial: String,
    },

    /// A dataset folder or file is missing or inconsistent.
    #[error("dataset {}: {reason}", path.display())]
    #[non_exhaustive]
    Dataset {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// A chat request is malformed (no messages, a token limit of 0, a temperature or top-p out of range,
    /// an empty stop string, a log-probability count of 0 or above
    /// [`ChatRequest::MAX_TOP_LOGPROBS`](crate::model::ChatRequest::MAX_TOP_LOGPROBS)). Every backend
    /// gives this same error, from [`ChatRequest::validate`](crate::model::ChatRequest::validate), before
    /// any work.
    #[error("invalid request: `{field}` {reason}")]
    #[non_exhaustive]
    InvalidRequest {
        /// The request field at fault (`max_tokens`, `temperature`, `top_p`, `stop`, `top_logprobs`,
        /// `messages`).
        field: &'static str,
        /// What is wrong, with the value.
        reason: String,
    },

    /// Geometry that cannot be used: a box with swapped corners, a coordinate that is not a number, a
    /// segmentation prompt with nothing to segment, a mask that does not fit its image.
    #[error("geometry: {reason}")]
    #[non_exhaustive]
    InvalidGeometry {
        /// What is wrong, with the numbers.
        reason: String,
    },

    /// A setting is invalid.
    #[error("configuration: {reason}")]
    #[non_exhaustive]
    Config {
        /// What is wrong.
        reason: String,
    },

    /// A file could not be read or written.
    #[error("I/O on {}: {source}", path.display())]
    #[non_exhaustive]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    /// An [`Error::Unsupported`] with the given description.
    pub fn unsupported(what: impl Into<String>) -> Self {
        Error::Unsupported { what: what.into() }
    }

    /// An [`Error::Config`] with the given reason.
    pub fn config(reason: impl Into<String>) -> Self {
        Error::Config {
            reason: reason.into(),
        }
    }

    /// An [`Error::InvalidGeometry`] with the given reason.
    pub fn geometry(reason: impl Into<String>) -> Self {
        Error::InvalidGeometry {
            reason: reason.into(),
        }
    }

    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`Error::Model`] for `backend` without a source.
    pub fn model(backend: &'static str, message: impl Into<String>) -> Self {
        Error::Model {
            backend,
            message: message.into(),
            source: None,
        }
    }

    /// An [`Error::InvalidRequest`] for request field `field`.
    pub fn invalid_request(field: &'static str, reason: impl Into<String>) -> Self {
        Error::InvalidRequest {
            field,
            reason: reason.into(),
        }
    }

    /// Whether trying the same thing again later may succeed: a [`Error::Timeout`], or an
    /// [`Error::Remote`] whose backend says so (by default, see [`Error::remote`]: a transport failure with
    /// no HTTP status, a request timeout (408), rate limiting (429) or a server error (5xx)). Everything
    /// else (bad input, unsupported features, schema violations, model files, client errors 4xx) fails the
    /// same way again.
    pub fn is_retryable(&self) -> bool {
        match self {
            Error::Timeout { .. } => true,
            Error::Remote { retryable, .. } => *retryable,
            _ => false,
        }
    }

    /// Sets whether an [`Error::Remote`] is worth retrying, for a backend that knows better than the
    /// status (a DNS failure or a malformed reply has no status and fails again); other errors are
    /// returned unchanged.
    pub fn with_retryable(mut self, yes: bool) -> Self {
        if let Error::Remote { retryable, .. } = &mut self {
            *retryable = yes;
        }
        self
    }

    /// An [`Error::InvalidSchema`] at JSON pointer `pointer`.
    pub fn invalid_schema(pointer: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidSchema {
            pointer: pointer.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::InvalidRegex`].
    pub fn invalid_regex(reason: impl Into<String>) -> Self {
        Error::InvalidRegex {
            reason: reason.into(),
        }
    }

    /// An [`Error::Vocabulary`].
    pub fn vocabulary(reason: impl Into<String>) -> Self {
        Error::Vocabulary {
            reason: reason.into(),
        }
    }

    /// An [`Error::SchemaViolation`] for the raw text `raw`.
    pub fn schema_violation(raw: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::SchemaViolation {
            raw: raw.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Model`] for `backend` caused by `source`.
    pub fn model_with_source(
        backend: &'static str,
        message: impl Into<String>,
        source: impl Into<BoxError>,
    ) -> Self {
        Error::Model {
            backend,
            message: message.into(),
            source: Some(source.into()),
        }
    }

    /// An [`Error::ModelFile`] for `path`.
    pub fn model_file(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::ModelFile {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Image`], with the decoder's error when there is one.
    pub fn image(reason: impl Into<String>, source: Option<BoxError>) -> Self {
        Error::Image {
            reason: reason.into(),
            source,
        }
    }

    /// An [`Error::Timeout`]: `what` did not finish within `after`.
    pub fn timeout(what: impl Into<String>, after: Duration) -> Self {
        Error::Timeout {
            what: what.into(),
            after,
        }
    }

    /// An [`Error::Remote`], with the HTTP status when the server answered; retryable when there is no
    /// status (a transport failure) or it is 408, 429 or 5xx ([`Error::with_retryable`] overrides it).
    pub fn remote(
        status: Option<u16>,
        message: impl Into<String>,
        source: Option<BoxError>,
    ) -> Self {
        Error::Remote {
            status,
            message: message.into(),
            retryable: status.is_none_or(|s| s == 408 || s == 429 || (500..600).contains(&s)),
            source,
        }
    }

    /// An [`Error::Truncated`]: the limit `max_tokens` cut the reply at `partial`.
    pub fn truncated(max_tokens: usize, partial: impl Into<String>) -> Self {
        Error::Truncated {
            max_tokens,
            partial: partial.into(),
        }
    }

    /// An [`Error::Cancelled`].
    pub fn cancelled(what: impl Into<String>) -> Self {
        Error::Cancelled { what: what.into() }
    }

    /// An [`Error::Dataset`] for `path`.
    pub fn dataset(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Dataset {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::MalformedOutput`].
    pub fn malformed(text: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::MalformedOutput {
            text: text.into(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retryable_errors_are_transient_ones() {
        let remote = |status| Error::remote(status, "x", None);
        for retryable in [
            remote(None),
            remote(Some(408)),
            remote(Some(429)),
            remote(Some(500)),
            remote(Some(503)),
            remote(Some(400)).with_retryable(true),
            Error::Timeout {
                what: "chat".into(),
                after: Duration::from_secs(1),
            },
        ] {
            assert!(retryable.is_retryable(), "{retryable}");
        }
        for permanent in [
            remote(Some(400)),
            remote(Some(401)),
            remote(Some(404)),
            remote(None).with_retryable(false),
            Error::invalid_request("max_tokens", "must be at least 1"),
            Error::unsupported("images"),
            Error::config("bad"),
            Error::model("local", "crashed"),
        ] {
            assert!(!permanent.is_retryable(), "{permanent}");
        }
    }
}
