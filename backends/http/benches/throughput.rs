//! Throughput of the HTTP backend against the fault server answering at once, at concurrency 1, 8 and 32,
//! and the overhead per request of `HttpVlm::chat` over a bare `reqwest` POST of the same body (read and
//! parsed as JSON) in the same run. Target: overhead at most 10 % at concurrency 8.
//!
//! Run: `cargo bench -p ambres-http --bench throughput` (set `AMBRES_BENCH_REQUESTS` to change the
//! number of requests per measurement, default 1500). Everything stays on 127.0.0.1; every loop is bounded
//! by its request count.

#[path = "../tests/support/mod.rs"]
mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, Message, Vlm};
use ambres_http::{HttpVlm, RetryPolicy, ServerKind};
use serde_json::json;
use support::{Canned, FaultServer, Step};

/// Interleaved measurement rounds per concurrency.
const ROUNDS: usize = 7;

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

const REPLY: &str = r#"{"task_objects":["red block","blue bowl"]}"#;

fn request(constrained: bool) -> ChatRequest {
    let request = ChatRequest::new(vec![
        Message::system("You resolve ambiguous robot tasks."),
        Message::user("TASK DESCRIPTION: Put the red block in the blue bowl."),
    ])
    .with_max_tokens(64);
    if constrained {
        request.with_constraint(Constraint::JsonSchema(json!({
            "type": "object",
            "properties": {"task_objects": {"type": "array", "items": {"type": "string"}}},
            "required": ["task_objects"],
            "additionalProperties": false
        })))
    } else {
        request
    }
}

/// The same body our client sends for the unconstrained request, built once.
fn bare_body() -> Vec<u8> {
    serde_json::to_vec(&json!({
        "model": "bench",
        "messages": [
            {"role": "system", "content": "You resolve ambiguous robot tasks."},
            {"role": "user", "content": "TASK DESCRIPTION: Put the red block in the blue bowl."}
        ],
        "max_tokens": 64,
        "temperature": 0.0,
        "stream": false
    }))
    .expect("serialisable")
}

/// Runs `total` requests with `concurrency` workers; seconds taken.
async fn drive<F, Fut>(total: usize, concurrency: usize, one: F) -> f64
where
    F: Fn() -> Fut + Send + Sync + 'static,
    Fut: std::future::Future<Output = ()> + Send,
{
    let one = Arc::new(one);
    let per_worker = total / concurrency;
    let started = Instant::now();
    let mut workers = tokio::task::JoinSet::new();
    for _ in 0..concurrency {
        let one = Arc::clone(&one);
        workers.spawn(async move {
            for _ in 0..per_worker {
                one().await;
            }
        });
    }
    while let Some(done) = workers.join_next().await {
        done.expect("worker panicked");
    }
    started.elapsed().as_secs_f64() / (per_worker * concurrency) as f64
}

fn main() {
    let total: usize = std::env::var("AMBRES_BENCH_REQUESTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1500);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("tokio runtime");
    runtime.block_on(async move {
        let server = FaultServer::start_quiet(Step::Reply(Canned::completion(REPLY))).await;
        let url = server.chat_url();
        let bare = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()
            .expect("reqwest client");
        let body = bytes::Bytes::from(bare_body());
        let ours = Arc::new(
            HttpVlm::builder()
                .with_base_url(server.base_url())
                .with_model("bench")
                .with_server_kind(Some(ServerKind::OpenAi))
                .with_max_concurrent(64)
                .with_retry(RetryPolicy::none())
                .build()
                .expect("client"),
        );

        println!(
            "ambres-http throughput against the fault server (zero delay): {ROUNDS} interleaved rounds of \
             {total} requests per client and concurrency; medians"
        );
        println!(
            "| concurrency | bare reqwest req/s | HttpVlm req/s | HttpVlm + JSON Schema req/s | overhead (unconstrained) | overhead (schema) |"
        );
        println!("|---|---|---|---|---|---|");
        for concurrency in [1usize, 8, 32] {
            // Warm the connection pools of both clients.
            for _ in 0..concurrency.max(4) {
                let _ = bare.post(&url).body(body.clone()).send().await;
                let _ = ours.chat(request(false)).await;
            }
            let (mut bare_t, mut ours_t, mut schema_t) = (Vec::new(), Vec::new(), Vec::new());
            let (mut ours_ratio, mut schema_ratio) = (Vec::new(), Vec::new());
            // Each round measures the three back to back, so a change in machine load hits all three
            // alike; the overhead is the median of the per-round ratios.
            for _ in 0..ROUNDS {
                let (client, url, body) = (bare.clone(), url.clone(), body.clone());
                let t_bare = drive(total, concurrency, move || {
                    let (client, url, body) = (client.clone(), url.clone(), body.clone());
                    async move {
                        let response = client
                            .post(&url)
                            .header("content-type", "application/json")
                            .body(body)
                            .send()
                            .await
                            .expect("bare request");
                        let bytes = response.bytes().await.expect("bare body");
                        let json: serde_json::Value =
                            serde_json::from_slice(&bytes).expect("bare JSON");
                        assert_eq!(json["choices"][0]["message"]["content"], REPLY);
                    }
                })
                .await;
                let mut ours_pair = [0.0; 2];
                for (slot, constrained) in [false, true].into_iter().enumerate() {
                    let vlm = Arc::clone(&ours);
                    ours_pair[slot] = drive(total, concurrency, move || {
                        let vlm = Arc::clone(&vlm);
                        async move {
                            let reply = vlm.chat(request(constrained)).await.expect("our request");
                            assert_eq!(reply.text, REPLY);
                        }
                    })
                    .await;
                }
                bare_t.push(t_bare);
                ours_t.push(ours_pair[0]);
                schema_t.push(ours_pair[1]);
                ours_ratio.push(ours_pair[0] / t_bare);
                schema_ratio.push(ours_pair[1] / t_bare);
            }
            println!(
                "| {concurrency} | {:.0} | {:.0} | {:.0} | {:+.1} % | {:+.1} % |",
                1.0 / median(&mut bare_t),
                1.0 / median(&mut ours_t),
                1.0 / median(&mut schema_t),
                (median(&mut ours_ratio) - 1.0) * 100.0,
                (median(&mut schema_ratio) - 1.0) * 100.0,
            );
        }
        println!("(overhead = time per request of HttpVlm::chat over the bare reqwest call, same process, same server)");
    });
}
