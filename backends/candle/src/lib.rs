//! # ambres-candle
//!
//! The candle backend of ambres: quantized GGUF text models run in pure Rust (no C++ toolchain), with the
//! guided decoding of `ambres-core`.
//!
//! [`CandleModel`] implements `ambres_core::model::TokenModel`: it renders AmbRes conversations with the
//! model's Jinja chat template (`minijinja`, as Hugging Face does), tokenizes them with the `tokenizers`
//! crate, evaluates them with candle's quantized operations, and hands logits to core's one guided-decoding
//! loop (`LocalVlm`). The module is chosen from the GGUF's `general.architecture`:
//! [`SUPPORTED_ARCHITECTURES`] (the llama family, e.g. SmolLM2, and Qwen3 through candle-transformers'
//! quantized modules; Gemma 3 through this crate's own, because candle-transformers 0.11.1's gates the
//! feed-forward with SiLU instead of GELU and cannot continue a cache with a batch; it loads Gemma 3 270M and
//! 1B, and refuses the rotary-scaled 4B, 12B and 27B as unsupported). The model's tokenizer
//! is its `encode` and a batch is one forward pass, so core fast-forwards forced text. A loaded model is shared;
//! each request is a session, and a session continues from an earlier one's evaluated sequence when that is
//! a prefix of its prompt (the turns of one dialogue).
//!
//! ```no_run
//! use ambres_core::model::{Message, TokenModel, TokenSession};
//! use ambres_candle::CandleBuilder;
//!
//! let model = CandleBuilder::new("SmolLM2-135M-Instruct.Q4_1.gguf").build()?;
//! let mut session = model.start(&[Message::user("Say hi.")])?;
//! let logits = session.logits()?;
//! let best = (0..logits.len()).max_by(|&a, &b| logits[a].total_cmp(&logits[b])).unwrap();
//! session.accept(best as u32)?;
//! # Ok::<(), ambres_core::Error>(())
//! ```
//!
//! ## Tokenizers
//! Byte-level BPE vocabularies are read from the GGUF metadata (tokens, merges, the pre-tokenizer llama.cpp
//! uses for `tokenizer.ggml.pre`); SentencePiece GGUFs (Gemma) need the model's `tokenizer.json`
//! ([`CandleBuilder::with_tokenizer`]).
//!
//! ## LLaVA-1.5 (vision)
//! [`LlavaBuilder`] loads a Hugging Face llava-hf folder (`LlavaForConditionalGeneration` safetensors, CLIP
//! ViT tower, llama language model) as a [`LlavaModel`]: images are preprocessed as `CLIPImageProcessor`
//! does (PIL-exact resampling), encoded once per `Observation::id`, and their projected features take the
//! place of the prompt's image token.
//!
//! ## Qwen3-VL (vision, pointing)
//! [`QwenVlBuilder`] loads a Hugging Face Qwen3-VL folder (`Qwen3VLForConditionalGeneration` safetensors) as a
//! [`QwenVlModel`] on this crate's own module: images preprocessed as `Qwen2VLImageProcessor` does
//! (`smart_resize`, PIL-exact resampling, temporal patches), encoded once per `Observation::id` (merger and
//! DeepStack features), spliced in at the `<|image_pad|>` token, with Qwen3-VL's 3-D rotary positions. Its
//! name carries `qwen3-vl`, so core picks Qwen3-VL's pointing format. [`vlm_family`] reads a folder's
//! `model_type` to choose between the two loaders.
//!
//! ## SAM (segmentation)
//! [`SamBuilder`] loads a SAM (ViT) or MobileSAM (TinyViT) checkpoint in the official key naming (safetensors)
//! as [`CandleSam`], an `ambres_core` `Segmenter`: labelled points and boxes in, scored masks out, the image
//! embedding cached per `Observation::id`.
//!
//! ## LoRA
//! [`CandleBuilder::with_lora`] merges a PEFT LoRA adapter (`adapter_config.json` + `adapter_model.safetensors`:
//! `q/k/v/o_proj`, `gate/up/down_proj`, `lm_head`; `lora_alpha / r` or rsLoRA scaling) into the weights at
//! load. Merged tensors are kept in F32; DoRA and embedding adapters are refused.
//!
//! ## Building
//! CPU by default (candle uses all cores; set `RAYON_NUM_THREADS` to limit them). GPU: the features `cuda`
//! and `metal` and [`CandleBuilder::with_device`].
#![deny(missing_docs)]

mod folder;
mod gemma3;
mod ggml_attention;
mod ggml_ops;
mod ggml_vec;
mod gguf;
mod image_session;
mod imageops;
mod kernels;
mod kv_cache;
mod llama;
mod llava;
mod lora;
mod model;
mod qwen_vl;
mod runtime;
mod sam;
mod session;
#[cfg(test)]
mod test_util;
mod text;

pub use candle_core::Device;
pub use llava::{DEFAULT_IMAGE_CACHE, LlavaBuilder, LlavaModel, LlavaSession};
pub use model::{CandleBuilder, CandleModel, DEFAULT_BATCH_SIZE, DEFAULT_CONTEXT_SIZE};
pub use qwen_vl::{
    DEFAULT_QWEN_IMAGE_CACHE, QwenVlBuilder, QwenVlModel, QwenVlSession, SUPPORTED_VLM_FAMILIES,
    VlmFamily, vlm_family,
};
pub use sam::{CandleSam, DEFAULT_SAM_IMAGE_CACHE, SamBuilder};
pub use session::CandleSession;
pub use text::SUPPORTED_ARCHITECTURES;
