//! What went wrong talking to a server: a typed [`FailureKind`] carried as the `source` of
//! [`Error::Remote`], the mapping from `reqwest` errors, and extraction of the server's own message.
//!
//! Nothing here ever holds the API key: messages taken from a server are scrubbed of it before they are
//! stored (some servers echo the key they refused).

use std::fmt;

use ambres_core::Error;
use ambres_core::error::BoxError;

/// The kind of a failed exchange with a server, found with [`failure_kind`] on an [`Error::Remote`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum FailureKind {
    /// Nothing listens at the address (TCP connection refused). Retried.
    ConnectionRefused,
    /// The host name could not be resolved. Not retried (it will not change in milliseconds).
    DnsFailure,
    /// Another failure while connecting (unreachable network, TLS handshake). Retried.
    Connect,
    /// The connection closed or reset before the whole response arrived. Retried.
    ConnectionClosed,
    /// The server answered with an HTTP error status; the message carries the server's own words.
    /// Retried for 408, 429, 500, 502, 503 and 504, never for other statuses.
    HttpStatus,
    /// The server answered 2xx with a body that is not the expected JSON.
    InvalidBody,
    /// The completion has no choices.
    NoChoices,
    /// The server stopped the reply for a reason other than the end or the token limit (e.g.
    /// `content_filter`).
    Refused,
    /// Log-probabilities were asked for from a server said (or detected) to give them, and the reply has
    /// none. Not retried; build the client with `with_logprobs(Some(false))` if the server cannot give them.
    MissingLogprobs,
    /// Any other transport failure.
    Transport,
}

impl FailureKind {
    /// Whether a request that failed this way is worth sending again.
    pub fn is_retryable(self, status: Option<u16>) -> bool {
        match self {
            FailureKind::ConnectionRefused
            | FailureKind::Connect
            | FailureKind::ConnectionClosed => true,
            FailureKind::HttpStatus => status.is_some_and(is_retryable_status),
            FailureKind::DnsFailure
            | FailureKind::InvalidBody
            | FailureKind::NoChoices
            | FailureKind::Refused
            | FailureKind::MissingLogprobs
            | FailureKind::Transport => false,
        }
    }

    fn as_str(self) -> &'static str {
        match self {
            FailureKind::ConnectionRefused => "connection refused",
            FailureKind::DnsFailure => "DNS failure",
            FailureKind::Connect => "connect failure",
            FailureKind::ConnectionClosed => "connection closed",
            FailureKind::HttpStatus => "HTTP error",
            FailureKind::InvalidBody => "invalid body",
            FailureKind::NoChoices => "no choices",
            FailureKind::Refused => "reply refused",
            FailureKind::MissingLogprobs => "no log-probabilities",
            FailureKind::Transport => "transport failure",
        }
    }
}

impl fmt::Display for FailureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// HTTP statuses that may change when the same request is sent again.
pub(crate) fn is_retryable_status(status: u16) -> bool {
    matches!(status, 408 | 429 | 500 | 502 | 503 | 504)
}

/// The `source` of every [`Error::Remote`] this crate returns: the kind, how many attempts were made, and
/// the transport error underneath, if any.
#[derive(Debug, thiserror::Error)]
#[error("{kind} after {attempts} attempt(s)")]
pub struct RemoteFailure {
    kind: FailureKind,
    attempts: u32,
    #[source]
    source: Option<BoxError>,
}

impl RemoteFailure {
    /// What went wrong.
    pub fn kind(&self) -> FailureKind {
        self.kind
    }

    /// How many requests were sent (1 when there was no retry).
    pub fn attempts(&self) -> u32 {
        self.attempts
    }
}

/// The [`FailureKind`] of an error returned by this crate's backend, when it is an [`Error::Remote`].
pub fn failure_kind(error: &Error) -> Option<FailureKind> {
    remote_failure(error).map(RemoteFailure::kind)
}

/// How many requests were sent before `error` was returned, when it is an [`Error::Remote`] of this crate.
pub fn attempts(error: &Error) -> Option<u32> {
    remote_failure(error).map(RemoteFailure::attempts)
}

fn remote_failure(error: &Error) -> Option<&RemoteFailure> {
    match error {
        Error::Remote {
            source: Some(source),
            ..
        } => source.downcast_ref::<RemoteFailure>(),
        _ => None,
    }
}

/// A failed exchange before it becomes an [`Error`]: kept while deciding whether to retry.
#[derive(Debug)]
pub(crate) struct Failure {
    pub(crate) kind: FailureKind,
    pub(crate) status: Option<u16>,
    pub(crate) message: String,
    pub(crate) source: Option<BoxError>,
}

impl Failure {
    pub(crate) fn new(kind: FailureKind, message: impl Into<String>) -> Self {
        Failure {
            kind,
            status: None,
            message: message.into(),
            source: None,
        }
    }

    pub(crate) fn with_status(mut self, status: u16) -> Self {
        self.status = Some(status);
        self
    }

    pub(crate) fn retryable(&self) -> bool {
        self.kind.is_retryable(self.status)
    }

    /// The public error, after `attempts` requests.
    pub(crate) fn into_error(self, attempts: u32) -> Error {
        let retryable = self.retryable();
        let message = if attempts > 1 {
            format!("{} (after {attempts} attempts)", self.message)
        } else {
            self.message
        };
        Error::remote(
            self.status,
            message,
            Some(Box::new(RemoteFailure {
                kind: self.kind,
                attempts,
                source: self.source,
            })),
        )
        .with_retryable(retryable)
    }
}

/// What a `reqwest` error means here: either a timeout or a [`Failure`].
pub(crate) enum TransportOutcome {
    /// The connect or total timeout fired.
    Timeout {
        /// Whether it was the connect timeout.
        connecting: bool,
    },
    /// Anything else.
    Failed(Failure),
}

/// Classifies a `reqwest` error; `target` names the server (`host:port`) for the message.
pub(crate) fn classify(error: reqwest::Error, target: &str) -> TransportOutcome {
    if error.is_timeout() || chain_has(&error, is_io_timeout) {
        return TransportOutcome::Timeout {
            connecting: error.is_connect(),
        };
    }
    let (kind, message) = if chain_has(&error, is_dns_error) {
        (
            FailureKind::DnsFailure,
            format!("could not resolve the host of {target}"),
        )
    } else if chain_has(&error, |e| {
        io_kind(e) == Some(std::io::ErrorKind::ConnectionRefused)
    }) {
        (
            FailureKind::ConnectionRefused,
            format!("connection refused by {target} (is the server running?)"),
        )
    } else if error.is_connect() {
        (
            FailureKind::Connect,
            format!("could not connect to {target}"),
        )
    } else if chain_has(&error, is_closed_early) {
        (
            FailureKind::ConnectionClosed,
            format!("{target} closed the connection before the response was complete"),
        )
    } else {
        (
            FailureKind::Transport,
            format!("request to {target} failed"),
        )
    };
    let mut failure = Failure::new(kind, message);
    failure.source = Some(Box::new(error.without_url()));
    TransportOutcome::Failed(failure)
}

fn chain_has(
    error: &reqwest::Error,
    test: impl Fn(&(dyn std::error::Error + 'static)) -> bool,
) -> bool {
    let mut next: Option<&(dyn std::error::Error + 'static)> = Some(error);
    while let Some(e) = next {
        if test(e) {
            return true;
        }
        next = e.source();
    }
    false
}

fn io_kind(error: &(dyn std::error::Error + 'static)) -> Option<std::io::ErrorKind> {
    error
        .downcast_ref::<std::io::Error>()
        .map(std::io::Error::kind)
}

fn is_io_timeout(error: &(dyn std::error::Error + 'static)) -> bool {
    io_kind(error) == Some(std::io::ErrorKind::TimedOut)
}

/// The resolver's failure: hyper-util's connector wraps it in an error that reads "dns error".
fn is_dns_error(error: &(dyn std::error::Error + 'static)) -> bool {
    let text = error.to_string();
    text.starts_with("dns error") || text.contains("failed to lookup address information")
}

fn is_closed_early(error: &(dyn std::error::Error + 'static)) -> bool {
    if let Some(h) = error.downcast_ref::<hyper::Error>() {
        return h.is_incomplete_message() || h.is_closed() || h.is_canceled();
    }
    matches!(
        io_kind(error),
        Some(
            std::io::ErrorKind::ConnectionReset
                | std::io::ErrorKind::ConnectionAborted
                | std::io::ErrorKind::BrokenPipe
                | std::io::ErrorKind::UnexpectedEof
        )
    )
}

/// The most a server message is allowed to add to an error, in characters.
const MAX_SERVER_MESSAGE: usize = 500;

/// The server's own message from an error body: OpenAI/vLLM/llama-server `{"error": {"message": …}}`,
/// Ollama `{"error": "…"}`, vLLM's newer `{"message": …}`, FastAPI `{"detail": …}`, else the body text;
/// shortened and with `secret` removed.
pub(crate) fn server_message(body: &[u8], secret: Option<&str>) -> String {
    let text = match serde_json::from_slice::<serde_json::Value>(body) {
        Ok(json) => message_in(&json).unwrap_or_else(|| json.to_string()),
        Err(_) => String::from_utf8_lossy(body).trim().to_string(),
    };
    let text = if text.is_empty() {
        "(empty body)".to_string()
    } else {
        text
    };
    shorten(&redact(&text, secret), MAX_SERVER_MESSAGE)
}

fn message_in(json: &serde_json::Value) -> Option<String> {
    let as_text = |v: &serde_json::Value| match v {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Null => None,
        other => Some(other.to_string()),
    };
    if let Some(error) = json.get("error") {
        if let Some(message) = error.get("message") {
            return as_text(message);
        }
        return as_text(error);
    }
    json.get("message")
        .or_else(|| json.get("detail"))
        .and_then(as_text)
}

/// `text` with every occurrence of `secret` replaced.
pub(crate) fn redact(text: &str, secret: Option<&str>) -> String {
    match secret {
        Some(s) if !s.is_empty() && text.contains(s) => text.replace(s, "[redacted]"),
        _ => text.to_string(),
    }
}

/// At most `max` characters of `text`, marked when cut.
pub(crate) fn shorten(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        Some((cut, _)) => format!("{}…", &text[..cut]),
        None => text.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_messages_in_each_dialect() {
        let openai = br#"{"error":{"message":"model not found","type":"invalid_request_error"}}"#;
        assert_eq!(server_message(openai, None), "model not found");
        assert_eq!(
            server_message(br#"{"error":"no such model"}"#, None),
            "no such model"
        );
        let vllm = br#"{"object":"error","message":"bad schema","code":400}"#;
        assert_eq!(server_message(vllm, None), "bad schema");
        assert_eq!(
            server_message(br#"{"detail":"Not Found"}"#, None),
            "Not Found"
        );
        assert_eq!(server_message(b"  upstream down \n", None), "upstream down");
        assert_eq!(server_message(b"", None), "(empty body)");
        assert_eq!(server_message(br#"{"other":1}"#, None), r#"{"other":1}"#);
    }

    #[test]
    fn server_messages_never_carry_the_key() {
        let body = br#"{"error":{"message":"Incorrect API key provided: sk-abc123"}}"#;
        let message = server_message(body, Some("sk-abc123"));
        assert_eq!(message, "Incorrect API key provided: [redacted]");
    }

    #[test]
    fn long_messages_are_shortened_on_a_char_boundary() {
        let long = "é".repeat(MAX_SERVER_MESSAGE + 10);
        let short = server_message(long.as_bytes(), None);
        assert_eq!(short.chars().count(), MAX_SERVER_MESSAGE + 1);
        assert!(short.ends_with('…'));
    }

    #[test]
    fn retry_rules() {
        for status in [408, 429, 500, 502, 503, 504] {
            assert!(
                FailureKind::HttpStatus.is_retryable(Some(status)),
                "{status}"
            );
        }
        for status in [400, 401, 403, 404, 413, 422, 501, 505] {
            assert!(
                !FailureKind::HttpStatus.is_retryable(Some(status)),
                "{status}"
            );
        }
        assert!(FailureKind::ConnectionRefused.is_retryable(None));
        assert!(FailureKind::ConnectionClosed.is_retryable(None));
        assert!(!FailureKind::DnsFailure.is_retryable(None));
        assert!(!FailureKind::InvalidBody.is_retryable(Some(200)));
    }

    #[test]
    fn errors_expose_kind_and_attempts() {
        let error = Failure::new(FailureKind::HttpStatus, "server answered 503")
            .with_status(503)
            .into_error(3);
        assert_eq!(failure_kind(&error), Some(FailureKind::HttpStatus));
        assert_eq!(attempts(&error), Some(3));
        assert!(error.to_string().contains("after 3 attempts"), "{error}");
        assert!(matches!(
            error,
            Error::Remote {
                status: Some(503),
                ..
            }
        ));
        assert_eq!(failure_kind(&Error::config("x")), None);
    }

    #[test]
    fn errors_are_retryable_as_their_kind_says() {
        for (kind, status, retryable) in [
            (FailureKind::HttpStatus, Some(503), true),
            (FailureKind::HttpStatus, Some(400), false),
            (FailureKind::ConnectionRefused, None, true),
            (FailureKind::ConnectionClosed, None, true),
            (FailureKind::DnsFailure, None, false),
            (FailureKind::InvalidBody, None, false),
            (FailureKind::NoChoices, None, false),
            (FailureKind::Refused, None, false),
            (FailureKind::MissingLogprobs, None, false),
        ] {
            let mut failure = Failure::new(kind, "x");
            if let Some(status) = status {
                failure = failure.with_status(status);
            }
            let error = failure.into_error(1);
            assert_eq!(error.is_retryable(), retryable, "{kind} {status:?}");
        }
    }
}
