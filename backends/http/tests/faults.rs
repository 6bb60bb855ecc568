//! The HTTP backend against a fault-injecting server on 127.0.0.1: each fault gives an exact error kind and
//! an exact number of requests. Every wait is bounded (tokio timeouts around anything that could hang).

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use ambres_core::Error;
use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, FinishReason, Message, Vlm};
use ambres_http::{
    ApiKey, FailureKind, HttpVlm, HttpVlmBuilder, RetryPolicy, ServerKind, attempts, failure_kind,
};
use serde_json::json;
use support::{Canned, FaultServer, Step};

/// Fast retries so tests take milliseconds: 3 retries, 1–4 ms backoff.
fn quick_retry() -> RetryPolicy {
    RetryPolicy::default()
        .with_max_retries(3)
        .with_backoff(Duration::from_millis(1), Duration::from_millis(4))
        .with_max_retry_after(Duration::from_secs(5))
}

fn client_for(server: &FaultServer) -> HttpVlmBuilder {
    HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("test-model")
        .with_server_kind(Some(ServerKind::OpenAi))
        .with_retry(quick_retry())
        .with_jitter_seed(5)
        .with_timeout(Duration::from_secs(5))
}

fn task_objects_schema() -> serde_json::Value {
    json!({
        "type": "object",
        "properties": {"task_objects": {"type": "array", "items": {"type": "string"}}},
        "required": ["task_objects"],
        "additionalProperties": false
    })
}

fn turn1() -> ChatRequest {
    ChatRequest::new(vec![Message::user(
        "TASK DESCRIPTION: Put the block in the bowl.",
    )])
    .with_constraint(Constraint::JsonSchema(task_objects_schema()))
    .with_max_tokens(64)
}

/// Runs `future` with a hard 20 s bound so no test can hang.
async fn bounded<T>(future: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(20), future)
        .await
        .expect("test step took over 20 s")
}

#[tokio::test]
async fn a_valid_reply_comes_back_validated() {
    let server = FaultServer::start(Step::Reply(Canned::completion(
        r#"{"task_objects":["block","bowl"]}"#,
    )))
    .await;
    let vlm = client_for(&server).build().unwrap();
    let reply = bounded(vlm.chat(turn1())).await.unwrap();
    assert_eq!(reply.text(), r#"{"task_objects":["block","bowl"]}"#);
    assert_eq!(reply.finish(), FinishReason::Stop);
    assert_eq!(reply.generated_tokens(), Some(3));
    assert_eq!(server.chat_hits(), 1);
    let body = server.last_chat_body();
    assert_eq!(body["model"], "test-model");
    assert_eq!(
        body["response_format"]["json_schema"]["schema"],
        task_objects_schema()
    );
}

#[tokio::test]
async fn server_error_then_success_is_retried_once() {
    let server =
        FaultServer::start(Step::Reply(Canned::completion(r#"{"task_objects":[]}"#))).await;
    server.plan([Step::Reply(Canned::error(500, "warming up"))]);
    let vlm = client_for(&server).build().unwrap();
    let reply = bounded(vlm.chat(turn1())).await.unwrap();
    assert_eq!(reply.text(), r#"{"task_objects":[]}"#);
    assert_eq!(server.chat_hits(), 2);
}

#[tokio::test]
async fn persistent_server_errors_stop_after_the_retry_budget() {
    let server = FaultServer::start(Step::Reply(Canned::error(503, "overloaded, try later"))).await;
    let vlm = client_for(&server).build().unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(failure_kind(&err), Some(FailureKind::HttpStatus));
    assert_eq!(attempts(&err), Some(4));
    assert!(
        matches!(
            err,
            Error::Remote {
                status: Some(503),
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("overloaded, try later"), "{err}");
    assert_eq!(server.chat_hits(), 4, "1 request + 3 retries");
}

#[tokio::test]
async fn client_errors_are_never_retried_and_carry_the_servers_message() {
    for (status, message) in [
        (400, "schema has unsupported keyword"),
        (401, "invalid token"),
        (404, "The model `nope` does not exist."),
        (422, "max_tokens too large"),
    ] {
        let server = FaultServer::start(Step::Reply(Canned::error(status, message))).await;
        let vlm = client_for(&server).build().unwrap();
        let err = bounded(vlm.chat(turn1())).await.unwrap_err();
        assert_eq!(
            failure_kind(&err),
            Some(FailureKind::HttpStatus),
            "{status}"
        );
        assert_eq!(attempts(&err), Some(1));
        match &err {
            Error::Remote {
                status: Some(got),
                message: text,
                ..
            } => {
                assert_eq!(*got, status);
                assert!(text.contains(message), "{text}");
            }
            other => panic!("expected Remote for {status}, got {other:?}"),
        }
        assert_eq!(server.chat_hits(), 1, "{status} must not be retried");
    }
}

#[tokio::test]
async fn too_many_requests_honours_retry_after() {
    let server =
        FaultServer::start(Step::Reply(Canned::completion(r#"{"task_objects":[]}"#))).await;
    server.plan([Step::Reply(
        Canned::error(429, "rate limited").with_header("retry-after", "1"),
    )]);
    let vlm = client_for(&server).build().unwrap();
    let started = Instant::now();
    bounded(vlm.chat(turn1())).await.unwrap();
    // The backoff alone is at most 4 ms: only the header explains a wait of a second.
    assert!(
        started.elapsed() >= Duration::from_millis(950),
        "{:?}",
        started.elapsed()
    );
    assert_eq!(server.chat_hits(), 2);
}

#[tokio::test]
async fn retry_after_beyond_the_limit_fails_at_once() {
    let server = FaultServer::start(Step::Reply(
        Canned::error(429, "quota exhausted").with_header("retry-after", "3600"),
    ))
    .await;
    let vlm = client_for(&server).build().unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert!(
        matches!(
            err,
            Error::Remote {
                status: Some(429),
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("3600 s"), "{err}");
    assert_eq!(server.chat_hits(), 1);
}

#[tokio::test]
async fn a_malformed_body_is_an_invalid_body_error_not_retried() {
    let server = FaultServer::start(Step::Reply(Canned::text(200, "{\"choices\": [tru"))).await;
    let vlm = client_for(&server).build().unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(
        failure_kind(&err),
        Some(FailureKind::InvalidBody),
        "{err:?}"
    );
    assert!(err.to_string().contains("not a chat completion"), "{err}");
    assert_eq!(server.chat_hits(), 1);
}

#[tokio::test]
async fn no_choices_is_its_own_error() {
    let server = FaultServer::start(Step::Reply(Canned::json(200, json!({"choices": []})))).await;
    let vlm = client_for(&server).build().unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(failure_kind(&err), Some(FailureKind::NoChoices), "{err:?}");
    assert_eq!(server.chat_hits(), 1);
}

#[tokio::test]
async fn a_reply_that_ignores_the_schema_is_a_violation_with_the_raw_text() {
    let raw = "Sure! The objects are the block and the bowl.";
    let server = FaultServer::start(Step::Reply(Canned::completion(raw))).await;
    let vlm = client_for(&server).build().unwrap();
    match bounded(vlm.chat(turn1())).await {
        Err(Error::SchemaViolation { raw: got, .. }) => assert_eq!(got, raw),
        other => panic!("expected a schema violation, got {other:?}"),
    }
    let wrong_shape = r#"{"task_objects":"block"}"#;
    server.plan([Step::Reply(Canned::completion(wrong_shape))]);
    match bounded(vlm.chat(turn1())).await {
        Err(Error::SchemaViolation {
            raw: got, reason, ..
        }) => {
            assert_eq!(got, wrong_shape);
            assert!(reason.contains("task_objects"), "{reason}");
        }
        other => panic!("expected a schema violation, got {other:?}"),
    }
    assert_eq!(server.chat_hits(), 2, "violations are not retried");
}

#[tokio::test]
async fn regex_constraints_are_sent_to_vllm_and_checked() {
    let point = r#"<point x="61.5" y="40.6" alt="cup">cup</point>"#;
    let server = FaultServer::start(Step::Reply(Canned::completion(point))).await;
    let vlm = client_for(&server)
        .with_server_kind(Some(ServerKind::Vllm))
        .build()
        .unwrap();
    assert!(vlm.capabilities().regex());
    // Core's constraint for Molmo's point syntax.
    let pattern = ambres_core::pointing::point_regex();
    let request = ChatRequest::new(vec![Message::user("Find the cup.")])
        .with_constraint(ambres_core::pointing::point_constraint());
    let reply = bounded(vlm.chat(request.clone())).await.unwrap();
    assert_eq!(reply.text(), point);
    assert_eq!(
        server.last_chat_body()["structured_outputs"]["regex"],
        pattern
    );
    server.plan([Step::Reply(Canned::completion("There is a cup."))]);
    let err = bounded(vlm.chat(request.clone())).await.unwrap_err();
    assert!(matches!(err, Error::SchemaViolation { .. }), "{err:?}");

    // A server that cannot enforce regexes refuses up front, sending nothing.
    let llama = client_for(&server)
        .with_server_kind(Some(ServerKind::LlamaServer))
        .build()
        .unwrap();
    assert!(!llama.capabilities().regex());
    let hits = server.chat_hits();
    let err = bounded(llama.chat(request)).await.unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
    assert_eq!(server.chat_hits(), hits);
}

#[tokio::test]
async fn finish_reason_length_truncates_an_incomplete_constrained_reply() {
    let server = FaultServer::start(Step::Reply(Canned::completion_with(
        r#"{"task_objects":["blo"#,
        "length",
    )))
    .await;
    let vlm = client_for(&server).build().unwrap();
    match bounded(vlm.chat(turn1())).await {
        Err(Error::Truncated {
            max_tokens,
            partial,
            ..
        }) => {
            assert_eq!(max_tokens, 64);
            assert_eq!(partial, r#"{"task_objects":["blo"#);
        }
        other => panic!("expected Truncated, got {other:?}"),
    }
    // Unconstrained, the limit is a normal end (KnowNo asks for exactly one token).
    server.plan([Step::Reply(Canned::completion_with("B", "length"))]);
    let one_token =
        ChatRequest::new(vec![Message::user("Answer with a letter.")]).with_max_tokens(1);
    let reply = bounded(vlm.chat(one_token)).await.unwrap();
    assert_eq!((reply.text(), reply.finish()), ("B", FinishReason::Length));
    // Constrained and complete at the limit: kept, marked `Length`.
    server.plan([Step::Reply(Canned::completion_with(
        r#"{"task_objects":[]}"#,
        "length",
    ))]);
    let reply = bounded(vlm.chat(turn1())).await.unwrap();
    assert_eq!(reply.finish(), FinishReason::Length);
}

#[tokio::test]
async fn a_dropped_connection_is_retried_then_succeeds() {
    let server =
        FaultServer::start(Step::Reply(Canned::completion(r#"{"task_objects":[]}"#))).await;
    server.plan([Step::Drop, Step::Drop]);
    let vlm = client_for(&server).build().unwrap();
    bounded(vlm.chat(turn1())).await.unwrap();
    assert_eq!(server.chat_hits(), 3);
}

#[tokio::test]
async fn connections_that_always_drop_give_connection_closed() {
    let server = FaultServer::start(Step::Drop).await;
    let vlm = client_for(&server).build().unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(
        failure_kind(&err),
        Some(FailureKind::ConnectionClosed),
        "{err:?}"
    );
    assert_eq!(attempts(&err), Some(4));
    assert_eq!(server.chat_hits(), 4);
}

#[tokio::test]
async fn a_slow_server_times_out_without_retry() {
    let server = FaultServer::start(Step::Slow(
        Duration::from_secs(10),
        Canned::completion(r#"{"task_objects":[]}"#),
    ))
    .await;
    let vlm = client_for(&server)
        .with_timeout(Duration::from_millis(300))
        .build()
        .unwrap();
    let started = Instant::now();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    match err {
        Error::Timeout { after, .. } => assert_eq!(after, Duration::from_millis(300)),
        other => panic!("expected Timeout, got {other:?}"),
    }
    assert!(started.elapsed() < Duration::from_secs(5));
    assert_eq!(server.chat_hits(), 1);
}

#[tokio::test]
async fn connection_refused_is_typed_and_retried() {
    // Bind then release a port: nothing listens there afterwards.
    let port = {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.local_addr().unwrap().port()
    };
    let vlm = HttpVlm::builder()
        .with_base_url(format!("http://127.0.0.1:{port}/v1"))
        .with_model("m")
        .with_server_kind(Some(ServerKind::OpenAi))
        .with_retry(quick_retry().with_max_retries(2))
        .build()
        .unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(
        failure_kind(&err),
        Some(FailureKind::ConnectionRefused),
        "{err:?}"
    );
    assert_eq!(attempts(&err), Some(3));
    assert!(err.to_string().contains("connection refused"), "{err}");
}

#[tokio::test]
async fn dns_failure_is_typed_and_not_retried() {
    // `.invalid` never resolves (RFC 6761); the resolver fails locally.
    let vlm = HttpVlm::builder()
        .with_base_url("http://ambres-no-such-host.invalid:8000/v1")
        .with_model("m")
        .with_server_kind(Some(ServerKind::OpenAi))
        .with_retry(quick_retry())
        .build()
        .unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    assert_eq!(failure_kind(&err), Some(FailureKind::DnsFailure), "{err:?}");
    assert_eq!(attempts(&err), Some(1));
    assert!(err.to_string().contains("could not resolve"), "{err}");
}

// A paused clock: the server's 40 ms only pass once every task is idle, that is once every request the
// limit lets through has reached the server. So the peak is exactly the limit however loaded the machine
// is, and a broken limit lets all 12 in before any reply.
#[tokio::test(start_paused = true)]
async fn the_concurrency_limit_holds() {
    let server = FaultServer::start(Step::Slow(
        Duration::from_millis(40),
        Canned::completion(r#"{"task_objects":[]}"#),
    ))
    .await;
    let vlm = Arc::new(client_for(&server).with_max_concurrent(3).build().unwrap());
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..12 {
        let vlm = Arc::clone(&vlm);
        tasks.spawn(async move { vlm.chat(turn1()).await });
    }
    bounded(async {
        while let Some(result) = tasks.join_next().await {
            result.unwrap().unwrap();
        }
    })
    .await;
    assert_eq!(server.chat_hits(), 12);
    assert_eq!(server.peak_in_flight(), 3);
}

#[tokio::test]
async fn dropping_the_future_cancels_the_request_and_frees_its_slot() {
    let server =
        FaultServer::start(Step::Reply(Canned::completion(r#"{"task_objects":[]}"#))).await;
    server.plan([Step::Slow(
        Duration::from_secs(30),
        Canned::completion(r#"{"task_objects":["late"]}"#),
    )]);
    let vlm = client_for(&server).with_max_concurrent(1).build().unwrap();
    {
        let pending = vlm.chat(turn1());
        let outcome = tokio::time::timeout(Duration::from_millis(200), pending).await;
        assert!(outcome.is_err(), "the slow request cannot have finished");
    } // the future is dropped here
    // The only slot is free again: a second request goes through at once.
    let reply = bounded(vlm.chat(turn1())).await.unwrap();
    assert_eq!(reply.text(), r#"{"task_objects":[]}"#);
    // And the server saw the first client go away.
    bounded(async {
        while server.abandoned() == 0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    assert_eq!(server.abandoned(), 1);
    assert_eq!(server.in_flight(), 0);
}

#[tokio::test]
async fn the_api_key_is_sent_but_never_shown() {
    const KEY: &str = "sk-test-7f3a9c-DO-NOT-LEAK";
    let server = FaultServer::start(Step::Reply(Canned::error(
        401,
        &format!("Incorrect API key provided: {KEY}"),
    )))
    .await;
    let logs = capture_logs();
    let vlm = client_for(&server)
        .with_api_key(ApiKey::new(KEY))
        .build()
        .unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    let received = server.received();
    assert_eq!(
        received[0].headers.get("authorization").map(String::as_str),
        Some(format!("Bearer {KEY}").as_str())
    );
    let mut shown = format!("{err} {err:?} {vlm:?}");
    let mut source = std::error::Error::source(&err);
    while let Some(s) = source {
        shown.push_str(&format!(" {s} {s:?}"));
        source = s.source();
    }
    shown.push_str(&logs.text());
    assert!(!shown.contains(KEY), "the key leaked: {shown}");
    assert!(shown.contains("[redacted]"), "{shown}");

    // Retries log warnings: still no key.
    let flaky =
        FaultServer::start(Step::Reply(Canned::error(500, &format!("bad key {KEY}")))).await;
    let vlm = client_for(&flaky)
        .with_api_key(ApiKey::new(KEY))
        .build()
        .unwrap();
    let err = bounded(vlm.chat(turn1())).await.unwrap_err();
    let all = format!("{err} {err:?} {}", logs.text());
    assert!(all.contains("retrying"), "retries are logged: {all}");
    assert!(!all.contains(KEY), "the key leaked: {all}");
}

#[tokio::test]
async fn logprobs_are_mapped_to_steps() {
    let completion = json!({
        "choices": [{
            "message": {"role": "assistant", "content": "B"},
            "finish_reason": "stop",
            "logprobs": {"content": [{"token": "B", "logprob": -0.2, "top_logprobs": [
                {"token": "B", "logprob": -0.2}, {"token": "A", "logprob": -1.9},
                {"token": "E", "logprob": -3.0}
            ]}]}
        }]
    });
    let server = FaultServer::start(Step::Reply(Canned::json(200, completion))).await;
    let vlm = client_for(&server).build().unwrap();
    let request = ChatRequest::new(vec![Message::user(
        "Which option is correct? Answer with a single letter.",
    )])
    .with_max_tokens(1)
    .with_top_logprobs(5);
    let reply = bounded(vlm.chat(request)).await.unwrap();
    let steps = reply.logprobs().unwrap();
    assert_eq!(steps[0].chosen.token, "B");
    let letters: Vec<&str> = steps[0].top.iter().map(|t| t.token.as_str()).collect();
    assert_eq!(letters, ["B", "A", "E"]);
    assert!((steps[0].top[1].logprob + 1.9).abs() < 1e-6);
    let body = server.last_chat_body();
    assert_eq!(body["logprobs"], true);
    assert_eq!(body["top_logprobs"], 5);

    // Asked for log-probabilities from a kind that gives them, and got none: a typed remote failure
    // saying how to configure such a server, not an empty list.
    server.plan([Step::Reply(Canned::completion("B"))]);
    let request =
        ChatRequest::new(vec![Message::user("Answer with a letter.")]).with_top_logprobs(5);
    let err = bounded(vlm.chat(request)).await.unwrap_err();
    assert_eq!(
        failure_kind(&err),
        Some(FailureKind::MissingLogprobs),
        "{err:?}"
    );
    assert!(err.to_string().contains("with_logprobs"), "{err}");
}

/// What the one process-wide subscriber wrote on this thread.
///
/// A scoped subscriber (`tracing::subscriber::set_default`) is not enough
/// here: tracing caches each call site's interest process-wide, and a test
/// on another thread that reaches the retry warning first, while no scoped
/// subscriber is registered, can leave it cached as "never" (CI saw the
/// warning missing once). A global subscriber, installed once, makes every
/// call site always interesting; writing into a per-thread buffer keeps the
/// tests apart, since each `#[tokio::test]` runs its futures, and the
/// connection tasks they spawn, on its own thread.
struct LogBuffer;

thread_local! {
    static LOGS: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

struct ThreadWriter;

impl std::io::Write for ThreadWriter {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        LOGS.with(|logs| logs.borrow_mut().extend_from_slice(bytes));
        Ok(bytes.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl LogBuffer {
    fn text(&self) -> String {
        LOGS.with(|logs| String::from_utf8_lossy(&logs.borrow()).into_owned())
    }
}

/// Installs the global subscriber (once) and empties this thread's buffer.
fn capture_logs() -> LogBuffer {
    static INSTALLED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    INSTALLED.get_or_init(|| {
        let subscriber = tracing_subscriber::fmt()
            .with_max_level(tracing::Level::TRACE)
            .with_ansi(false)
            .with_writer(|| ThreadWriter)
            .finish();
        tracing::subscriber::set_global_default(subscriber)
            .expect("no other global subscriber in this test binary");
    });
    LOGS.with(|logs| logs.borrow_mut().clear());
    LogBuffer
}
