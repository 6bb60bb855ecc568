//! What a Qwen3-VL folder's `config.json` says (with Hugging Face's `Qwen3VLConfig` defaults), and the
//! tensors those settings imply.

use std::path::Path;

use ambres_core::Error;
use candle_nn::Activation;
use serde_json::Value;

use crate::folder::{FolderJson, Keys, eos_ids};

/// The vision tower's settings (`vision_config`).
#[derive(Clone, Debug)]
pub(crate) struct VisionConfig {
    pub(crate) depth: usize,
    pub(crate) hidden: usize,
    pub(crate) intermediate: usize,
    pub(crate) heads: usize,
    pub(crate) channels: usize,
    pub(crate) patch: usize,
    pub(crate) temporal: usize,
    pub(crate) merge: usize,
    /// The output width (the language model's).
    pub(crate) out_hidden: usize,
    /// The side of the learned position grid (`sqrt(num_position_embeddings)`).
    pub(crate) grid_side: usize,
    /// Blocks after which a DeepStack merger taps the hidden states, in order.
    pub(crate) deepstack: Vec<usize>,
    pub(crate) act: Activation,
}

impl VisionConfig {
    /// Values in one flattened patch (`channels * temporal * patch * patch`).
    pub(crate) fn patch_values(&self) -> usize {
        self.channels * self.temporal * self.patch * self.patch
    }

    pub(crate) fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }
}

/// The language model's settings (`text_config`).
#[derive(Clone, Debug)]
pub(crate) struct TextConfig {
    pub(crate) hidden: usize,
    pub(crate) intermediate: usize,
    pub(crate) layers: usize,
    pub(crate) heads: usize,
    pub(crate) kv_heads: usize,
    pub(crate) head_dim: usize,
    pub(crate) vocab: usize,
    pub(crate) eps: f64,
    pub(crate) theta: f64,
    /// Rotary frequencies given to the temporal, height and width positions (`mrope_section`, interleaved).
    pub(crate) mrope_section: [usize; 3],
    pub(crate) max_positions: usize,
    pub(crate) tie_embeddings: bool,
    pub(crate) act: Activation,
}

/// The settings of a Qwen3-VL checkpoint this backend uses.
#[derive(Clone, Debug)]
pub(crate) struct QwenVlConfig {
    pub(crate) text: TextConfig,
    pub(crate) vision: VisionConfig,
    pub(crate) image_token: u32,
    pub(crate) vision_start: u32,
    pub(crate) vision_end: u32,
    pub(crate) eos: Vec<u32>,
}

fn activation(keys: &Keys<'_>, key: &str, default: &str, path: &Path) -> Result<Activation, Error> {
    match keys.str_or(key, default)? {
        "silu" => Ok(Activation::Silu),
        "gelu_pytorch_tanh" => Ok(Activation::GeluPytorchTanh),
        "gelu" => Ok(Activation::Gelu),
        other => Err(Error::unsupported(format!(
            "{}{key} `{other}` ({}): the candle Qwen3-VL loader runs silu, gelu and gelu_pytorch_tanh",
            keys.prefix,
            path.display()
        ))),
    }
}

impl QwenVlConfig {
    /// Reads `config.json` in `dir`. Absent keys take `Qwen3VLConfig`'s defaults; `text_config` and
    /// `vision_config` themselves are required.
    pub(crate) fn read(dir: &Path) -> Result<Self, Error> {
        let config = FolderJson::required(dir, "config.json", "Qwen3-VL")?;
        config.require_model_type("qwen3_vl", "Qwen-VL", "Qwen3-VL dense")?;
        let path = config.path.as_path();
        let top = config.keys();
        let t = config.section("text_config", "text_config.")?;
        let v = config.section("vision_config", "vision_config.")?;
        let bad = |what: String| Error::model_file(path, what);

        let hidden = t.usize_or("hidden_size", 4096)?;
        let heads = t.usize_or("num_attention_heads", 32)?;
        let kv_heads = t.usize_or("num_key_value_heads", 32)?;
        let head_dim = t.usize_or("head_dim", 128)?;
        if heads % kv_heads != 0 {
            return Err(bad(format!(
                "text_config.num_attention_heads {heads} is not a multiple of num_key_value_heads {kv_heads}"
            )));
        }
        if head_dim % 2 != 0 {
            return Err(bad(format!("text_config.head_dim {head_dim} is odd")));
        }
        if t.bool_or("attention_bias", false)? {
            return Err(Error::unsupported(format!(
                "text_config.attention_bias ({}): Qwen3-VL's attention has no biases",
                path.display()
            )));
        }
        // transformers 4.57 writes `rope_scaling`, later versions `rope_parameters`.
        let rope = t
            .get("rope_scaling")
            .or_else(|| t.get("rope_parameters"))
            .cloned()
            .unwrap_or(Value::Null);
        let rope_keys = Keys {
            path,
            prefix: "text_config.rope_scaling.",
            object: &rope,
        };
        let rope_type = rope_keys.str_or("rope_type", "default")?;
        if rope_type != "default" {
            return Err(Error::unsupported(format!(
                "text_config.rope_scaling.rope_type `{rope_type}` ({}): the candle Qwen3-VL loader runs the \
                 default (unscaled) multimodal rotary positions",
                path.display()
            )));
        }
        if !rope_keys.bool_or("mrope_interleaved", true)? {
            return Err(Error::unsupported(format!(
                "text_config.rope_scaling.mrope_interleaved false ({}): Qwen3-VL interleaves the sections",
                path.display()
            )));
        }
        let half = head_dim / 2;
        let mrope_section = match rope_keys.get("mrope_section") {
            None => [24, 20, 20],
            Some(Value::Array(items)) if items.len() == 3 => {
                let mut out = [0usize; 3];
                for (o, item) in out.iter_mut().zip(items) {
                    *o = item
                        .as_u64()
                        .and_then(|n| usize::try_from(n).ok())
                        .ok_or_else(|| {
                            bad(
                                "`text_config.rope_scaling.mrope_section` must be three integers"
                                    .into(),
                            )
                        })?;
                }
                out
            }
            Some(_) => {
                return Err(bad(
                    "`text_config.rope_scaling.mrope_section` must be three integers".into(),
                ));
            }
        };
        if mrope_section.iter().sum::<usize>() != half {
            return Err(bad(format!(
                "text_config.rope_scaling.mrope_section {mrope_section:?} does not add up to head_dim / 2 = {half} frequencies"
            )));
        }
        let text = TextConfig {
            hidden,
            intermediate: t.usize_or("intermediate_size", 22016)?,
            layers: t.usize_or("num_hidden_layers", 32)?,
            heads,
            kv_heads,
            head_dim,
            vocab: t.usize_or("vocab_size", 151936)?,
            eps: t.f64_or("rms_norm_eps", 1e-6)?,
            theta: t.f64_or("rope_theta", 5_000_000.0)?,
            mrope_section,
            max_positions: t.usize_or("max_position_embeddings", 128_000)?,
            tie_embeddings: t.bool_or(
                "tie_word_embeddings",
                top.bool_or("tie_word_embeddings", false)?,
            )?,
            act: activation(&t, "hidden_act", "silu", path)?,
        };

        let vhidden = v.usize_or("hidden_size", 1152)?;
        let vheads = v.usize_or("num_heads", 16)?;
        if vhidden % vheads != 0 || (vhidden / vheads) % 4 != 0 {
            return Err(bad(format!(
                "vision_config.hidden_size {vhidden} does not split into {vheads} heads of a width divisible by 4"
            )));
        }
        let positions = v.usize_or("num_position_embeddings", 2304)?;
        let grid_side = (positions as f64).sqrt().round() as usize;
        if grid_side * grid_side != positions {
            return Err(bad(format!(
                "vision_config.num_position_embeddings {positions} is not a square"
            )));
        }
        let depth = v.usize_or("depth", 27)?;
        let deepstack = match v.get("deepstack_visual_indexes") {
            None => vec![8, 16, 24],
            Some(Value::Array(items)) => items
                .iter()
                .map(|i| {
                    i.as_u64()
                        .and_then(|n| usize::try_from(n).ok())
                        .filter(|&n| n < depth)
                        .ok_or_else(|| {
                            bad(format!(
                                "`vision_config.deepstack_visual_indexes` must be block indices below depth {depth}"
                            ))
                        })
                })
                .collect::<Result<Vec<_>, _>>()?,
            Some(_) => {
                return Err(bad(
                    "`vision_config.deepstack_visual_indexes` must be a list".into(),
                ));
            }
        };
        if deepstack.len() > text.layers {
            return Err(bad(format!(
                "{} DeepStack taps for {} language-model layers",
                deepstack.len(),
                text.layers
            )));
        }
        let temporal = v.usize_or("temporal_patch_size", 2)?;
        let vision = VisionConfig {
            depth,
            hidden: vhidden,
            intermediate: v.usize_or("intermediate_size", 4304)?,
            heads: vheads,
            channels: v.usize_or("in_channels", 3)?,
            patch: v.usize_or("patch_size", 16)?,
            temporal,
            merge: v.usize_or("spatial_merge_size", 2)?,
            out_hidden: v.usize_or("out_hidden_size", hidden)?,
            grid_side,
            deepstack,
            act: activation(&v, "hidden_act", "gelu_pytorch_tanh", path)?,
        };
        if vision.channels != 3 {
            return Err(Error::unsupported(format!(
                "vision_config.in_channels {} ({}): images are RGB",
                vision.channels,
                path.display()
            )));
        }
        if vision.out_hidden != hidden {
            return Err(bad(format!(
                "vision_config.out_hidden_size {} is not text_config.hidden_size {hidden}",
                vision.out_hidden
            )));
        }
        let eos = eos_ids(dir, &t)?;
        Ok(QwenVlConfig {
            text,
            vision,
            image_token: top.id_or("image_token_id", 151655)?,
            vision_start: top.id_or("vision_start_token_id", 151652)?,
            vision_end: top.id_or("vision_end_token_id", 151653)?,
            eos,
        })
    }

    /// Every tensor the settings imply, with its shape, in the official naming.
    pub(crate) fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let (t, v) = (&self.text, &self.vision);
        let mut out = Vec::new();
        let mut add = |name: String, shape: Vec<usize>| out.push((name, shape));
        let vp = "model.visual";
        add(
            format!("{vp}.patch_embed.proj.weight"),
            vec![v.hidden, v.channels, v.temporal, v.patch, v.patch],
        );
        add(format!("{vp}.patch_embed.proj.bias"), vec![v.hidden]);
        add(
            format!("{vp}.pos_embed.weight"),
            vec![v.grid_side * v.grid_side, v.hidden],
        );
        for i in 0..v.depth {
            let b = format!("{vp}.blocks.{i}");
            for norm in ["norm1", "norm2"] {
                add(format!("{b}.{norm}.weight"), vec![v.hidden]);
                add(format!("{b}.{norm}.bias"), vec![v.hidden]);
            }
            add(format!("{b}.attn.qkv.weight"), vec![3 * v.hidden, v.hidden]);
            add(format!("{b}.attn.qkv.bias"), vec![3 * v.hidden]);
            add(format!("{b}.attn.proj.weight"), vec![v.hidden, v.hidden]);
            add(format!("{b}.attn.proj.bias"), vec![v.hidden]);
            add(
                format!("{b}.mlp.linear_fc1.weight"),
                vec![v.intermediate, v.hidden],
            );
            add(format!("{b}.mlp.linear_fc1.bias"), vec![v.intermediate]);
            add(
                format!("{b}.mlp.linear_fc2.weight"),
                vec![v.hidden, v.intermediate],
            );
            add(format!("{b}.mlp.linear_fc2.bias"), vec![v.hidden]);
        }
        let merged = v.hidden * v.merge * v.merge;
        let mut merger = |prefix: String, norm: usize| {
            add(format!("{prefix}.norm.weight"), vec![norm]);
            add(format!("{prefix}.norm.bias"), vec![norm]);
            add(format!("{prefix}.linear_fc1.weight"), vec![merged, merged]);
            add(format!("{prefix}.linear_fc1.bias"), vec![merged]);
            add(
                format!("{prefix}.linear_fc2.weight"),
                vec![v.out_hidden, merged],
            );
            add(format!("{prefix}.linear_fc2.bias"), vec![v.out_hidden]);
        };
        merger(format!("{vp}.merger"), v.hidden);
        for j in 0..v.deepstack.len() {
            merger(format!("{vp}.deepstack_merger_list.{j}"), merged);
        }
        let lm = "model.language_model";
        add(format!("{lm}.embed_tokens.weight"), vec![t.vocab, t.hidden]);
        for i in 0..t.layers {
            let l = format!("{lm}.layers.{i}");
            add(format!("{l}.input_layernorm.weight"), vec![t.hidden]);
            add(
                format!("{l}.post_attention_layernorm.weight"),
                vec![t.hidden],
            );
            add(
                format!("{l}.self_attn.q_proj.weight"),
                vec![t.heads * t.head_dim, t.hidden],
            );
            add(
                format!("{l}.self_attn.k_proj.weight"),
                vec![t.kv_heads * t.head_dim, t.hidden],
            );
            add(
                format!("{l}.self_attn.v_proj.weight"),
                vec![t.kv_heads * t.head_dim, t.hidden],
            );
            add(
                format!("{l}.self_attn.o_proj.weight"),
                vec![t.hidden, t.heads * t.head_dim],
            );
            add(format!("{l}.self_attn.q_norm.weight"), vec![t.head_dim]);
            add(format!("{l}.self_attn.k_norm.weight"), vec![t.head_dim]);
            add(
                format!("{l}.mlp.gate_proj.weight"),
                vec![t.intermediate, t.hidden],
            );
            add(
                format!("{l}.mlp.up_proj.weight"),
                vec![t.intermediate, t.hidden],
            );
            add(
                format!("{l}.mlp.down_proj.weight"),
                vec![t.hidden, t.intermediate],
            );
        }
        add(format!("{lm}.norm.weight"), vec![t.hidden]);
        if !t.tie_embeddings {
            add("lm_head.weight".to_owned(), vec![t.vocab, t.hidden]);
        }
        out
    }
}
