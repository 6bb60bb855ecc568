//! What a llava-hf folder's `config.json` (and `generation_config.json`) say, with Hugging Face's defaults,
//! and the tensors that settings imply.

use std::path::Path;

use ambres_core::Error;
use candle_transformers::models::clip::text_model::Activation;
use candle_transformers::models::clip::vision_model::ClipVisionConfig;
use candle_transformers::models::llama;
use serde_json::Value;

use crate::folder::{FolderJson, Weights, eos_ids};

/// Where the checkpoint stores the three parts (the llava-hf naming of `transformers` before 4.52, or the
/// later one with everything under `model.`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Naming {
    /// `language_model.model.*`, `language_model.lm_head`, `vision_tower.*`, `multi_modal_projector.*`.
    Classic,
    /// `model.language_model.*`, `lm_head`, `model.vision_tower.*`, `model.multi_modal_projector.*`.
    Nested,
}

impl Naming {
    /// The stored name of a tensor given in the classic naming.
    pub(crate) fn stored(self, classic: &str) -> String {
        match self {
            Naming::Classic => classic.to_owned(),
            Naming::Nested => {
                if let Some(rest) = classic.strip_prefix("language_model.model.") {
                    format!("model.language_model.{rest}")
                } else if let Some(rest) = classic.strip_prefix("language_model.") {
                    rest.to_owned()
                } else {
                    format!("model.{classic}")
                }
            }
        }
    }
}

/// The settings of a LLaVA checkpoint this backend uses.
#[derive(Clone, Debug)]
pub(crate) struct LlavaConfig {
    pub(crate) text: llama::Config,
    pub(crate) vision: ClipVisionConfig,
    /// The token that stands for an image (`image_token_index`).
    pub(crate) image_token: u32,
    /// Which of the vision tower's layer outputs feeds the projector: index into the outputs of layers
    /// `1..=L` (`vision_feature_layer` `k` is Hugging Face's `hidden_states[k]`, whose entry 0 is the
    /// embeddings).
    pub(crate) feature_layer: usize,
    /// `vision_feature_select_strategy: full` keeps the class token's row; `default` drops it.
    pub(crate) keep_class_token: bool,
    pub(crate) eos: Vec<u32>,
}

impl LlavaConfig {
    /// Image positions one image takes in the prompt.
    pub(crate) fn image_positions(&self) -> usize {
        let side = self.vision.image_size / self.vision.patch_size;
        side * side + usize::from(self.keep_class_token)
    }

    /// Reads `config.json` (required) and `generation_config.json` (optional) in `dir`.
    ///
    /// Keys absent from the file take Hugging Face's defaults (`LlavaConfig`, `LlamaConfig`,
    /// `CLIPVisionConfig`), as `transformers` does; real llava-hf configs rely on them. The `text_config` and
    /// `vision_config` objects themselves are required.
    pub(crate) fn read(dir: &Path) -> Result<Self, Error> {
        let config = FolderJson::required(dir, "config.json", "llava-hf")?;
        config.require_model_type("llava", "LLaVA", "LLaVA-1.5, llava-hf")?;
        let path = config.path.as_path();
        let top = config.keys();
        let t = config.section("text_config", "text_config.")?;
        let v = config.section("vision_config", "vision_config.")?;

        let text_type = t.str_or("model_type", "llama")?;
        if text_type != "llama" {
            return Err(Error::unsupported(format!(
                "text_config.model_type `{text_type}` ({}): the candle LLaVA loader runs llama language models",
                path.display()
            )));
        }
        if t.get("rope_scaling").is_some() {
            return Err(Error::unsupported(format!(
                "text_config.rope_scaling ({}): the candle LLaVA loader runs unscaled rotary positions",
                path.display()
            )));
        }
        let heads = t.usize_or("num_attention_heads", 32)?;
        let hidden = t.usize_or("hidden_size", 4096)?;
        if hidden % heads != 0 || (hidden / heads) % 2 != 0 {
            return Err(Error::model_file(
                path,
                format!(
                    "text_config.hidden_size {hidden} does not split into {heads} heads of even width"
                ),
            ));
        }
        let kv_heads = t.usize_or("num_key_value_heads", heads)?;
        if heads % kv_heads != 0 {
            return Err(Error::model_file(
                path,
                format!(
                    "text_config.num_key_value_heads {kv_heads} does not divide num_attention_heads {heads}"
                ),
            ));
        }
        let tie = t.bool_or(
            "tie_word_embeddings",
            top.bool_or("tie_word_embeddings", false)?,
        )?;
        let text = llama::Config {
            hidden_size: hidden,
            intermediate_size: t.usize_or("intermediate_size", 11008)?,
            vocab_size: t.usize_or("vocab_size", 32000)?,
            num_hidden_layers: t.usize_or("num_hidden_layers", 32)?,
            num_attention_heads: heads,
            num_key_value_heads: kv_heads,
            use_flash_attn: false,
            rms_norm_eps: t.f64_or("rms_norm_eps", 1e-6)?,
            rope_theta: t.f64_or("rope_theta", 10000.0)? as f32,
            bos_token_id: None,
            eos_token_id: None,
            rope_scaling: None,
            max_position_embeddings: t.usize_or("max_position_embeddings", 2048)?,
            tie_word_embeddings: tie,
        };

        let act = v.str_or("hidden_act", "quick_gelu")?;
        if act != "quick_gelu" {
            return Err(Error::unsupported(format!(
                "vision_config.hidden_act `{act}` ({}): candle's CLIP vision tower uses quick_gelu",
                path.display()
            )));
        }
        let eps = v.f64_or("layer_norm_eps", 1e-5)?;
        if (eps - 1e-5).abs() > 1e-12 {
            return Err(Error::unsupported(format!(
                "vision_config.layer_norm_eps {eps} ({}): candle's CLIP vision tower uses 1e-5",
                path.display()
            )));
        }
        let channels = v.usize_or("num_channels", 3)?;
        if channels != 3 {
            return Err(Error::unsupported(format!(
                "vision_config.num_channels {channels} ({}): images are RGB",
                path.display()
            )));
        }
        let vision_width = v.usize_or("hidden_size", 768)?;
        let vision_heads = v.usize_or("num_attention_heads", 12)?;
        if vision_width % vision_heads != 0 {
            return Err(Error::model_file(
                path,
                format!(
                    "vision_config.hidden_size {vision_width} does not split into {vision_heads} heads"
                ),
            ));
        }
        let image_size = v.usize_or("image_size", 224)?;
        let patch_size = v.usize_or("patch_size", 32)?;
        if image_size % patch_size != 0 {
            return Err(Error::model_file(
                path,
                format!(
                    "vision_config.image_size {image_size} is not a multiple of patch_size {patch_size}"
                ),
            ));
        }
        let vision = ClipVisionConfig {
            embed_dim: vision_width,
            activation: Activation::QuickGelu,
            intermediate_size: v.usize_or("intermediate_size", 3072)?,
            num_hidden_layers: v.usize_or("num_hidden_layers", 12)?,
            num_attention_heads: vision_heads,
            projection_dim: v.usize_or("projection_dim", 512)?,
            num_channels: 3,
            image_size,
            patch_size,
        };

        let act = top.str_or("projector_hidden_act", "gelu")?;
        if act != "gelu" {
            return Err(Error::unsupported(format!(
                "projector_hidden_act `{act}` ({}): the LLaVA-1.5 projector is linear → gelu → linear",
                path.display()
            )));
        }
        let layers = vision.num_hidden_layers as i64;
        let feature_layer = match top.get("vision_feature_layer") {
            None => -2,
            Some(Value::Number(n)) if n.as_i64().is_some() => n.as_i64().unwrap_or_default(),
            Some(Value::Array(_)) => {
                return Err(Error::unsupported(format!(
                    "a list of vision_feature_layer values ({}): one layer is supported",
                    path.display()
                )));
            }
            Some(_) => return Err(top.bad("vision_feature_layer", "an integer")),
        };
        let index = if feature_layer < 0 {
            feature_layer + layers + 1
        } else {
            feature_layer
        };
        if !(1..=layers).contains(&index) {
            return Err(Error::model_file(
                path,
                format!(
                    "vision_feature_layer {feature_layer} picks hidden state {index} of a {layers}-layer tower \
                     (1..={layers} are layer outputs; 0, the embeddings, is not supported)"
                ),
            ));
        }
        let keep_class_token = match top.str_or("vision_feature_select_strategy", "default")? {
            "default" => false,
            "full" => true,
            other => {
                return Err(Error::unsupported(format!(
                    "vision_feature_select_strategy `{other}` ({}): `default` or `full`",
                    path.display()
                )));
            }
        };
        // `image_token_index`, or the later configs' `image_token_id`.
        let image_token_key = ["image_token_index", "image_token_id"]
            .into_iter()
            .find(|key| top.get(key).is_some())
            .unwrap_or("image_token_index");
        let image_token = top.id_or(image_token_key, 32000)?;
        let eos = eos_ids(dir, &t)?;
        Ok(LlavaConfig {
            text,
            vision,
            image_token,
            feature_layer: usize::try_from(index - 1).unwrap_or_default(),
            keep_class_token,
            eos,
        })
    }

    /// Every tensor the model reads, in the classic naming, with its shape.
    pub(crate) fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let t = &self.text;
        let (h, i, v) = (t.hidden_size, t.intermediate_size, t.vocab_size);
        let head = h / t.num_attention_heads;
        let kv = t.num_key_value_heads * head;
        let mut out = vec![
            (
                "language_model.model.embed_tokens.weight".to_owned(),
                vec![v, h],
            ),
            ("language_model.model.norm.weight".to_owned(), vec![h]),
        ];
        if !t.tie_word_embeddings {
            out.push(("language_model.lm_head.weight".to_owned(), vec![v, h]));
        }
        for l in 0..t.num_hidden_layers {
            let p = format!("language_model.model.layers.{l}");
            for (name, shape) in [
                ("input_layernorm.weight", vec![h]),
                ("post_attention_layernorm.weight", vec![h]),
                ("self_attn.q_proj.weight", vec![h, h]),
                ("self_attn.k_proj.weight", vec![kv, h]),
                ("self_attn.v_proj.weight", vec![kv, h]),
                ("self_attn.o_proj.weight", vec![h, h]),
                ("mlp.gate_proj.weight", vec![i, h]),
                ("mlp.up_proj.weight", vec![i, h]),
                ("mlp.down_proj.weight", vec![h, i]),
            ] {
                out.push((format!("{p}.{name}"), shape));
            }
        }
        let c = &self.vision;
        let (w, vi, p) = (c.embed_dim, c.intermediate_size, c.patch_size);
        let positions = (c.image_size / p).pow(2) + 1;
        let vm = "vision_tower.vision_model";
        for (name, shape) in [
            ("embeddings.patch_embedding.weight", vec![w, 3, p, p]),
            ("embeddings.class_embedding", vec![w]),
            ("embeddings.position_embedding.weight", vec![positions, w]),
            ("pre_layrnorm.weight", vec![w]),
            ("pre_layrnorm.bias", vec![w]),
            ("post_layernorm.weight", vec![w]),
            ("post_layernorm.bias", vec![w]),
        ] {
            out.push((format!("{vm}.{name}"), shape));
        }
        for l in 0..c.num_hidden_layers {
            let p = format!("{vm}.encoder.layers.{l}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                out.push((format!("{p}.self_attn.{proj}.weight"), vec![w, w]));
                out.push((format!("{p}.self_attn.{proj}.bias"), vec![w]));
            }
            for norm in ["layer_norm1", "layer_norm2"] {
                out.push((format!("{p}.{norm}.weight"), vec![w]));
                out.push((format!("{p}.{norm}.bias"), vec![w]));
            }
            out.push((format!("{p}.mlp.fc1.weight"), vec![vi, w]));
            out.push((format!("{p}.mlp.fc1.bias"), vec![vi]));
            out.push((format!("{p}.mlp.fc2.weight"), vec![w, vi]));
            out.push((format!("{p}.mlp.fc2.bias"), vec![w]));
        }
        for (name, shape) in [
            ("linear_1.weight", vec![h, w]),
            ("linear_1.bias", vec![h]),
            ("linear_2.weight", vec![h, h]),
            ("linear_2.bias", vec![h]),
        ] {
            out.push((format!("multi_modal_projector.{name}"), shape));
        }
        out
    }

    /// Checks that every tensor the settings imply is stored with its shape ([`Weights::check_shapes`]), in
    /// the naming the checkpoint uses, and returns that naming.
    pub(crate) fn check_tensors(&self, weights: &Weights) -> Result<Naming, Error> {
        let naming = if weights
            .shapes
            .contains_key("model.language_model.embed_tokens.weight")
        {
            Naming::Nested
        } else {
            Naming::Classic
        };
        weights.check_shapes(
            self.expected_tensors()
                .into_iter()
                .map(|(name, shape)| (naming.stored(&name), shape)),
        )?;
        Ok(naming)
    }
}
