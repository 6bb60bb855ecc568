//! The conformance kit against the fault-injecting server: the properties of the client's own code
//! (validation, capability errors before any request, independent concurrent requests). The server answers
//! every chat with one canned completion, so the properties about generated text (schema validity,
//! truncation, log-probabilities) run against a real `llama-server` in `llama_server.rs`.

mod support;

use std::sync::Arc;
use std::time::Duration;

use ambres_core::model::Vlm;
use ambres_http::{HttpVlm, ServerKind};
use ambres_test_support::conformance::Target;
use support::{Canned, FaultServer, Step};

/// A text-only client configured as `llama-server` (no regex), whose model calls are the server's chat
/// requests.
async fn make() -> Option<Target> {
    let server = Arc::new(
        FaultServer::start(Step::Reply(Canned::completion(
            r#"{"task_objects":["block","bowl"]}"#,
        )))
        .await,
    );
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("test-model")
        .with_server_kind(Some(ServerKind::LlamaServer))
        .with_image_input(false)
        .with_timeout(Duration::from_secs(10))
        .build()
        .expect("client");
    let hits = Arc::clone(&server);
    Some(
        Target::new(Arc::new(vlm))
            .with_model_calls(move || hits.chat_hits())
            .with_guard(server),
    )
}

ambres_test_support::vlm_conformance!(make;
    invalid_requests_are_refused_first,
    capability_errors_come_before_any_model_call,
    concurrent_sessions_are_independent,
);

/// A client that detected its server with `connect`: the fault server imitating an Ollama older than
/// 0.12.11, which gives no log-probabilities. Its capabilities say so before any request, and the kit's
/// log-probability request is refused without reaching the server's chat endpoint.
async fn make_detected_old_ollama() -> Option<Target> {
    let server = Arc::new(FaultServer::start(Step::Reply(Canned::completion("{}"))).await);
    server.imitate_ollama("0.12.10");
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_timeout(Duration::from_secs(10))
        .connect()
        .await
        .expect("detected");
    assert!(!vlm.capabilities().logprobs(), "the kit's case is shown");
    let hits = Arc::clone(&server);
    Some(
        Target::new(Arc::new(vlm))
            .with_model_calls(move || hits.chat_hits())
            .with_guard(server),
    )
}

/// The properties of the client's own checks on the detected client (its chat endpoint is Ollama's, to
/// which the canned reply does not speak).
mod detected_old_ollama {
    use super::make_detected_old_ollama;

    ambres_test_support::vlm_conformance!(make_detected_old_ollama;
        invalid_requests_are_refused_first,
        capability_errors_come_before_any_model_call,
    );
}
