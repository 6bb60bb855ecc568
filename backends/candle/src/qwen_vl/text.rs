//! Qwen3-VL's language model: Qwen3 decoder layers (RMS-normed queries and keys) over input embeddings, with
//! the interleaved 3-D rotary positions (temporal, height, width) and the DeepStack features added to the
//! image positions' hidden states after the first layers. The KV cache is a value a session owns (cloning
//! it is cheap: tensors are shared), so sessions can keep and continue sequences.

use crate::kv_cache::KvCache as LayerCache;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::rotary_emb::rope;
use candle_nn::{
    Activation, Embedding, Linear, RmsNorm, VarBuilder, embedding, linear_no_bias, rms_norm,
};

use super::config::TextConfig;

struct Layer {
    input_norm: RmsNorm,
    post_norm: RmsNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl Layer {
    fn load(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let (h, hd) = (cfg.hidden, cfg.head_dim);
        let a = vb.pp("self_attn");
        let m = vb.pp("mlp");
        Ok(Layer {
            input_norm: rms_norm(h, cfg.eps, vb.pp("input_layernorm"))?,
            post_norm: rms_norm(h, cfg.eps, vb.pp("post_attention_layernorm"))?,
            q: linear_no_bias(h, cfg.heads * hd, a.pp("q_proj"))?,
            k: linear_no_bias(h, cfg.kv_heads * hd, a.pp("k_proj"))?,
            v: linear_no_bias(h, cfg.kv_heads * hd, a.pp("v_proj"))?,
            o: linear_no_bias(cfg.heads * hd, h, a.pp("o_proj"))?,
            q_norm: rms_norm(hd, cfg.eps, a.pp("q_norm"))?,
            k_norm: rms_norm(hd, cfg.eps, a.pp("k_norm"))?,
            gate: linear_no_bias(h, cfg.intermediate, m.pp("gate_proj"))?,
            up: linear_no_bias(h, cfg.intermediate, m.pp("up_proj"))?,
            down: linear_no_bias(cfg.intermediate, h, m.pp("down_proj"))?,
        })
    }
}

/// The keys and values of every layer so far (`[1, kv_heads, positions, head_dim]` each).
#[derive(Clone, Default)]
pub(crate) struct KvCache {
    /// Keys and values per layer, grown in place (shared by kept sequences).
    layers: Vec<(LayerCache, LayerCache)>,
}

pub(crate) struct TextModel {
    embed: Embedding,
    layers: Vec<Layer>,
    norm: RmsNorm,
    head: Linear,
    cfg: TextConfig,
    /// Per rotary frequency, which position (0 temporal, 1 height, 2 width) turns it.
    axis: Vec<usize>,
    inv_freq: Vec<f32>,
    act: Activation,
}

impl TextModel {
    pub(crate) fn load(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let lm = vb.pp("model.language_model");
        let embed = embedding(cfg.vocab, cfg.hidden, lm.pp("embed_tokens"))?;
        let layers = (0..cfg.layers)
            .map(|i| Layer::load(cfg, lm.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let norm = rms_norm(cfg.hidden, cfg.eps, lm.pp("norm"))?;
        let head = if cfg.tie_embeddings {
            Linear::new(embed.embeddings().clone(), None)
        } else {
            linear_no_bias(cfg.hidden, cfg.vocab, vb.pp("lm_head"))?
        };
        let half = cfg.head_dim / 2;
        let [_, h, w] = cfg.mrope_section;
        // Interleaved: frequency j turns with the height position when j % 3 == 1 and j < 3 * h, with the
        // width position when j % 3 == 2 and j < 3 * w, else with the temporal one.
        let axis = (0..half)
            .map(|j| match j % 3 {
                1 if j < 3 * h => 1,
                2 if j < 3 * w => 2,
                _ => 0,
            })
            .collect();
        let inv_freq = (0..half)
            .map(|j| 1.0 / (cfg.theta as f32).powf((2 * j) as f32 / cfg.head_dim as f32))
            .collect();
        Ok(TextModel {
            embed,
            layers,
            norm,
            head,
            cfg: cfg.clone(),
            axis,
            inv_freq,
            act: cfg.act,
        })
    }

    pub(crate) fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed.forward(ids)
    }

    pub(crate) fn new_cache(&self) -> KvCache {
        KvCache {
            layers: vec![Default::default(); self.layers.len()],
        }
    }

    fn rotary(&self, positions: &[[u32; 3]], device: &Device) -> Result<(Tensor, Tensor)> {
        let half = self.inv_freq.len();
        let mut angles = Vec::with_capacity(positions.len() * half);
        for p in positions {
            angles.extend((0..half).map(|j| p[self.axis[j]] as f32 * self.inv_freq[j]));
        }
        let angles = Tensor::from_vec(angles, (positions.len(), half), device)?;
        Ok((angles.cos()?, angles.sin()?))
    }

    /// Runs `xs` `[S, hidden]` (embeddings) at rotary `positions` after the `cache`'s sequence, adding
    /// `deepstack[i]` `[S, hidden]` after layer `i`; returns the logits after the last position.
    pub(crate) fn forward(
        &self,
        xs: &Tensor,
        positions: &[[u32; 3]],
        deepstack: &[Tensor],
        cache: &mut KvCache,
    ) -> Result<Vec<f32>> {
        let device = xs.device();
        let seq = xs.dim(0)?;
        let (heads, kv_heads, hd) = (self.cfg.heads, self.cfg.kv_heads, self.cfg.head_dim);
        let (cos, sin) = self.rotary(positions, device)?;
        let past = cache.layers.first().map_or(0, |(k, _)| k.len());
        let mask = if seq > 1 {
            let mask: Vec<f32> = (0..seq)
                .flat_map(|i| {
                    (0..past + seq).map(move |j| if j > past + i { f32::NEG_INFINITY } else { 0.0 })
                })
                .collect();
            Some(Tensor::from_vec(mask, (seq, past + seq), device)?)
        } else {
            None
        };
        let mut xs = xs.unsqueeze(0)?;
        for (i, layer) in self.layers.iter().enumerate() {
            let normed = layer.input_norm.forward(&xs)?;
            let split = |t: Tensor, n: usize| t.reshape((1, seq, n, hd))?.transpose(1, 2);
            let q = split(layer.q.forward(&normed)?, heads)?.apply(&layer.q_norm)?;
            let k = split(layer.k.forward(&normed)?, kv_heads)?.apply(&layer.k_norm)?;
            let v = split(layer.v.forward(&normed)?, kv_heads)?.contiguous()?;
            let q = rope(&q.contiguous()?, &cos, &sin)?;
            let k = rope(&k.contiguous()?, &cos, &sin)?;
            let (keys, values) = &mut cache.layers[i];
            let (k, v) = (keys.append(&k)?, values.append(&v)?);
            let rep = heads / kv_heads;
            let k = candle_transformers::utils::repeat_kv(k, rep)?.contiguous()?;
            let v = candle_transformers::utils::repeat_kv(v, rep)?.contiguous()?;
            let mut scores = (q.matmul(&k.t()?)? / (hd as f64).sqrt())?;
            if let Some(mask) = &mask {
                scores = scores.broadcast_add(mask)?;
            }
            let attended = candle_nn::ops::softmax_last_dim(&scores)?
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((1, seq, heads * hd))?;
            let xs_attn = (&xs + layer.o.forward(&attended)?)?;
            let normed = layer.post_norm.forward(&xs_attn)?;
            let mlp = layer.down.forward(
                &(layer.gate.forward(&normed)?.apply(&self.act)? * layer.up.forward(&normed)?)?,
            )?;
            xs = (xs_attn + mlp)?;
            if let Some(extra) = deepstack.get(i) {
                xs = xs.broadcast_add(&extra.unsqueeze(0)?)?;
            }
        }
        let last = xs.narrow(1, seq - 1, 1)?;
        let logits = self.head.forward(&self.norm.forward(&last)?)?;
        logits.flatten_all()?.to_vec1::<f32>()
    }
}
