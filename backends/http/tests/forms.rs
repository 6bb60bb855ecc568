//! What goes on the wire for each server kind (constraint fields, images, Ollama's native API), and the
//! auto-detection of the kind, against the fault server imitating each server's probe endpoints.

mod support;

use std::sync::Arc;
use std::time::Duration;

use ambres_core::Error;
use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, Message, Vlm};
use ambres_core::scene::Observation;
use ambres_http::{FailureKind, HttpVlm, ImageEncoding, RetryPolicy, ServerKind, failure_kind};
use base64::Engine as _;
use serde_json::{Value, json};
use support::{Canned, FaultServer, Step};

fn schema() -> Value {
    json!({
        "type": "object",
        "properties": {"task_objects": {"type": "array", "items": {"type": "string"}}},
        "required": ["task_objects"]
    })
}

fn scene(width: u32, height: u32) -> Arc<Observation> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, 90])
    });
    Arc::new(Observation::new(image).unwrap())
}

fn turn1(image: Arc<Observation>) -> ChatRequest {
    ChatRequest::new(vec![Message::user_with_image(
        image,
        "TASK DESCRIPTION: Put the block in the bowl.",
    )])
    .with_constraint(Constraint::JsonSchema(schema()))
    .with_max_tokens(32)
}

async fn ok_server() -> FaultServer {
    FaultServer::start(Step::Reply(Canned::completion(
        r#"{"task_objects":["block"]}"#,
    )))
    .await
}

async fn bounded<T>(future: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(20), future)
        .await
        .expect("test step took over 20 s")
}

fn decode_data_url(url: &str, mime: &str) -> image::RgbImage {
    let prefix = format!("data:{mime};base64,");
    let payload = url
        .strip_prefix(&prefix)
        .unwrap_or_else(|| panic!("not a {mime} data URL: {url:.40}"));
    decode_base64(payload)
}

fn decode_base64(payload: &str) -> image::RgbImage {
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(payload)
        .unwrap();
    image::load_from_memory(&bytes).unwrap().to_rgb8()
}

#[tokio::test]
async fn images_go_as_data_urls_downscaled_on_request() {
    let server = ok_server().await;
    let image = scene(64, 48);
    let full = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::OpenAi))
        .build()
        .unwrap();
    bounded(full.chat(turn1(Arc::clone(&image)))).await.unwrap();
    let body = server.last_chat_body();
    let parts = body["messages"][0]["content"].as_array().unwrap().clone();
    assert_eq!(parts[0]["type"], "image_url");
    assert_eq!(
        parts[1],
        json!({"type": "text", "text": "TASK DESCRIPTION: Put the block in the bowl."})
    );
    let sent = decode_data_url(parts[0]["image_url"]["url"].as_str().unwrap(), "image/png");
    assert_eq!(&sent, image.image(), "PNG is lossless at factor 1");

    let reduced = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::Vllm))
        .with_image_downscale(4)
        .with_image_encoding(ImageEncoding::Jpeg { quality: 85 })
        .build()
        .unwrap();
    bounded(reduced.chat(turn1(image))).await.unwrap();
    let body = server.last_chat_body();
    let url = body["messages"][0]["content"][0]["image_url"]["url"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(decode_data_url(&url, "image/jpeg").dimensions(), (16, 12));
    assert_eq!(body["structured_outputs"]["json"], schema());
}

#[tokio::test]
async fn a_multi_turn_dialogue_keeps_roles_order_and_one_image() {
    let server = ok_server().await;
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::LlamaServer))
        .build()
        .unwrap();
    let image = scene(8, 8);
    let request = ChatRequest::new(vec![
        Message::user_with_image(image, "TASK DESCRIPTION: Put the block in the bowl."),
        Message::assistant(r#"{"task_objects":["block","bowl"]}"#),
        Message::user("Is the task ambiguous?"),
    ])
    .with_constraint(Constraint::JsonSchema(schema()));
    bounded(vlm.chat(request)).await.unwrap();
    let body = server.last_chat_body();
    let roles: Vec<&str> = body["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["role"].as_str().unwrap())
        .collect();
    assert_eq!(roles, ["user", "assistant", "user"]);
    assert_eq!(body["messages"][2]["content"], "Is the task ambiguous?");
    assert_eq!(body["json_schema"], schema());
    assert!(body.get("response_format").is_none());
}

#[tokio::test]
async fn ollama_gets_its_native_api() {
    let server = FaultServer::start(Step::Reply(Canned::json(
        200,
        json!({"model": "llava", "message": {"role": "assistant", "content": "{\"task_objects\":[\"block\"]}"},
               "done": true, "done_reason": "stop", "eval_count": 7}),
    )))
    .await;
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("llava:7b")
        .with_server_kind(Some(ServerKind::Ollama))
        .build()
        .unwrap();
    let image = scene(10, 6);
    let reply = bounded(vlm.chat(turn1(Arc::clone(&image)))).await.unwrap();
    assert_eq!(reply.generated_tokens(), Some(7));
    let received = server.received();
    let post = received.iter().find(|r| r.method == "POST").unwrap();
    assert_eq!(post.path, "/api/chat");
    assert_eq!(post.body["format"], schema());
    assert_eq!(post.body["stream"], false);
    assert_eq!(post.body["options"]["num_predict"], 32);
    let images = post.body["messages"][0]["images"].as_array().unwrap();
    assert_eq!(&decode_base64(images[0].as_str().unwrap()), image.image());
}

#[tokio::test]
async fn an_invalid_schema_fails_before_anything_is_sent() {
    let server = ok_server().await;
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::OpenAi))
        .build()
        .unwrap();
    let request = ChatRequest::new(vec![Message::user("hi")])
        .with_constraint(Constraint::JsonSchema(json!({"type": "no-such-type"})));
    let err = bounded(vlm.chat(request)).await.unwrap_err();
    assert!(matches!(err, Error::InvalidSchema { .. }), "{err:?}");
    let err = bounded(vlm.chat(ChatRequest::new(vec![])))
        .await
        .unwrap_err();
    assert!(matches!(err, Error::InvalidRequest { .. }), "{err:?}");
    let err = bounded(vlm.chat(ChatRequest::new(vec![Message::user("hi")]).with_max_tokens(0)))
        .await
        .unwrap_err();
    assert!(matches!(err, Error::InvalidRequest { .. }), "{err:?}");
    assert_eq!(server.chat_hits(), 0);
}

#[tokio::test]
async fn a_text_only_model_refuses_images_up_front() {
    let server = ok_server().await;
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::LlamaServer))
        .with_image_input(false)
        .build()
        .unwrap();
    assert!(!vlm.capabilities().images());
    let err = bounded(vlm.chat(turn1(scene(4, 4)))).await.unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
    assert_eq!(server.chat_hits(), 0);
    let text = ChatRequest::new(vec![Message::user("TASK DESCRIPTION: Pick up the cube.")])
        .with_constraint(Constraint::JsonSchema(schema()));
    bounded(vlm.chat(text)).await.unwrap();
    assert_eq!(server.chat_hits(), 1);
}

/// A client with nothing configured but the URL.
fn auto(server: &FaultServer) -> HttpVlm {
    HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_retry(RetryPolicy::none())
        .build()
        .unwrap()
}

#[tokio::test]
async fn detects_new_and_old_vllm_and_takes_the_served_model() {
    for (version, kind) in [
        ("0.11.0", ServerKind::VllmLegacy),
        ("0.13.1", ServerKind::Vllm),
    ] {
        let server = ok_server().await;
        server
            .route(
                "/v1/models",
                Canned::json(200, json!({"object": "list", "data": [{"id": "allenai/Molmo-7B-D-0924", "object": "model", "owned_by": "vllm"}]})),
            )
            .route("/version", Canned::json(200, json!({"version": version})));
        let vlm = auto(&server);
        let built = vlm.capabilities();
        assert!(!built.regex(), "unknown when built");
        assert_eq!(bounded(vlm.detect()).await.unwrap(), kind);
        assert_eq!(vlm.capabilities(), built, "detection leaves them as built");
        assert_eq!(
            bounded(vlm.model()).await.unwrap(),
            "allenai/Molmo-7B-D-0924"
        );
        bounded(vlm.chat(turn1(scene(4, 4)))).await.unwrap();
        let body = server.last_chat_body();
        assert_eq!(body["model"], "allenai/Molmo-7B-D-0924");
        match kind {
            ServerKind::VllmLegacy => assert_eq!(body["guided_json"], schema()),
            _ => assert_eq!(body["structured_outputs"]["json"], schema()),
        }
        assert_eq!(vlm.name(), "http:allenai/Molmo-7B-D-0924");
        assert_eq!(server.get_hits(), 2, "detected once, with two probes");
    }
}

#[tokio::test]
async fn detects_llama_server_by_owner_and_by_props() {
    let server = ok_server().await;
    server.route(
        "/v1/models",
        Canned::json(
            200,
            json!({"data": [{"id": "smol", "owned_by": "llamacpp"}]}),
        ),
    );
    assert_eq!(
        bounded(auto(&server).detect()).await.unwrap(),
        ServerKind::LlamaServer
    );

    let older = ok_server().await;
    older
        .route(
            "/v1/models",
            Canned::json(200, json!({"data": [{"id": "smol"}]})),
        )
        .route(
            "/props",
            Canned::json(200, json!({"default_generation_settings": {"n_ctx": 2048}})),
        );
    assert_eq!(
        bounded(auto(&older).detect()).await.unwrap(),
        ServerKind::LlamaServer
    );
}

#[tokio::test]
async fn detects_ollama_and_falls_back_to_openai() {
    let server = ok_server().await;
    server.imitate_ollama("0.12.11");
    let vlm = auto(&server);
    assert_eq!(bounded(vlm.detect()).await.unwrap(), ServerKind::Ollama);
    assert_eq!(bounded(vlm.model()).await.unwrap(), "llava:7b");

    let generic = ok_server().await;
    generic.route(
        "/v1/models",
        Canned::json(
            200,
            json!({"data": [{"id": "gpt-4o", "owned_by": "system"}]}),
        ),
    );
    assert_eq!(
        bounded(auto(&generic).detect()).await.unwrap(),
        ServerKind::OpenAi
    );
    assert_eq!(generic.get_hits(), 3, "models, api/version, props");
}

/// Detection's failures, each through `detect` on a built client and through `HttpVlmBuilder::connect`
/// (which detects before returning the client).
async fn detection_failure(url: String) -> [Error; 2] {
    let builder = || {
        HttpVlm::builder()
            .with_base_url(url.clone())
            .with_retry(RetryPolicy::none())
    };
    let detected = bounded(builder().build().unwrap().detect()).await;
    let connected = bounded(builder().connect()).await;
    [detected.unwrap_err(), connected.unwrap_err()]
}

#[tokio::test]
async fn detection_reports_refusals_and_missing_models() {
    let locked = ok_server().await;
    locked.route("/v1/models", Canned::error(401, "missing bearer token"));
    for err in detection_failure(locked.base_url()).await {
        assert!(
            matches!(
                err,
                Error::Remote {
                    status: Some(401),
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(err.to_string().contains("missing bearer token"), "{err}");
    }

    let empty = ok_server().await;
    let err = bounded(auto(&empty).chat(turn1(scene(2, 2))))
        .await
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err:?}");
    assert!(err.to_string().contains("AMBRES_HTTP_MODEL"), "{err}");
    for err in detection_failure(empty.base_url()).await {
        assert!(err.to_string().contains("AMBRES_HTTP_MODEL"), "{err}");
    }

    let port = {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.local_addr().unwrap().port()
    };
    for err in detection_failure(format!("http://127.0.0.1:{port}/v1")).await {
        assert_eq!(
            failure_kind(&err),
            Some(FailureKind::ConnectionRefused),
            "{err:?}"
        );
    }
}

#[tokio::test]
async fn a_configured_kind_and_model_send_no_probe() {
    let server = ok_server().await;
    let vlm = HttpVlm::builder()
        .with_base_url(server.base_url())
        .with_model("m")
        .with_server_kind(Some(ServerKind::OpenAi))
        .build()
        .unwrap();
    bounded(vlm.chat(turn1(scene(2, 2)))).await.unwrap();
    assert_eq!(server.get_hits(), 0);
}

#[test]
fn building_without_a_base_url_names_the_variable() {
    let err = ambres_http::HttpVlmBuilder::from_lookup(|_| None)
        .unwrap()
        .build()
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }));
    assert!(err.to_string().contains("AMBRES_HTTP_BASE_URL"), "{err}");
}
