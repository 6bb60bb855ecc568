//! # ambres-llama-cpp
//!
//! The llama.cpp backend of ambres: GGUF text models, and vision-language models through llama.cpp's
//! multimodal library (mtmd), with the guided decoding of `ambres-core`.
//!
//! [`LlamaCppModel`] implements `ambres_core::model::TokenModel`: it renders AmbRes conversations with the
//! model's chat template, evaluates them (images through mtmd), and hands logits to core's one
//! guided-decoding loop (`LocalVlm`), which masks them with the schema's index, samples, and feeds the
//! token back. llama.cpp's own grammar sampler is not used. A loaded model is shared (`Arc`); each request
//! is a cheap session, and consecutive sessions reuse the KV cache for the prefix they share (the turns of one
//! dialogue), which gives the same logits as evaluating from scratch.
//!
//! ```no_run
//! use ambres_core::model::{Message, TokenModel, TokenSession};
//! use ambres_llama_cpp::LlamaCppBuilder;
//!
//! let model = LlamaCppBuilder::new("SmolLM2-135M-Instruct.Q4_1.gguf").with_threads(2).build()?;
//! let mut session = model.start(&[Message::user("Say hi.")])?;
//! let logits = session.logits()?;
//! let best = (0..logits.len()).max_by(|&a, &b| logits[a].total_cmp(&logits[b])).unwrap();
//! session.accept(best as u32)?;
//! # Ok::<(), ambres_core::Error>(())
//! ```
//!
//! ## Building
//! llama.cpp is compiled from source by `llama-cpp-sys-2` (needs `cmake` and `libclang`; `ccache` speeds up
//! rebuilds). ggml is built for the Rust target's CPU features: plain x86-64 by default (no AVX). Enable
//! them with `RUSTFLAGS="-C target-feature=+avx2,+fma,+f16c"` for a several-fold speed-up on CPUs that have
//! them (see the README). GPU back ends: the features `cuda`, `metal` and `vulkan` (off by default) and
//! [`LlamaCppBuilder::with_gpu_layers`].
#![deny(missing_docs)]

mod files;
mod lora;
mod model;
mod runtime;
mod session;
mod template;
mod vocab;

pub use lora::parse_lora_arg;
pub use model::{
    DEFAULT_BATCH_SIZE, DEFAULT_CONTEXT_SIZE, FlashAttention, KvCache, LlamaCppBuilder,
    LlamaCppModel, media_marker_text,
};
pub use runtime::shared_backend;
pub use session::LlamaCppSession;
