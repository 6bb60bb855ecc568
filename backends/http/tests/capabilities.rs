//! Capabilities are settled before any request and never change: what the server cannot give (regexes,
//! log-probabilities) is `Error::Unsupported` before anything is sent, whether the kind was configured,
//! detected by `connect`, or not known (`build` without a kind); and what happens when the probes fail.

mod support;

use std::time::Duration;

use ambres_core::Error;
use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, Message, Vlm};
use ambres_http::{HttpVlm, HttpVlmBuilder, RetryPolicy, ServerKind};
use serde_json::json;
use support::{Canned, FaultServer, Step};

async fn bounded<T>(future: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(20), future)
        .await
        .expect("test step took over 20 s")
}

/// A server whose chat answers one letter, with log-probabilities.
async fn letter_server() -> FaultServer {
    let completion = json!({
        "choices": [{
            "message": {"role": "assistant", "content": "B"},
            "finish_reason": "stop",
            "logprobs": {"content": [{"token": "B", "logprob": -0.2, "top_logprobs": [
                {"token": "B", "logprob": -0.2}, {"token": "A", "logprob": -1.9}
            ]}]}
        }]
    });
    FaultServer::start(Step::Reply(Canned::json(200, completion))).await
}

fn builder(server: &FaultServer) -> HttpVlmBuilder {
    HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_retry(RetryPolicy::none())
        .with_probe_timeout(Duration::from_secs(2))
}

fn knowno() -> ChatRequest {
    ChatRequest::new(vec![Message::user("A or B? Answer with one letter.")])
        .with_max_tokens(1)
        .with_top_logprobs(2)
}

fn located() -> ChatRequest {
    ChatRequest::new(vec![Message::user("Find the cup.")])
        .with_constraint(Constraint::Regex("<point .*".into()))
}

fn unsupported_message(result: ambres_core::Result<impl std::fmt::Debug>) -> String {
    match result {
        Err(e @ Error::Unsupported { .. }) => e.to_string(),
        other => panic!("expected Error::Unsupported, got {other:?}"),
    }
}

/// The route that makes the fault server look like vLLM (serving `molmo`).
fn as_vllm(server: &FaultServer) {
    server.route(
        "/v1/models",
        Canned::json(200, json!({"data": [{"id": "molmo", "owned_by": "vllm"}]})),
    );
}

#[tokio::test]
async fn a_client_built_without_a_kind_claims_no_logprobs_and_refuses_before_probing() {
    let server = letter_server().await;
    as_vllm(&server);
    let vlm = builder(&server).build().unwrap();
    let built = vlm.capabilities();
    assert!(!built.logprobs() && !built.regex(), "{built:?}");
    assert!(built.json_schema() && built.images());
    for request in [knowno(), located()] {
        let message = unsupported_message(bounded(vlm.chat(request)).await);
        assert!(message.contains("connect"), "says how to fix it: {message}");
    }
    assert_eq!(server.get_hits(), 0, "refused before detection");
    assert_eq!(server.chat_hits(), 0, "refused before the chat request");

    // A request it can serve detects the kind (vLLM) for the request form; the capabilities stay.
    bounded(vlm.chat(ChatRequest::new(vec![Message::user("Hi.")])))
        .await
        .unwrap();
    assert_eq!(bounded(vlm.detect()).await.unwrap(), ServerKind::Vllm);
    assert_eq!(vlm.capabilities(), built);
    assert!(matches!(
        bounded(vlm.chat(knowno())).await,
        Err(Error::Unsupported { .. })
    ));
    assert_eq!(server.chat_hits(), 1);
}

#[tokio::test]
async fn connect_detects_first_and_the_capabilities_never_change() {
    // vLLM: regexes and log-probabilities, claimed before the first chat request.
    let server = letter_server().await;
    as_vllm(&server);
    let vlm = bounded(builder(&server).connect()).await.unwrap();
    let probes = server.get_hits();
    let connected = vlm.capabilities();
    assert!(connected.logprobs() && connected.regex(), "{connected:?}");
    assert_eq!(server.chat_hits(), 0, "connect sends no chat request");
    let reply = bounded(vlm.chat(knowno())).await.unwrap();
    assert_eq!(reply.logprobs().unwrap()[0].top.len(), 2);
    assert_eq!(vlm.capabilities(), connected);
    assert_eq!(server.get_hits(), probes, "detected once, at connect");

    // Ollama before 0.12.11 (a pre-release of it too) gives none: refused up front, with the reason.
    for version in ["0.12.10", "0.12.11-rc1", "0.0.0"] {
        let old = letter_server().await;
        old.imitate_ollama(version);
        let vlm = bounded(builder(&old).connect()).await.unwrap();
        assert_eq!(bounded(vlm.detect()).await.unwrap(), ServerKind::Ollama);
        assert!(!vlm.capabilities().logprobs(), "{version}");
        let message = unsupported_message(bounded(vlm.chat(knowno())).await);
        assert!(message.contains("ollama"), "{message}");
        assert_eq!(old.chat_hits(), 0, "{version}: nothing sent");
    }

    // From 0.12.11 on it does.
    let current = letter_server().await;
    current.imitate_ollama("0.12.11");
    let vlm = bounded(builder(&current).connect()).await.unwrap();
    assert!(vlm.capabilities().logprobs());
    assert!(!vlm.capabilities().regex());
}

#[tokio::test]
async fn the_logprobs_setting_overrides_the_kind_and_detection() {
    let server = letter_server().await;
    let refused = builder(&server)
        .with_model("m")
        .with_server_kind(Some(ServerKind::Vllm))
        .with_logprobs(Some(false))
        .build()
        .unwrap();
    assert!(!refused.capabilities().logprobs());
    assert!(refused.capabilities().regex());
    let message = unsupported_message(bounded(refused.chat(knowno())).await);
    assert!(message.contains("with_logprobs(Some(false))"), "{message}");

    // Said outright on a client without a kind: claimed, and served.
    let claimed = builder(&server).with_model("m").with_logprobs(Some(true));
    let vlm = claimed.clone().build().unwrap();
    assert!(vlm.capabilities().logprobs());
    bounded(vlm.chat(knowno())).await.unwrap();

    // It also wins over a detected old Ollama.
    let old = letter_server().await;
    old.imitate_ollama("0.11.0");
    let vlm = bounded(builder(&old).with_logprobs(Some(true)).connect())
        .await
        .unwrap();
    assert!(vlm.capabilities().logprobs());
    assert_eq!(server.chat_hits(), 1);
    assert_eq!(old.chat_hits(), 0);
}

#[tokio::test]
async fn a_configured_kind_and_model_connect_without_probing() {
    let server = letter_server().await;
    let vlm = bounded(
        builder(&server)
            .with_model("m")
            .with_server_kind(Some(ServerKind::LlamaServer))
            .connect(),
    )
    .await
    .unwrap();
    assert_eq!(server.get_hits(), 0);
    let caps = vlm.capabilities();
    assert!(caps.logprobs() && !caps.regex(), "{caps:?}");
    let message = unsupported_message(bounded(vlm.chat(located())).await);
    assert!(message.contains("llama-server"), "{message}");
    assert_eq!(server.chat_hits(), 0);
}

/// (A refused connection and a 401 while probing are typed errors from `connect` as from `detect`:
/// `detection_reports_refusals_and_missing_models` in `forms.rs` runs both.)
#[tokio::test]
async fn probes_that_decide_nothing_fall_back_to_openai() {
    // Probes that decide nothing (404 everywhere): the documented fallback, OpenAI's form, which has
    // log-probabilities.
    let silent = letter_server().await;
    let vlm = bounded(builder(&silent).with_model("m").connect())
        .await
        .unwrap();
    assert_eq!(bounded(vlm.detect()).await.unwrap(), ServerKind::OpenAi);
    assert!(vlm.capabilities().logprobs() && !vlm.capabilities().regex());
    assert_eq!(silent.chat_hits(), 0);
}
