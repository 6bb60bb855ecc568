//! The vision half: candle-transformers' CLIP vision tower, the layer LLaVA takes, and the projector.

use candle_core::{IndexOp, Module, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use candle_transformers::models::clip::vision_model::ClipVisionTransformer;

use super::config::LlavaConfig;

/// CLIP tower + LLaVA-1.5's two-layer GELU projector.
pub(crate) struct VisionTower {
    clip: ClipVisionTransformer,
    linear_1: Linear,
    linear_2: Linear,
    feature_layer: usize,
    keep_class_token: bool,
}

impl VisionTower {
    /// `vb` at the checkpoint's root (classic naming).
    pub(crate) fn load(vb: &VarBuilder<'_>, config: &LlavaConfig) -> candle_core::Result<Self> {
        let clip = ClipVisionTransformer::new(vb.pp("vision_tower.vision_model"), &config.vision)?;
        let (w, h) = (config.vision.embed_dim, config.text.hidden_size);
        let projector = vb.pp("multi_modal_projector");
        Ok(VisionTower {
            clip,
            linear_1: linear(w, h, projector.pp("linear_1"))?,
            linear_2: linear(h, h, projector.pp("linear_2"))?,
            feature_layer: config.feature_layer,
            keep_class_token: config.keep_class_token,
        })
    }

    /// Image features `[N, hidden]` of pixel values `[1, 3, S, S]`.
    pub(crate) fn features(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let states = self.clip.output_hidden_states(pixels)?;
        let chosen = states.get(self.feature_layer).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "the vision tower gave {} hidden states, no layer output {}",
                states.len(),
                self.feature_layer + 1
            ))
        })?;
        let rows = if self.keep_class_token {
            chosen.i(0)?
        } else {
            chosen.i((0, 1..))?
        };
        let x = self.linear_1.forward(&rows)?.gelu_erf()?;
        self.linear_2.forward(&x)
    }
}
