//! The quantized text models of candle-transformers, chosen from a GGUF's `general.architecture`.

use ambres_core::Error;
use candle_core::{DType, Device, Tensor};
use candle_transformers::models::{quantized_llama, quantized_qwen3};

use crate::gemma3::Gemma3;
use crate::llama::Llama;

use crate::gguf::GgufFile;
use crate::runtime::candle_error;

/// The `general.architecture` values this backend loads from GGUF.
pub const SUPPORTED_ARCHITECTURES: &[&str] = &["llama", "qwen3", "gemma3"];

/// A quantized text model with its KV cache. Cloning shares the weights (reference-counted tensors) and
/// copies the cache handles, so a clone is a snapshot of the sequence evaluated so far.
#[derive(Clone, Debug)]
pub(crate) enum TextWeights {
    /// The dense llama family (Llama 1–3, SmolLM, Mistral-style GGUFs with `llama.*` keys), on this
    /// crate's module (`llama.rs`: its linear layers run on `kernels.rs`).
    Llama(Llama),
    /// Mixture-of-experts llama GGUFs (`llama.expert_count` > 1), on candle-transformers' module.
    LlamaExperts(quantized_llama::ModelWeights),
    /// Qwen3.
    Qwen3(quantized_qwen3::ModelWeights),
    /// Gemma 3 (this crate's module: candle-transformers' computes another model, see `gemma3.rs`).
    Gemma3(Gemma3),
}

impl TextWeights {
    /// Loads the tensors of `file` for its architecture; `max_positions` sizes the rotary tables where the
    /// module takes it (dense llama, Gemma 3).
    ///
    /// # Errors
    /// [`Error::Unsupported`] for an architecture outside [`SUPPORTED_ARCHITECTURES`] (the message names
    /// them) or a Gemma 3 file with rotary scaling (4B, 12B, 27B); [`Error::ModelFile`] when tensors or metadata keys are missing or corrupt.
    pub(crate) fn load<R: std::io::Read + std::io::Seek>(
        file: GgufFile<R>,
        max_positions: usize,
        device: &Device,
    ) -> Result<Self, Error> {
        let arch = file.architecture()?.to_owned();
        let GgufFile {
            path,
            content,
            mut reader,
        } = file;
        let reader = &mut reader;
        let loaded = match arch.as_str() {
            "llama" if crate::llama::is_dense(&content) => {
                Llama::from_gguf(&content, reader, max_positions, device).map(TextWeights::Llama)
            }
            "llama" => quantized_llama::ModelWeights::from_gguf(content, reader, device)
                .map(TextWeights::LlamaExperts),
            "qwen3" => quantized_qwen3::ModelWeights::from_gguf(content, reader, device)
                .map(TextWeights::Qwen3),
            "gemma3" => {
                crate::gemma3::refuse_unsupported(&content, &path)?;
                Gemma3::from_gguf(&content, reader, max_positions, device).map(TextWeights::Gemma3)
            }
            other => {
                return Err(Error::unsupported(format!(
                    "GGUF architecture `{other}` ({}): the candle backend loads {}",
                    path.display(),
                    SUPPORTED_ARCHITECTURES.join(", ")
                )));
            }
        };
        loaded.map_err(|e| {
            Error::model_file(
                &path,
                format!("candle could not load its `{arch}` weights: {e}"),
            )
        })
    }

    /// Whether [`TextWeights::truncate`] can cut the KV cache back (this crate's llama and Gemma 3
    /// modules); candle-transformers' modules can only continue theirs or start over.
    pub(crate) fn can_truncate(&self) -> bool {
        matches!(self, TextWeights::Llama(_) | TextWeights::Gemma3(_))
    }

    /// Keeps the first `positions` positions of the KV cache, where [`TextWeights::can_truncate`]; a
    /// no-op elsewhere.
    pub(crate) fn truncate(&mut self, positions: usize) {
        match self {
            TextWeights::Llama(m) => m.truncate(positions),
            TextWeights::Gemma3(m) => m.truncate(positions),
            _ => {}
        }
    }

    /// Evaluates `tokens` at positions `position..` after what the cache holds and returns the logits of
    /// the last one.
    pub(crate) fn forward(
        &mut self,
        tokens: &[u32],
        position: usize,
        device: &Device,
    ) -> Result<Vec<f32>, Error> {
        let input = Tensor::new(tokens, device)
            .and_then(|t| t.unsqueeze(0))
            .map_err(|e| candle_error("cannot build the input tensor", e))?;
        let logits = match self {
            TextWeights::Llama(m) => m.forward(&input, position),
            TextWeights::LlamaExperts(m) => m.forward(&input, position),
            TextWeights::Qwen3(m) => m.forward(&input, position),
            TextWeights::Gemma3(m) => m.forward(&input, position),
        }
        .and_then(|t| t.squeeze(0))
        .and_then(|t| t.to_dtype(DType::F32))
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| candle_error("the forward pass failed", e))?;
        Ok(logits)
    }
}
