//! The llama family from GGUF (Llama 1–3, SmolLM, Mistral-style files with `llama.*` keys), built here
//! from candle's quantized operations so that its linear layers can run on [`QLinear`]: candle-transformers'
//! `quantized_llama` holds candle's `QMatMul`, which multiplies Q4_1 weights (SmolLM2-135M Q4_1) with
//! scalar code on x86.
//!
//! It computes what `quantized_llama` 0.11.1 computes, operation for operation (the parity tests against
//! llama.cpp and the kit run on it): RMS norm before attention and feed-forward; interleaved rotary
//! positions (`rope.freq_base`, default 10,000) over `rope.dimension_count`; grouped-query attention scaled
//! by 1/√head with a causal mask for batches; a SiLU-gated feed-forward; the output layer tied to the
//! embeddings when the GGUF has no `output.weight`. Differences: the embedding table stays quantized (rows
//! dequantized on lookup, the same values as `quantized_llama`'s dequantized table, 85 MiB less for
//! SmolLM2), an `output.weight` that is listed but unreadable is an error instead of a silent tie, and the
//! file's `rope.freq_base`, when present, must be a number. Mixture-of-experts files
//! (`llama.expert_count` > 1) load through `quantized_llama` instead ([`is_dense`]).
//!
//! On the CPU every operation follows the arithmetic of llama.cpp's CPU backend, so that the two agree
//! bit for bit: the products (`kernels.rs`), the norms, rotary positions and `silu(gate) · up`
//! (`ggml_ops.rs`), and the attention (`ggml_attention.rs`: `q · kᵀ`, the softmax with llama.cpp's
//! scale `1 / √head` inside it and its causal mask, the weighted values, each summed in ggml's order).

use crate::ggml_attention;
use crate::ggml_ops::{RmsNorm, swiglu};
use candle_core::quantized::{QMatMul, gguf_file};
use candle_core::{Device, IndexOp, Module, Result, Tensor};

use crate::gguf::{Hyperparameters, embeddings_and_output};
use crate::kernels::QLinear;
use crate::kv_cache::{KvCache, check_positions};

/// Rotary base when the GGUF has no `llama.rope.freq_base` (as `quantized_llama`).
const DEFAULT_ROPE_BASE: f32 = 10_000.0;

/// Whether a `llama` GGUF is a dense model (no experts), which this module loads.
pub(crate) fn is_dense(content: &gguf_file::Content) -> bool {
    content
        .metadata
        .get("llama.expert_count")
        .and_then(|v| v.to_u32().ok())
        .is_none_or(|n| n <= 1)
}

#[derive(Clone, Debug)]
struct Layer {
    q: QLinear,
    k: QLinear,
    v: QLinear,
    o: QLinear,
    attn_norm: RmsNorm,
    ffn_norm: RmsNorm,
    gate: QLinear,
    up: QLinear,
    down: QLinear,
    /// Keys and values of the positions evaluated so far (batch, kv heads, positions, head_dim).
    keys: KvCache,
    values: KvCache,
}

/// Llama-family weights with their KV cache. Cloning shares the weights and the cache tensors (a snapshot).
#[derive(Clone, Debug)]
pub(crate) struct Llama {
    /// The embedding table, kept quantized.
    embeddings: QMatMul,
    layers: Vec<Layer>,
    norm: RmsNorm,
    output: QLinear,
    cos: Tensor,
    sin: Tensor,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    max_positions: usize,
}

impl Llama {
    /// Loads the tensors of a dense `llama` GGUF, with rotary tables for `max_positions` positions.
    pub(crate) fn from_gguf<R: std::io::Read + std::io::Seek>(
        content: &gguf_file::Content,
        reader: &mut R,
        max_positions: usize,
        device: &Device,
    ) -> Result<Self> {
        let key = Hyperparameters::new(content, "llama");
        let heads = key.usize("attention.head_count")?;
        let kv_heads = key.usize("attention.head_count_kv")?;
        let blocks = key.usize("block_count")?;
        let width = key.usize("embedding_length")?;
        let rope_dim = key.usize("rope.dimension_count")?;
        let eps = f64::from(key.f32("attention.layer_norm_rms_epsilon")?);
        let base = key.f32_or("rope.freq_base", DEFAULT_ROPE_BASE)?;
        if blocks == 0 {
            candle_core::bail!("`llama.block_count` is 0: the model has no layers");
        }
        if heads == 0
            || kv_heads == 0
            || !heads.is_multiple_of(kv_heads)
            || !width.is_multiple_of(heads)
            || rope_dim != width / heads
            || !rope_dim.is_multiple_of(2)
        {
            candle_core::bail!(
                "unusable attention shape: width {width}, {heads} heads, {kv_heads} KV heads, rotary \
                 dimension {rope_dim}"
            );
        }
        let head_dim = width / heads;
        let (cos, sin) = rotary_tables(rope_dim, base, max_positions, device)?;
        let tensor = |name: &str, reader: &mut R| content.tensor(reader, name, device);
        let (embeddings, output) = embeddings_and_output(content, reader, device)?;
        let norm = RmsNorm::from_qtensor(tensor("output_norm.weight", reader)?, eps)?;
        let mut layers = Vec::with_capacity(blocks);
        for i in 0..blocks {
            let mut get = |name: &str| tensor(&format!("blk.{i}.{name}.weight"), reader);
            layers.push(Layer {
                q: QLinear::from_qtensor(get("attn_q")?)?,
                k: QLinear::from_qtensor(get("attn_k")?)?,
                v: QLinear::from_qtensor(get("attn_v")?)?,
                o: QLinear::from_qtensor(get("attn_output")?)?,
                attn_norm: RmsNorm::from_qtensor(get("attn_norm")?, eps)?,
                ffn_norm: RmsNorm::from_qtensor(get("ffn_norm")?, eps)?,
                gate: QLinear::from_qtensor(get("ffn_gate")?)?,
                up: QLinear::from_qtensor(get("ffn_up")?)?,
                down: QLinear::from_qtensor(get("ffn_down")?)?,
                keys: KvCache::default(),
                values: KvCache::default(),
            });
        }
        Ok(Llama {
            embeddings,
            layers,
            norm,
            output,
            cos,
            sin,
            heads,
            kv_heads,
            head_dim,
            max_positions,
        })
    }

    /// Evaluates `tokens` (batch, length) at positions `position..`, after the `position` positions the
    /// cache holds (0 starts over), and returns the logits of the last position (batch, vocabulary).
    pub(crate) fn forward(&mut self, tokens: &Tensor, position: usize) -> Result<Tensor> {
        let (batch, length) = tokens.dims2()?;
        check_positions(
            position,
            length,
            self.layers[0].keys.len(),
            self.max_positions,
        )?;
        let mask = if length > 1 {
            Some(ggml_attention::causal_mask(
                length,
                position,
                tokens.device(),
            )?)
        } else {
            None
        };
        let embedded = self.embeddings.embedding(&tokens.flatten_all()?)?;
        let mut x = embedded.reshape((batch, length, ()))?;
        let shape = (self.heads, self.kv_heads, self.head_dim);
        for layer in &mut self.layers {
            let attended = layer.attention(
                &layer.attn_norm.forward(&x)?,
                mask.as_ref(),
                position,
                shape,
                (&self.cos, &self.sin),
            )?;
            let x1 = (attended + &x)?;
            let h = layer.ffn_norm.forward(&x1)?;
            let gated = swiglu(&layer.gate.forward(&h)?, &layer.up.forward(&h)?)?;
            x = (layer.down.forward(&gated)? + x1)?;
        }
        let x = self.norm.forward(&x)?;
        self.output.forward(&x.i((.., length - 1, ..))?)
    }
}

impl Llama {
    /// Keeps the first `positions` positions of the KV cache (all of them when it holds fewer), so the
    /// next forward pass continues after them.
    pub(crate) fn truncate(&mut self, positions: usize) {
        for layer in &mut self.layers {
            layer.keys.truncate(positions);
            layer.values.truncate(positions);
        }
    }
}

/// Cosine and sine of the rotary angles for positions `0..max_positions`, pairs `0..dim / 2`, as ggml's
/// `rope_ext` computes them (llama.cpp): the angle starts at the position and is multiplied by
/// `base^(−2 / dim)` from one pair to the next, in f32 (candle-transformers multiplies the position by
/// `1 / base^(i / dim)`, which differs in the last bits).
pub(crate) fn rotary_tables(
    dim: usize,
    base: f32,
    max_positions: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let ratio = base.powf(-2.0 / dim as f32);
    let pairs = dim / 2;
    let mut cos = Vec::with_capacity(max_positions * pairs);
    let mut sin = Vec::with_capacity(max_positions * pairs);
    for position in 0..max_positions {
        let mut theta = position as f32;
        for _ in 0..pairs {
            cos.push(theta.cos());
            sin.push(theta.sin());
            theta *= ratio;
        }
    }
    Ok((
        Tensor::from_vec(cos, (max_positions, pairs), device)?,
        Tensor::from_vec(sin, (max_positions, pairs), device)?,
    ))
}

impl Layer {
    fn attention(
        &mut self,
        x: &Tensor,
        mask: Option<&Tensor>,
        position: usize,
        (heads, kv_heads, head_dim): (usize, usize, usize),
        (cos, sin): (&Tensor, &Tensor),
    ) -> Result<Tensor> {
        let (batch, length, width) = x.dims3()?;
        let rotate = |t: Tensor| -> Result<Tensor> {
            let cos = cos.narrow(0, position, length)?;
            let sin = sin.narrow(0, position, length)?;
            crate::ggml_ops::rope_interleaved(&t.contiguous()?, &cos, &sin)
        };
        let q = self
            .q
            .forward(x)?
            .reshape((batch, length, heads, head_dim))?
            .transpose(1, 2)?;
        let k = self
            .k
            .forward(x)?
            .reshape((batch, length, kv_heads, head_dim))?
            .transpose(1, 2)?;
        let v = self
            .v
            .forward(x)?
            .reshape((batch, length, kv_heads, head_dim))?
            .transpose(1, 2)?
            .contiguous()?;
        let (q, k) = (rotate(q)?, rotate(k)?);
        if position == 0 {
            self.keys = KvCache::default();
            self.values = KvCache::default();
        }
        let (k, v) = (self.keys.append(&k)?, self.values.append(&v)?);
        // llama.cpp's scale, computed in f32 as its graph builder computes it.
        let scale = 1.0 / (head_dim as f32).sqrt();
        let weights = ggml_attention::soft_max(&ggml_attention::scores(&q, &k)?, mask, scale)?;
        let out = ggml_attention::weighted_values(&weights, &v)?
            .transpose(1, 2)?
            .reshape((batch, length, width))?;
        self.o.forward(&out)
    }
}

/// Attention scores `q · kᵀ / √head_dim` (batch, heads, length, keys) with candle's product
/// ([`ggml_attention::candle_scores`]: grouped-query attention without repeating the cache per query
/// head), for the test of the grouping below; this module and Gemma 3's use [`ggml_attention::scores`].
#[cfg(test)]
pub(crate) fn grouped_scores(q: &Tensor, k: &Tensor, kv_heads: usize) -> Result<Tensor> {
    if k.dim(1)? != kv_heads {
        candle_core::bail!("keys {:?} do not have {kv_heads} heads", k.shape())
    }
    ggml_attention::candle_scores(q, k)? / (q.dim(3)? as f64).sqrt()
}

/// `weights · v` with candle's product, for the same test.
#[cfg(test)]
pub(crate) use crate::ggml_attention::candle_values as grouped_values;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotary_tables_are_cos_and_sin_of_position_times_frequency() {
        let (cos, sin) = rotary_tables(4, 100.0, 3, &Device::Cpu).unwrap();
        let (cos, sin) = (cos.to_vec2::<f32>().unwrap(), sin.to_vec2::<f32>().unwrap());
        // Frequencies 1 and 1/10 for dimension 4, base 100.
        assert!((cos[2][0] - 2f32.cos()).abs() < 1e-6);
        assert!((sin[2][1] - 0.2f32.sin()).abs() < 1e-6);
        assert_eq!(cos.len(), 3);
        assert_eq!(cos[0], [1.0, 1.0]);
    }

    #[test]
    fn grouped_attention_equals_attention_over_repeated_heads() {
        let device = Device::Cpu;
        let seeded = |shape: (usize, usize, usize, usize), seed: u64| {
            let n = shape.0 * shape.1 * shape.2 * shape.3;
            Tensor::from_vec(
                crate::test_util::scaled_values(n, seed, 1.0),
                shape,
                &device,
            )
            .unwrap()
        };
        // 6 query heads over 2 key/value heads, 3 queries, 5 keys read from a wider buffer (as the cache's
        // view is).
        let q = seeded((1, 6, 3, 4), 1);
        let k = seeded((1, 2, 8, 4), 2).narrow(2, 0, 5).unwrap();
        let v = seeded((1, 2, 8, 4), 3).narrow(2, 0, 5).unwrap();
        let repeated = |t: &Tensor| candle_transformers::utils::repeat_kv(t.clone(), 3).unwrap();
        let expected = (q.matmul(&repeated(&k).t().unwrap()).unwrap() / 2.0).unwrap();
        let scores = grouped_scores(&q, &k, 2).unwrap();
        assert_eq!(scores.dims(), [1, 6, 3, 5]);
        let close = crate::test_util::largest_difference;
        assert!(close(&scores, &expected) < 1e-6);
        let weights = candle_nn::ops::softmax_last_dim(&scores).unwrap();
        let expected = weights.matmul(&repeated(&v).contiguous().unwrap()).unwrap();
        let out = grouped_values(&weights, &v).unwrap();
        assert_eq!(out.dims(), [1, 6, 3, 4]);
        assert!(close(&out, &expected) < 1e-6);
    }
}
