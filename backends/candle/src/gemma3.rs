//! Gemma 3 from GGUF, built here from candle's quantized operations instead of candle-transformers'
//! `quantized_gemma3` module, which in 0.11.1 computes another model:
//! - its feed-forward gate uses SiLU where Gemma uses GELU (tanh approximation), as llama.cpp and the
//!   Hugging Face reference do (candle issue #3745): its logits on Gemma 3 270M were up to 9 off llama.cpp's
//!   on the same file, with different top-10 tokens;
//! - a batch after position 0 (a continued sequence, fast-forwarded tokens) fails: its mask mixes dtypes;
//! - single-token steps ignore the sliding window of the local layers.
//!
//! This module follows the published architecture: embeddings scaled by √d; per layer RMS norms before and
//! after attention and feed-forward; queries and keys RMS-normed per head, NeoX rotary positions (base
//! `rope.freq_base` on the global layers, `rope.freq_base_swa` or else 10,000 on the sliding ones, as
//! llama.cpp reads them); every sixth layer global, the others
//! attending to the last `attention.sliding_window` positions; grouped-query attention scaled by 1/√head;
//! a GELU-gated feed-forward; the output layer tied to the embeddings when the GGUF has no `output.weight`.
//! A zero `block_count` or `attention.sliding_window`, and an unreadable `output.weight` or
//! `rope.freq_base`, are load errors. Files with rotary scaling (Gemma 3 4B, 12B, 27B) are refused as
//! unsupported ([`refuse_unsupported`]): this module loads Gemma 3 270M and 1B.
//! The embedding table stays quantized (rows dequantized on lookup, as llama.cpp does).
//! Norm weights are used as stored (GGUF conversion already adds Gemma's 1 to them).
//!
//! On the CPU the operations before each quantized product are computed in ggml's arithmetic, bit for bit
//! ([`crate::ggml_ops`]: norms, the rotary positions with llama.cpp's angle tables, the GELU gate; the
//! products themselves in [`crate::kernels`], the attention in [`crate::ggml_attention`]: `q · kᵀ`, the
//! softmax with its sliding-window or causal mask, the weighted values), because both backends round each
//! product's input to 8 bits.

use std::path::Path;

use crate::ggml_attention;
use crate::ggml_ops::{RmsNorm, geglu};
use ambres_core::Error;
use candle_core::quantized::{QMatMul, gguf_file};
use candle_core::{Device, IndexOp, Module, Result, Tensor};

use crate::gguf::{Hyperparameters, embeddings_and_output};
use crate::kernels::QLinear;
use crate::kv_cache::{KvCache, check_positions};

/// Every `SLIDING_WINDOW_PATTERN`-th layer attends globally (Gemma 3; llama.cpp uses the same).
const SLIDING_WINDOW_PATTERN: usize = 6;
/// Rotary base of the sliding-window layers when the GGUF has no `gemma3.rope.freq_base_swa`.
const LOCAL_ROPE_BASE: f32 = 10_000.0;
/// Rotary base of the global layers when the GGUF has no `gemma3.rope.freq_base`.
const DEFAULT_GLOBAL_ROPE_BASE: f32 = 1_000_000.0;

/// Refuses the Gemma 3 GGUFs this module would load but compute wrongly: those with linear rotary scaling
/// (`gemma3.rope.scaling.factor` present and not 1, 8 on Gemma 3 4B, 12B and 27B). llama.cpp applies the
/// scaling on the global layers and, on the 27B, scales queries by 1/√(embedding_length / head_count)
/// instead of 1/√head_dim; this module implements neither. Gemma 3 270M and 1B carry no scaling and load.
///
/// # Errors
/// [`Error::Unsupported`] for a scaled file; [`Error::ModelFile`] when the factor is not a number.
pub(crate) fn refuse_unsupported(
    content: &gguf_file::Content,
    path: &Path,
) -> std::result::Result<(), Error> {
    let Some(value) = content.metadata.get("gemma3.rope.scaling.factor") else {
        return Ok(());
    };
    let factor = value
        .to_f32()
        .map_err(|e| Error::model_file(path, format!("`gemma3.rope.scaling.factor`: {e}")))?;
    if factor != 1.0 {
        return Err(Error::unsupported(format!(
            "{}: Gemma 3 with rotary scaling (`gemma3.rope.scaling.factor` = {factor}, as in Gemma 3 4B, \
             12B and 27B): the candle backend loads Gemma 3 270M and 1B, which have none",
            path.display()
        )));
    }
    Ok(())
}

/// Cosine and sine tables of one rotary base, for positions `0..max_positions` (ggml's angles).
#[derive(Clone, Debug)]
struct Rotary {
    cos: Tensor,
    sin: Tensor,
}

impl Rotary {
    fn new(head_dim: usize, base: f32, max_positions: usize, device: &Device) -> Result<Self> {
        let (cos, sin) = crate::llama::rotary_tables(head_dim, base, max_positions, device)?;
        Ok(Rotary { cos, sin })
    }

    /// `x` (batch, heads, length, head_dim) rotated for positions `position..position + length`, on the
    /// two halves of each head (NeoX).
    fn apply(&self, x: &Tensor, position: usize) -> Result<Tensor> {
        let length = x.dim(2)?;
        let cos = self.cos.narrow(0, position, length)?;
        let sin = self.sin.narrow(0, position, length)?;
        crate::ggml_ops::rope_halves(&x.contiguous()?, &cos, &sin)
    }
}

#[derive(Clone, Debug)]
struct Layer {
    q: QLinear,
    k: QLinear,
    v: QLinear,
    o: QLinear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    attn_norm: RmsNorm,
    post_attn_norm: RmsNorm,
    ffn_norm: RmsNorm,
    post_ffn_norm: RmsNorm,
    gate: QLinear,
    up: QLinear,
    down: QLinear,
    /// `Some(window)` for a sliding-window layer: a query sees the keys less than `window` positions back.
    window: Option<usize>,
    rotary: Rotary,
    /// Keys and values of the positions evaluated so far (batch, kv heads, positions, head_dim).
    keys: KvCache,
    values: KvCache,
}

/// Gemma 3 weights with their KV cache. Cloning shares the weights and the cache tensors (a snapshot).
#[derive(Clone, Debug)]
pub(crate) struct Gemma3 {
    /// The embedding table, kept quantized: rows are dequantized as tokens look them up (a dequantized
    /// table of Gemma 3 270M is 671 MB of F32).
    embeddings: QMatMul,
    embedding_scale: f64,
    layers: Vec<Layer>,
    norm: RmsNorm,
    output: QLinear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    max_positions: usize,
}

impl Gemma3 {
    /// Loads the tensors of a `gemma3` GGUF, with rotary tables for `max_positions` positions.
    pub(crate) fn from_gguf<R: std::io::Read + std::io::Seek>(
        content: &gguf_file::Content,
        reader: &mut R,
        max_positions: usize,
        device: &Device,
    ) -> Result<Self> {
        let key = Hyperparameters::new(content, "gemma3");
        let heads = key.usize("attention.head_count")?;
        let kv_heads = key.usize("attention.head_count_kv")?;
        let blocks = key.usize("block_count")?;
        let width = key.usize("embedding_length")?;
        let head_dim = key.usize("attention.key_length")?;
        let eps = f64::from(key.f32("attention.layer_norm_rms_epsilon")?);
        let window = key.usize("attention.sliding_window")?;
        // Absent: Gemma 3's global base; present, it must be a number.
        let global_base = key.f32_or("rope.freq_base", DEFAULT_GLOBAL_ROPE_BASE)?;
        let local_base = key.f32_or("rope.freq_base_swa", LOCAL_ROPE_BASE)?;
        if blocks == 0 {
            candle_core::bail!("`gemma3.block_count` is 0: the model has no layers");
        }
        if window == 0 {
            candle_core::bail!(
                "`gemma3.attention.sliding_window` is 0: the sliding layers would see no position"
            );
        }
        if heads == 0
            || kv_heads == 0
            || !heads.is_multiple_of(kv_heads)
            || !head_dim.is_multiple_of(2)
        {
            candle_core::bail!(
                "unusable attention shape: {heads} heads, {kv_heads} KV heads, head size {head_dim}"
            );
        }
        let tensor = |name: &str, reader: &mut R| content.tensor(reader, name, device);
        let global = Rotary::new(head_dim, global_base, max_positions, device)?;
        let local = Rotary::new(head_dim, local_base, max_positions, device)?;
        let (embeddings, output) = embeddings_and_output(content, reader, device)?;
        let norm = RmsNorm::from_qtensor(tensor("output_norm.weight", reader)?, eps)?;
        let mut layers = Vec::with_capacity(blocks);
        for i in 0..blocks {
            let mut get = |name: &str| tensor(&format!("blk.{i}.{name}.weight"), reader);
            let global_layer = (i + 1).is_multiple_of(SLIDING_WINDOW_PATTERN);
            layers.push(Layer {
                q: QLinear::from_qtensor(get("attn_q")?)?,
                k: QLinear::from_qtensor(get("attn_k")?)?,
                v: QLinear::from_qtensor(get("attn_v")?)?,
                o: QLinear::from_qtensor(get("attn_output")?)?,
                q_norm: RmsNorm::from_qtensor(get("attn_q_norm")?, eps)?,
                k_norm: RmsNorm::from_qtensor(get("attn_k_norm")?, eps)?,
                attn_norm: RmsNorm::from_qtensor(get("attn_norm")?, eps)?,
                post_attn_norm: RmsNorm::from_qtensor(get("post_attention_norm")?, eps)?,
                ffn_norm: RmsNorm::from_qtensor(get("ffn_norm")?, eps)?,
                post_ffn_norm: RmsNorm::from_qtensor(get("post_ffw_norm")?, eps)?,
                gate: QLinear::from_qtensor(get("ffn_gate")?)?,
                up: QLinear::from_qtensor(get("ffn_up")?)?,
                down: QLinear::from_qtensor(get("ffn_down")?)?,
                window: (!global_layer).then_some(window),
                rotary: if global_layer {
                    global.clone()
                } else {
                    local.clone()
                },
                keys: KvCache::default(),
                values: KvCache::default(),
            });
        }
        Ok(Gemma3 {
            embeddings,
            // √width in f32, as llama.cpp's `sqrtf(n_embd)`.
            embedding_scale: f64::from((width as f32).sqrt()),
            layers,
            norm,
            output,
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
        let device = tokens.device();
        let embedded = self.embeddings.embedding(&tokens.flatten_all()?)?;
        let mut x = (embedded.reshape((batch, length, ()))? * self.embedding_scale)?;
        let blocks = self.layers.len();
        for (i, layer) in self.layers.iter_mut().enumerate() {
            let mut attended = layer.attention(
                &layer.attn_norm.forward(&x)?,
                position,
                (self.heads, self.kv_heads, self.head_dim),
                device,
            )?;
            if i + 1 == blocks && length > 1 {
                // As llama.cpp's graph: the last layer goes on with the last position only, after its
                // attention output. Its feed-forward products then take one row, which K-quant products
                // sum in another order than a batch's rows (`kernels.rs`).
                attended = attended.narrow(1, length - 1, 1)?;
                x = x.narrow(1, length - 1, 1)?;
            }
            x = (x + layer.post_attn_norm.forward(&attended)?)?;
            let h = layer.ffn_norm.forward(&x)?;
            let gated = geglu(&layer.gate.forward(&h)?, &layer.up.forward(&h)?)?;
            x = (x + layer.post_ffn_norm.forward(&layer.down.forward(&gated)?)?)?;
        }
        let last = x.i((.., x.dim(1)? - 1, ..))?;
        self.output.forward(&self.norm.forward(&last)?)
    }

    /// Keeps the first `positions` positions of every layer's KV cache (all of them when it holds fewer),
    /// so the next forward pass continues after them, as llama.cpp cuts its context.
    pub(crate) fn truncate(&mut self, positions: usize) {
        for layer in &mut self.layers {
            layer.keys.truncate(positions);
            layer.values.truncate(positions);
        }
    }
}

impl Layer {
    fn attention(
        &mut self,
        x: &Tensor,
        position: usize,
        (heads, kv_heads, head_dim): (usize, usize, usize),
        device: &Device,
    ) -> Result<Tensor> {
        let (batch, length, _) = x.dims3()?;
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            t.reshape((batch, length, n, head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = self.rotary.apply(
            &self.q_norm.forward(&split(self.q.forward(x)?, heads)?)?,
            position,
        )?;
        let k = self.rotary.apply(
            &self.k_norm.forward(&split(self.k.forward(x)?, kv_heads)?)?,
            position,
        )?;
        let v = split(self.v.forward(x)?, kv_heads)?;
        if position == 0 {
            self.keys = KvCache::default();
            self.values = KvCache::default();
        }
        let (k, v) = (self.keys.append(&k)?, self.values.append(&v)?);
        let keys = position + length;
        let windowed = self.window.is_some_and(|w| keys > w);
        let mask = if length > 1 || windowed {
            Some(self.mask(length, position, device)?)
        } else {
            None
        };
        // llama.cpp scales the queries by 1 / √head (`f_attention_scale`, in f32) before `q · kᵀ` and
        // gives the softmax a scale of 1; the scale is a power of two for Gemma 3 270M and 1B (head 256),
        // so scaling inside the softmax gives the same bits.
        let scale = 1.0 / (head_dim as f32).sqrt();
        let scores = ggml_attention::scores(&q, &k)?;
        let weights = ggml_attention::soft_max(&scores, mask.as_ref(), scale)?;
        let out = ggml_attention::weighted_values(&weights, &v)?
            .transpose(1, 2)?
            .reshape((batch, length, heads * head_dim))?;
        self.o.forward(&out)
    }

    /// The additive mask (length, position + length): query `i` (at `position + i`) sees key `j` when
    /// `j <= position + i` and, on a sliding layer, `position + i - j < window`.
    fn mask(&self, length: usize, position: usize, device: &Device) -> Result<Tensor> {
        let keys = position + length;
        let values: Vec<f32> = (0..length)
            .flat_map(|i| {
                let at = position + i;
                (0..keys).map(move |j| {
                    let visible = j <= at && self.window.is_none_or(|w| at - j < w);
                    if visible { 0.0 } else { f32::NEG_INFINITY }
                })
            })
            .collect();
        Tensor::from_vec(values, (length, keys), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    fn layer_window(window: Option<usize>) -> Layer {
        // Only `window` matters for the mask.
        let q = || {
            QLinear::Candle(QMatMul::Tensor(
                Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap(),
            ))
        };
        let norm = || {
            let w = candle_core::quantized::QTensor::quantize(
                &Tensor::ones(2, DType::F32, &Device::Cpu).unwrap(),
                candle_core::quantized::GgmlDType::F32,
            )
            .unwrap();
            RmsNorm::from_qtensor(w, 1e-6).unwrap()
        };
        Layer {
            q: q(),
            k: q(),
            v: q(),
            o: q(),
            q_norm: norm(),
            k_norm: norm(),
            attn_norm: norm(),
            post_attn_norm: norm(),
            ffn_norm: norm(),
            post_ffn_norm: norm(),
            gate: q(),
            up: q(),
            down: q(),
            window,
            rotary: Rotary::new(2, 10_000.0, 8, &Device::Cpu).unwrap(),
            keys: KvCache::default(),
            values: KvCache::default(),
        }
    }

    fn visible(layer: &Layer, length: usize, position: usize) -> Vec<Vec<u8>> {
        let mask = layer.mask(length, position, &Device::Cpu).unwrap();
        mask.to_vec2::<f32>()
            .unwrap()
            .into_iter()
            .map(|r| r.into_iter().map(|v| u8::from(v == 0.0)).collect())
            .collect()
    }

    #[test]
    fn the_mask_is_causal_and_continues_a_cache() {
        let global = layer_window(None);
        assert_eq!(visible(&global, 2, 0), [vec![1, 0], vec![1, 1]]);
        assert_eq!(
            visible(&global, 2, 3),
            [vec![1, 1, 1, 1, 0], vec![1, 1, 1, 1, 1]],
            "a batch after position 0 sees the whole cache and itself causally"
        );
    }

    #[test]
    fn sliding_layers_see_the_last_window_positions() {
        let local = layer_window(Some(2));
        assert_eq!(
            visible(&local, 3, 0),
            [vec![1, 0, 0], vec![1, 1, 0], vec![0, 1, 1]]
        );
        assert_eq!(visible(&local, 1, 4), [vec![0, 0, 0, 1, 1]]);
    }

    /// A one-layer Gemma 3 GGUF (width 2, one head of size 2, vocabulary 5, F32 weights) at `dir/name`,
    /// with `metadata` changed by `edit`; `output.weight` is the last tensor when `output` is set.
    fn tiny_gguf(
        dir: &Path,
        name: &str,
        output: bool,
        edit: impl FnOnce(&mut Vec<(String, gguf_file::Value)>),
    ) -> std::path::PathBuf {
        use candle_core::quantized::{GgmlDType, QTensor};
        use gguf_file::Value;
        let mut metadata: Vec<(String, Value)> = vec![
            (
                "general.architecture".into(),
                Value::String("gemma3".into()),
            ),
            ("gemma3.attention.head_count".into(), Value::U32(1)),
            ("gemma3.attention.head_count_kv".into(), Value::U32(1)),
            ("gemma3.block_count".into(), Value::U32(1)),
            ("gemma3.embedding_length".into(), Value::U32(2)),
            ("gemma3.attention.key_length".into(), Value::U32(2)),
            (
                "gemma3.attention.layer_norm_rms_epsilon".into(),
                Value::F32(1e-6),
            ),
            ("gemma3.attention.sliding_window".into(), Value::U32(4)),
            ("gemma3.rope.freq_base".into(), Value::F32(1_000_000.0)),
        ];
        edit(&mut metadata);
        let weight = |shape: &[usize], seed: f32| {
            let n: usize = shape.iter().product();
            let values: Vec<f32> = (0..n).map(|i| ((i as f32 + seed) * 0.37).sin()).collect();
            let t = Tensor::from_vec(values, shape, &Device::Cpu).unwrap();
            QTensor::quantize(&t, GgmlDType::F32).unwrap()
        };
        let mut tensors = vec![
            ("token_embd.weight".to_owned(), weight(&[5, 2], 0.0)),
            ("output_norm.weight".to_owned(), weight(&[2], 1.0)),
        ];
        for (name, shape) in [
            ("attn_q", &[2, 2][..]),
            ("attn_k", &[2, 2]),
            ("attn_v", &[2, 2]),
            ("attn_output", &[2, 2]),
            ("attn_q_norm", &[2]),
            ("attn_k_norm", &[2]),
            ("attn_norm", &[2]),
            ("post_attention_norm", &[2]),
            ("ffn_norm", &[2]),
            ("post_ffw_norm", &[2]),
            ("ffn_gate", &[4, 2]),
            ("ffn_up", &[4, 2]),
            ("ffn_down", &[2, 4]),
        ] {
            let seed = tensors.len() as f32;
            tensors.push((format!("blk.0.{name}.weight"), weight(shape, seed)));
        }
        if output {
            tensors.push(("output.weight".to_owned(), weight(&[5, 2], 9.0)));
        }
        let path = dir.join(name);
        let mut file = std::fs::File::create(&path).unwrap();
        let metadata: Vec<(&str, &Value)> = metadata.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let tensors: Vec<(&str, &QTensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
        gguf_file::write(&mut file, &metadata, &tensors).unwrap();
        path
    }

    fn load(path: &Path) -> std::result::Result<crate::text::TextWeights, Error> {
        crate::text::TextWeights::load(crate::gguf::GgufFile::open(path)?, 16, &Device::Cpu)
    }

    fn set(metadata: &mut [(String, gguf_file::Value)], key: &str, value: gguf_file::Value) {
        metadata.iter_mut().find(|(k, _)| k == key).unwrap().1 = value;
    }

    #[test]
    fn a_tiny_gemma3_gguf_loads_and_gives_finite_logits() {
        let dir = tempfile::tempdir().unwrap();
        for (name, output) in [("tied.gguf", false), ("untied.gguf", true)] {
            let mut weights = load(&tiny_gguf(dir.path(), name, output, |_| {})).unwrap();
            let logits = weights.forward(&[1, 2, 3], 0, &Device::Cpu).unwrap();
            assert_eq!(logits.len(), 5, "{name}");
            assert!(logits.iter().all(|v| v.is_finite()), "{name}: {logits:?}");
        }
        // Without `rope.freq_base` the default base is used; a scaling factor of 1 is no scaling.
        let path = tiny_gguf(dir.path(), "defaults.gguf", false, |m| {
            m.retain(|(k, _)| k != "gemma3.rope.freq_base");
            m.push((
                "gemma3.rope.scaling.factor".into(),
                gguf_file::Value::F32(1.0),
            ));
        });
        load(&path).unwrap();
    }

    #[test]
    fn zero_layers_or_a_zero_sliding_window_are_model_file_errors() {
        use gguf_file::Value;
        let dir = tempfile::tempdir().unwrap();
        for (key, needle) in [
            ("gemma3.block_count", "block_count"),
            ("gemma3.attention.sliding_window", "sliding_window"),
        ] {
            let path = tiny_gguf(dir.path(), "zero.gguf", false, |m| {
                set(m, key, Value::U32(0))
            });
            let err = load(&path).unwrap_err();
            assert!(matches!(err, Error::ModelFile { .. }), "{key}: {err:?}");
            assert!(err.to_string().contains(needle), "{key}: {err}");
        }
    }

    #[test]
    fn rotary_scaling_as_on_gemma3_4b_to_27b_is_unsupported() {
        use gguf_file::Value;
        let dir = tempfile::tempdir().unwrap();
        let path = tiny_gguf(dir.path(), "scaled.gguf", false, |m| {
            m.push(("gemma3.rope.scaling.factor".into(), Value::F32(8.0)));
        });
        let err = load(&path).unwrap_err();
        assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
        let text = err.to_string();
        assert!(
            text.contains("270M and 1B") && text.contains("27B"),
            "{text}"
        );
        let path = tiny_gguf(dir.path(), "scaled.gguf", false, |m| {
            m.push((
                "gemma3.rope.scaling.factor".into(),
                Value::String("8".into()),
            ));
        });
        let err = load(&path).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
    }

    #[test]
    fn an_unreadable_output_weight_or_rope_base_is_an_error_not_a_fallback() {
        let dir = tempfile::tempdir().unwrap();
        // `output.weight` is listed but its data is cut short: no silent tie to the embeddings.
        let path = tiny_gguf(dir.path(), "truncated.gguf", true, |_| {});
        let content = gguf_file::Content::read(&mut std::fs::File::open(&path).unwrap()).unwrap();
        let offset = |name: &str| content.tensor_infos[name].offset;
        let output = offset("output.weight");
        assert!(
            content
                .tensor_infos
                .keys()
                .all(|name| offset(name) <= output),
            "output.weight's data comes last"
        );
        let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        file.set_len(content.tensor_data_offset + output + 4)
            .unwrap();
        drop(file);
        let err = load(&path).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
        // A `rope.freq_base` of the wrong type: no silent default.
        let path = tiny_gguf(dir.path(), "base.gguf", false, |m| {
            set(
                m,
                "gemma3.rope.freq_base",
                gguf_file::Value::String("1e6".into()),
            );
        });
        let err = load(&path).unwrap_err();
        assert!(matches!(err, Error::ModelFile { .. }), "{err:?}");
        assert!(err.to_string().contains("rope.freq_base"), "{err}");
    }

    #[test]
    fn rotary_tables_are_cos_and_sin_of_position_times_frequency() {
        let r = Rotary::new(4, 100.0, 3, &Device::Cpu).unwrap();
        let cos = r.cos.to_vec2::<f32>().unwrap();
        let sin = r.sin.to_vec2::<f32>().unwrap();
        // Frequencies 1 and 1/10 for head size 4, base 100.
        assert!((cos[2][0] - 2f32.cos()).abs() < 1e-6);
        assert!((sin[2][1] - 0.2f32.sin()).abs() < 1e-6);
    }

    #[test]
    fn the_rotation_pairs_each_half_of_a_head() {
        // Head size 4, position 1, base 100: pair 0 is elements (0, 2) at angle 1, pair 1 (1, 3) at 1/10.
        let r = Rotary::new(4, 100.0, 2, &Device::Cpu).unwrap();
        let x = Tensor::new(&[[[[0f32; 4], [1.0, 0.0, 0.0, 1.0]]]], &Device::Cpu).unwrap();
        let y = r
            .apply(&x, 0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let (c0, s0, c1, s1) = (1f32.cos(), 1f32.sin(), 0.1f32.cos(), 0.1f32.sin());
        let expected = [0.0, 0.0, 0.0, 0.0, c0, -s1, s0, c1];
        for (a, b) in y.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
    }
}
