//! # ambres-http
//!
//! An ambres [`Vlm`](ambres_core::model::Vlm) served by a remote OpenAI-compatible server: vLLM (the
//! paper's Molmo-7B-D runs there), llama.cpp's `llama-server`, Ollama, or OpenAI. The agent code is the
//! same as with the mock; only the backend changes.
//!
//! ```no_run
//! use std::sync::Arc;
//! use ambres_core::model::{ChatRequest, Message, Vlm};
//! use ambres_core::decoding::Constraint;
//! use ambres_http::HttpVlmBuilder;
//!
//! # async fn run() -> ambres_core::Result<()> {
//! // AMBRES_HTTP_BASE_URL=http://gpu-box:8000/v1, AMBRES_HTTP_MODEL=allenai/Molmo-7B-D-0924
//! // `connect` detects the server first, so the capabilities are its own from the start.
//! let vlm: Arc<dyn Vlm> = Arc::new(HttpVlmBuilder::from_env()?.connect().await?);
//! let schema = serde_json::json!({"type": "object", "properties": {"task_objects": {"type": "array",
//!     "items": {"type": "string"}}}, "required": ["task_objects"]});
//! let reply = vlm
//!     .chat(ChatRequest::new(vec![Message::user("TASK DESCRIPTION: Put the block in the bowl.")])
//!         .with_constraint(Constraint::JsonSchema(schema)))
//!     .await?;
//! println!("{}", reply.text()); // validated against the schema
//! # Ok(()) }
//! ```
//!
//! What a request does, in order: refuses what the capabilities lack (fixed when the client is built; see
//! [`HttpVlmBuilder::build`] and [`HttpVlmBuilder::connect`]) with `Error::Unsupported`, checks the
//! constraint compiles (an invalid schema fails before anything is sent), detects the server kind once
//! when neither configured nor detected by `connect` ([`server`] documents the probes), encodes the
//! images once per observation (PNG or JPEG, optionally downscaled), sends the server's form of constrained
//! output, retries 408/429/5xx and dropped connections with jittered backoff ([`RetryPolicy`]), maps
//! `finish_reason: length` on an incomplete constrained reply to `Error::Truncated` (unconstrained, it is
//! `FinishReason::Length`, as in core's local loop), and validates the text against the constraint
//! (`Error::SchemaViolation` with the raw text when the server did not honour it). Transport and HTTP
//! failures are `Error::Remote` whose source is a [`RemoteFailure`] with a [`FailureKind`] (see
//! [`failure_kind`]). The API key never appears in logs, errors or `Debug` output.
#![deny(missing_docs)]

mod client;
mod config;
mod failure;
mod images;
mod retry;
pub mod server;
mod validate;
mod wire;

pub use client::{HttpVlm, install_crypto_provider};
pub use config::{
    ApiKey, ENV_API_KEY, ENV_BASE_URL, ENV_IMAGE_DOWNSCALE, ENV_MODEL, ENV_SERVER_KIND,
    HttpVlmBuilder,
};
pub use failure::{FailureKind, RemoteFailure, attempts, failure_kind};
pub use images::ImageEncoding;
pub use retry::RetryPolicy;
pub use server::ServerKind;
