//! A fault-injecting OpenAI-compatible server on 127.0.0.1, shared by the tests and the throughput bench.
//!
//! `POST …/chat/completions` and `POST /api/chat` answer from a queue of [`Step`]s, then from a fallback
//! step; `GET`s answer from a table of routes (404 otherwise). The server counts requests, tracks how
//! many are in flight (and the peak), notices requests abandoned by the client, and can record what it
//! received. It stops when dropped.
#![allow(dead_code)]

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use http_body_util::{BodyExt, Full};
use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper::service::service_fn;
use hyper::{Request, Response};
use hyper_util::rt::TokioIo;
use serde_json::{Value, json};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// A canned HTTP response.
#[derive(Clone, Debug)]
pub struct Canned {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: String,
}

impl Canned {
    /// A 200 chat completion whose message is `text`, finished with `finish_reason`.
    pub fn completion_with(text: &str, finish_reason: &str) -> Canned {
        Canned::json(
            200,
            json!({
                "id": "chatcmpl-test", "object": "chat.completion", "model": "test",
                "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                             "finish_reason": finish_reason}],
                "usage": {"prompt_tokens": 10, "completion_tokens": 3, "total_tokens": 13}
            }),
        )
    }

    /// A 200 chat completion that ended normally.
    pub fn completion(text: &str) -> Canned {
        Canned::completion_with(text, "stop")
    }

    /// Any JSON body with a status.
    pub fn json(status: u16, body: Value) -> Canned {
        Canned {
            status,
            headers: vec![("content-type".into(), "application/json".into())],
            body: body.to_string(),
        }
    }

    /// A non-JSON body.
    pub fn text(status: u16, body: &str) -> Canned {
        Canned {
            status,
            headers: vec![("content-type".into(), "text/plain".into())],
            body: body.to_string(),
        }
    }

    /// An OpenAI-style error body.
    pub fn error(status: u16, message: &str) -> Canned {
        Canned::json(
            status,
            json!({"error": {"message": message, "type": "test_error"}}),
        )
    }

    /// Adds a header.
    pub fn with_header(mut self, name: &str, value: &str) -> Canned {
        self.headers.push((name.into(), value.into()));
        self
    }
}

/// What the server does with one chat request.
#[derive(Clone, Debug)]
pub enum Step {
    /// Answer at once.
    Reply(Canned),
    /// Wait, then answer.
    Slow(Duration, Canned),
    /// Read the request, then close the connection without a response.
    Drop,
}

/// One request as received.
#[derive(Clone, Debug)]
pub struct Received {
    pub method: String,
    pub path: String,
    pub headers: HashMap<String, String>,
    pub body: Value,
}

#[derive(Default)]
struct State {
    plan: Mutex<VecDeque<Step>>,
    fallback: Mutex<Option<Step>>,
    routes: Mutex<HashMap<String, Canned>>,
    record: bool,
    received: Mutex<Vec<Received>>,
    chat_hits: AtomicUsize,
    get_hits: AtomicUsize,
    in_flight: AtomicUsize,
    peak_in_flight: AtomicUsize,
    abandoned: AtomicUsize,
}

/// The running server.
pub struct FaultServer {
    addr: SocketAddr,
    state: Arc<State>,
    accept: JoinHandle<()>,
}

impl Drop for FaultServer {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

/// Counts a request as abandoned unless it finished.
struct InFlight {
    state: Arc<State>,
    finished: bool,
}

impl InFlight {
    fn start(state: &Arc<State>) -> InFlight {
        let now = state.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
        state.peak_in_flight.fetch_max(now, Ordering::SeqCst);
        InFlight {
            state: Arc::clone(state),
            finished: false,
        }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.state.in_flight.fetch_sub(1, Ordering::SeqCst);
        if !self.finished {
            self.state.abandoned.fetch_add(1, Ordering::SeqCst);
        }
    }
}

impl FaultServer {
    /// Starts a server that records requests; chat requests get `fallback` once the plan is empty.
    pub async fn start(fallback: Step) -> FaultServer {
        FaultServer::launch(Some(fallback), true).await
    }

    /// Starts a server that records nothing (for the benchmark).
    pub async fn start_quiet(fallback: Step) -> FaultServer {
        FaultServer::launch(Some(fallback), false).await
    }

    async fn launch(fallback: Option<Step>, record: bool) -> FaultServer {
        let listener = TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind 127.0.0.1:0");
        let addr = listener.local_addr().expect("local address");
        let state = Arc::new(State {
            fallback: Mutex::new(fallback),
            record,
            ..State::default()
        });
        let accept_state = Arc::clone(&state);
        let accept = tokio::spawn(async move {
            loop {
                let Ok((stream, _)) = listener.accept().await else {
                    continue;
                };
                let _ = stream.set_nodelay(true);
                let state = Arc::clone(&accept_state);
                tokio::spawn(async move {
                    let service = service_fn(move |req| handle(Arc::clone(&state), req));
                    let _ = http1::Builder::new()
                        .serve_connection(TokioIo::new(stream), service)
                        .await;
                });
            }
        });
        FaultServer {
            addr,
            state,
            accept,
        }
    }

    /// `http://127.0.0.1:PORT/v1`.
    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    /// `http://127.0.0.1:PORT/v1/chat/completions`.
    pub fn chat_url(&self) -> String {
        format!("{}/chat/completions", self.base_url())
    }

    /// Queues steps for the next chat requests.
    pub fn plan(&self, steps: impl IntoIterator<Item = Step>) -> &Self {
        self.state.plan.lock().unwrap().extend(steps);
        self
    }

    /// Answers `GET path` (e.g. `/v1/models`) with `canned`.
    pub fn route(&self, path: &str, canned: Canned) -> &Self {
        self.state
            .routes
            .lock()
            .unwrap()
            .insert(path.to_string(), canned);
        self
    }

    /// Answers the probes as Ollama at `version` does: `/v1/models` listing `llava:7b` (owned by
    /// `library`) and `/api/version`.
    pub fn imitate_ollama(&self, version: &str) -> &Self {
        self.route(
            "/v1/models",
            Canned::json(
                200,
                json!({"data": [{"id": "llava:7b", "owned_by": "library"}]}),
            ),
        )
        .route(
            "/api/version",
            Canned::json(200, json!({ "version": version })),
        )
    }

    /// How many chat requests arrived.
    pub fn chat_hits(&self) -> usize {
        self.state.chat_hits.load(Ordering::SeqCst)
    }

    /// How many GET requests arrived.
    pub fn get_hits(&self) -> usize {
        self.state.get_hits.load(Ordering::SeqCst)
    }

    /// Chat requests being served now.
    pub fn in_flight(&self) -> usize {
        self.state.in_flight.load(Ordering::SeqCst)
    }

    /// The most chat requests served at once.
    pub fn peak_in_flight(&self) -> usize {
        self.state.peak_in_flight.load(Ordering::SeqCst)
    }

    /// Chat requests whose client went away before the answer was written.
    pub fn abandoned(&self) -> usize {
        self.state.abandoned.load(Ordering::SeqCst)
    }

    /// Everything received so far (when recording).
    pub fn received(&self) -> Vec<Received> {
        self.state.received.lock().unwrap().clone()
    }

    /// The body of the last chat request.
    pub fn last_chat_body(&self) -> Value {
        self.received()
            .into_iter()
            .rev()
            .find(|r| r.method == "POST")
            .map(|r| r.body)
            .unwrap_or(Value::Null)
    }
}

fn respond(canned: &Canned) -> Response<Full<Bytes>> {
    let mut builder = Response::builder().status(canned.status);
    for (name, value) in &canned.headers {
        builder = builder.header(name.as_str(), value.as_str());
    }
    builder
        .body(Full::new(Bytes::from(canned.body.clone())))
        .expect("valid canned response")
}

/// The error a service returns to make hyper close the connection without answering.
#[derive(Debug)]
struct DropConnection;

impl std::fmt::Display for DropConnection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("dropped on purpose")
    }
}

impl std::error::Error for DropConnection {}

async fn handle(
    state: Arc<State>,
    request: Request<Incoming>,
) -> Result<Response<Full<Bytes>>, DropConnection> {
    let method = request.method().to_string();
    let path = request.uri().path().to_string();
    let headers: HashMap<String, String> = request
        .headers()
        .iter()
        .map(|(k, v)| (k.as_str().to_string(), v.to_str().unwrap_or("").to_string()))
        .collect();
    let body = request
        .into_body()
        .collect()
        .await
        .map(|b| b.to_bytes())
        .unwrap_or_default();
    if state.record {
        let body = serde_json::from_slice(&body).unwrap_or(Value::Null);
        state.received.lock().unwrap().push(Received {
            method: method.clone(),
            path: path.clone(),
            headers,
            body,
        });
    }
    if method == "GET" {
        state.get_hits.fetch_add(1, Ordering::SeqCst);
        let route = state.routes.lock().unwrap().get(&path).cloned();
        return Ok(match route {
            Some(canned) => respond(&canned),
            None => respond(&Canned::json(404, json!({"detail": "Not Found"}))),
        });
    }
    if !(path.ends_with("/chat/completions") || path == "/api/chat") {
        return Ok(respond(&Canned::json(404, json!({"detail": "Not Found"}))));
    }
    state.chat_hits.fetch_add(1, Ordering::SeqCst);
    let mut guard = InFlight::start(&state);
    let step = state
        .plan
        .lock()
        .unwrap()
        .pop_front()
        .or_else(|| state.fallback.lock().unwrap().clone())
        .unwrap_or_else(|| Step::Reply(Canned::error(500, "no step planned")));
    let result = match step {
        Step::Reply(canned) => Ok(respond(&canned)),
        Step::Slow(wait, canned) => {
            tokio::time::sleep(wait).await;
            Ok(respond(&canned))
        }
        Step::Drop => Err(DropConnection),
    };
    guard.finished = true;
    result
}
