//! Against a real OpenAI-compatible server: llama.cpp's `llama-server` (built by
//! `scripts/fixtures.d/40-llama-server.sh`) serving SmolLM2-135M on 127.0.0.1. Runs the AmbRes text turns
//! through core's roles with the JSON-schema constraint, a KnowNo-style `top_logprobs` request, and the
//! truncation path. The server is stopped by a guard, also when an assertion fails.
//!
//! Skipped when the fixtures are absent, unless `AMBRES_REQUIRE_FIXTURES=1`.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ambres_core::Error;
use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, Message, Sampling, Vlm};
use ambres_core::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};
use ambres_core::prompts::{PromptConfig, PromptMode};
use ambres_core::roles::{AmbiguityClassifier, Dialogue, Grounder, Resolver};
use ambres_core::scene::Observation;
use ambres_core::vlm_roles::VlmRoles;
use ambres_http::{HttpVlm, ServerKind};

/// Kills and reaps the server when dropped (normal end or a failed assertion's unwinding).
struct ServerGuard {
    child: Child,
    log: std::path::PathBuf,
}

impl ServerGuard {
    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let skip = text.chars().count().saturating_sub(3000);
        text.chars().skip(skip).collect()
    }
}

impl Drop for ServerGuard {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    listener.local_addr().expect("address").port()
}

/// Starts `llama-server` and waits (at most 120 s) until `/health` says ok.
async fn start(binary: &Path, model: &Path) -> (ServerGuard, String) {
    let port = free_port();
    let log = std::env::temp_dir().join(format!("ambres-llama-server-{port}.log"));
    let log_file = std::fs::File::create(&log).expect("server log file");
    let child = Command::new(binary)
        .args(["--host", "127.0.0.1", "--port", &port.to_string()])
        .arg("--model")
        .arg(model)
        // One thread: ggml's workers spin while they wait, which collapses on a loaded 2-core machine.
        .args(["--ctx-size", "4096", "--threads", "1", "--parallel", "2"])
        // `/metrics` counts the model's decode calls: the kit's "no model call" half.
        .arg("--metrics")
        .stdin(Stdio::null())
        .stdout(log_file.try_clone().expect("log handle"))
        .stderr(log_file)
        .spawn()
        .expect("start llama-server");
    let guard = ServerGuard { child, log };
    let base = format!("http://127.0.0.1:{port}");
    ambres_http::install_crypto_provider();
    let http = reqwest::Client::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let ready = http
            .get(format!("{base}/health"))
            .timeout(Duration::from_secs(2))
            .send()
            .await
            .is_ok_and(|r| r.status().is_success());
        if ready {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "llama-server not healthy within 120 s; log:\n{}",
            guard.log_tail()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    (guard, format!("{base}/v1"))
}

fn table_scene() -> Arc<Observation> {
    let image = image::RgbImage::from_fn(32, 24, |x, _| {
        if x < 16 {
            image::Rgb([255, 87, 89])
        } else {
            image::Rgb([78, 121, 167])
        }
    });
    Arc::new(Observation::new(image).expect("scene"))
}

/// `user` after one worked example, so the tiny model answers in the compact form.
fn with_example(user: &str) -> Vec<Message> {
    vec![
        Message::user("TASK DESCRIPTION: Put the banana in the drawer."),
        Message::assistant(r#"{"task_objects":["banana","drawer"]}"#),
        Message::user(user),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ambres_turns_and_knowno_logprobs_through_llama_server() {
    let binary = ambres_test_support::require_fixture!("bin/llama-server");
    let model = ambres_test_support::require_fixture!("models/SmolLM2-135M-Instruct.Q4_1.gguf");
    let (server, base_url) = start(&binary, &model).await;

    // Nothing configured but the URL: kind, model and log-probabilities are detected before the first
    // request, and the capabilities say so from the start.
    let vlm = Arc::new(
        HttpVlm::builder()
            .with_base_url(&base_url)
            .with_image_input(false)
            .with_timeout(Duration::from_secs(120))
            .connect()
            .await
            .expect("client"),
    );
    let connected = vlm.capabilities();
    assert!(connected.logprobs() && !connected.regex(), "{connected:?}");
    assert_eq!(vlm.detect().await.expect("detect"), ServerKind::LlamaServer);

    // The AmbRes text turns through core's roles, few-shot ("AmbRes-prompt": a 135M model needs the
    // examples to name objects); the model is text-only, so the image is left out.
    let roles = VlmRoles::new(Arc::clone(&vlm) as Arc<dyn Vlm>)
        .with_config(PromptConfig::default().with_mode(PromptMode::FewShot))
        .with_text_only_fallback(true);
    let mut dialogue = Dialogue::new(table_scene(), "Put the block in the bowl.");
    let objects: TaskObjects = roles
        .ground(&mut dialogue)
        .await
        .unwrap_or_else(|e| panic!("turn 1: {e}; server log:\n{}", server.log_tail()));
    let verdict: AmbiguityVerdict = roles
        .classify(&mut dialogue, &objects)
        .await
        .unwrap_or_else(|e| panic!("turn 2: {e}; server log:\n{}", server.log_tail()));
    let resolved = roles
        .resolve(&mut dialogue, "I mean the red block")
        .await
        .unwrap_or_else(|e| panic!("turn 3: {e}; server log:\n{}", server.log_tail()));
    eprintln!("turn 1: {objects:?}\nturn 2: {verdict:?}\nturn 3: {resolved:?}");
    assert_eq!(
        dialogue.messages().len(),
        6,
        "three user turns, three replies"
    );

    // The raw constrained request: the reply validates against the schema that was sent.
    let schema = TaskObjects::constraint();
    let request = ChatRequest::new(with_example(
        "TASK DESCRIPTION: Put the red block in the blue bowl.",
    ))
    .with_constraint(schema.clone())
    .with_max_tokens(96);
    let reply = vlm.chat(request).await.expect("constrained reply");
    TaskObjects::from_model_text(reply.text()).expect("strict parse of a server-constrained reply");
    assert!(reply.generated_tokens() > Some(0));

    // KnowNo: next-token log-probabilities of the option letters.
    let knowno = ChatRequest::new(vec![Message::user(
        "We: Put the block in the bowl.\nYou: These are some options:\nA) red block\nB) blue block\n\
         C) green block\nD) do nothing\nE) an option not listed here\n\
         Which option is correct? Answer with a single letter.",
    )])
    .with_max_tokens(1)
    .with_top_logprobs(5);
    let reply = vlm.chat(knowno).await.expect("logprobs reply");
    let steps = reply.logprobs().expect("log-probabilities");
    assert_eq!(steps.len(), 1);
    let top = &steps[0].top;
    assert_eq!(top.len(), 5, "{top:?}");
    assert!(
        top.windows(2).all(|w| w[0].logprob >= w[1].logprob),
        "{top:?}"
    );
    assert!(top.iter().all(|t| t.logprob <= 0.0), "{top:?}");
    assert_eq!(steps[0].chosen.token, reply.text());

    // Sampled with a seed: the same answer twice.
    let sampled = || {
        ChatRequest::new(vec![Message::user(
            "Is the task ambiguous? Put the cube in the bowl.",
        )])
        .with_constraint(AmbiguityVerdict::constraint())
        .with_sampling(Sampling::Temperature {
            temperature: 0.7,
            top_p: 0.95,
            seed: 17,
        })
        .with_max_tokens(128)
    };
    let first = vlm.chat(sampled()).await;
    let second = vlm.chat(sampled()).await;
    match (first, second) {
        (Ok(a), Ok(b)) => assert_eq!(a.text(), b.text()),
        (a, b) => {
            // A 135M model may ramble past the limit; that is then the typed truncation error.
            for r in [a, b] {
                if let Err(e) = r {
                    assert!(matches!(e, Error::Truncated { .. }), "{e:?}");
                }
            }
        }
    }

    // The token limit: finish_reason "length" is a truncation with the partial text.
    let tiny = ChatRequest::new(vec![Message::user("TASK DESCRIPTION: Pick up the cube.")])
        .with_constraint(schema)
        .with_max_tokens(2);
    match vlm.chat(tiny).await {
        Err(Error::Truncated {
            max_tokens,
            partial,
            ..
        }) => {
            assert_eq!(max_tokens, 2);
            assert!(!partial.is_empty());
        }
        other => panic!("expected truncation, got {other:?}"),
    }

    // llama-server cannot enforce a regex: refused up front.
    let located = ChatRequest::new(vec![Message::user("Find the cup.")])
        .with_constraint(Constraint::Regex("<point .*".into()));
    assert!(matches!(
        vlm.chat(located).await,
        Err(Error::Unsupported { .. })
    ));

    // Concurrent requests (two server slots) all come back.
    let mut tasks = tokio::task::JoinSet::new();
    for i in 0..4 {
        let vlm = Arc::clone(&vlm);
        tasks.spawn(async move {
            vlm.chat(
                ChatRequest::new(with_example(&format!(
                    "TASK DESCRIPTION: Bring me block {i}."
                )))
                .with_constraint(TaskObjects::constraint())
                .with_max_tokens(96),
            )
            .await
        });
    }
    while let Some(done) = tasks.join_next().await {
        let reply = done.expect("task").expect("concurrent reply");
        TaskObjects::from_model_text(reply.text()).expect("valid");
    }
    assert_eq!(vlm.capabilities(), connected, "unchanged by the requests");
    drop(server);
}

/// `llamacpp:n_decode_total` from the server's `/metrics` (one blocking localhost GET; the kit asks
/// from a synchronous closure).
fn decode_calls(address: &str) -> usize {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(address).expect("metrics connection");
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .expect("read timeout");
    write!(
        stream,
        "GET /metrics HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n"
    )
    .expect("metrics request");
    let mut text = String::new();
    stream.read_to_string(&mut text).expect("metrics reply");
    text.lines()
        .find_map(|line| line.strip_prefix("llamacpp:n_decode_total "))
        .and_then(|value| value.trim().parse::<f64>().ok())
        .unwrap_or_else(|| panic!("no n_decode_total in /metrics:\n{text}")) as usize
}

/// The kit's backend: a fresh `llama-server` with SmolLM2 per property (stopped with the target), a
/// text-only client configured as `llama-server` (no regex), so capability errors are shown.
async fn kit_target() -> Option<ambres_test_support::conformance::Target> {
    let (server, base_url) = kit_server().await?;
    let vlm = HttpVlm::builder()
        .with_base_url(&base_url)
        .with_model("smollm2")
        .with_server_kind(Some(ServerKind::LlamaServer))
        .with_image_input(false)
        .with_timeout(Duration::from_secs(120))
        .build()
        .expect("client");
    Some(
        counted(vlm, &base_url)
            .with_max_tokens(64)
            .with_guard(server),
    )
}

/// A fresh `llama-server` with SmolLM2 for one kit property (`None`: the fixtures are absent).
async fn kit_server() -> Option<(ServerGuard, String)> {
    let binary = ambres_test_support::fixture("bin/llama-server")?;
    let model = ambres_test_support::fixture("models/SmolLM2-135M-Instruct.Q4_1.gguf")?;
    Some(start(&binary, &model).await)
}

/// The kit's target for `vlm`, whose model calls are the server's decode calls.
fn counted(vlm: HttpVlm, base_url: &str) -> ambres_test_support::conformance::Target {
    let address = base_url
        .trim_start_matches("http://")
        .trim_end_matches("/v1")
        .to_string();
    ambres_test_support::conformance::Target::new(Arc::new(vlm))
        .with_model_calls(move || decode_calls(&address))
}

/// A client built with nothing but the URL and no `connect`: it could not know the server before its
/// first request, so it claims no log-probabilities and no regexes, and the kit's requests for them are
/// refused without a decode call.
async fn unknown_kind_target() -> Option<ambres_test_support::conformance::Target> {
    let (server, base_url) = kit_server().await?;
    let vlm = HttpVlm::builder()
        .with_base_url(&base_url)
        .with_timeout(Duration::from_secs(120))
        .build()
        .expect("client");
    assert!(!vlm.capabilities().logprobs(), "the kit's case is shown");
    Some(counted(vlm, &base_url).with_guard(server))
}

/// Every property of the kit against the real server.
mod conformance {
    ambres_test_support::vlm_conformance!(super::kit_target);
}

/// The capability property on the client that was not told the kind.
mod unknown_kind {
    ambres_test_support::vlm_conformance!(super::unknown_kind_target;
        capability_errors_come_before_any_model_call,
    );
}
