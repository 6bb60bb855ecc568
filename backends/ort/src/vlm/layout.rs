//! The signatures of the three graphs of an ONNX-exported VLM, checked when the model is built.

use std::path::Path;

use ambres_core::Error;
use ort::session::Session;
use ort::value::TensorElementType;

use crate::graph::{Graph, TensorSpec, shape_text};

const PIXELS: &[&str] = &["pixel_values"];
const FEATURES: &[&str] = &["image_features", "image_embeds", "vision_embeds"];
const INPUT_IDS: &[&str] = &["input_ids"];
const EMBEDS: &[&str] = &["inputs_embeds"];
const ATTENTION_MASK: &[&str] = &["attention_mask"];
const POSITION_IDS: &[&str] = &["position_ids"];
const USE_CACHE_BRANCH: &[&str] = &["use_cache_branch"];
const LOGITS: &[&str] = &["logits"];

/// The vision encoder: `pixel_values` `[1, 3, H, W]` → image features `[1, N, D]` or `[N, D]`.
#[derive(Debug)]
pub(crate) struct VisionLayout {
    pub(crate) pixels: String,
    /// The graph's fixed `(H, W)`, when it has one.
    pub(crate) fixed_size: Option<(usize, usize)>,
    pub(crate) features: String,
}

/// The embedding graph: `input_ids` i64 `[1, S]` → `inputs_embeds` f32 `[1, S, D]`.
#[derive(Debug)]
pub(crate) struct EmbedLayout {
    pub(crate) input_ids: String,
    pub(crate) embeds: String,
}

/// One layer's cache tensors: input and output names.
#[derive(Debug)]
pub(crate) struct KvNames {
    pub(crate) past: String,
    pub(crate) present: String,
}

/// The decoder with past: see the module docs of [`crate::vlm`].
#[derive(Debug)]
pub(crate) struct DecoderLayout {
    pub(crate) embeds: String,
    pub(crate) attention_mask: Option<String>,
    pub(crate) position_ids: Option<String>,
    pub(crate) use_cache_branch: Option<String>,
    pub(crate) logits: String,
    /// Key then value, per layer, in layer order.
    pub(crate) kv: Vec<KvNames>,
    /// KV heads and head size of every cache tensor.
    pub(crate) kv_heads: usize,
    pub(crate) head_dim: usize,
    /// The logits' width, when fixed.
    pub(crate) vocab: Option<usize>,
}

/// All three, with the model width `D` they agree on.
#[derive(Debug)]
pub(crate) struct Layout {
    pub(crate) vision: Option<VisionLayout>,
    pub(crate) embed: EmbedLayout,
    pub(crate) decoder: DecoderLayout,
    pub(crate) width: usize,
}

fn fixed(spec: &TensorSpec, axis: usize) -> Option<usize> {
    spec.dim(axis).map(|d| d as usize)
}

fn check_vision(path: &Path, session: &Session) -> Result<(VisionLayout, Option<usize>), Error> {
    let g = Graph::new(path, session);
    let pixels = g.input(PIXELS)?;
    // SmolVLM / Idefics3 exports split an image into tiles: refused here, before anything runs.
    if let Some(other) = session
        .inputs()
        .iter()
        .map(|o| o.name())
        .find(|n| *n != pixels.name)
    {
        return Err(Error::unsupported(format!(
            "{}: the vision encoder's input `{other}` is not one this backend feeds: it feeds `{}` alone \
             (SmolVLM/Idefics3-style `pixel_attention_mask` and image tiles are not supported)",
            path.display(),
            pixels.name
        )));
    }
    if pixels.shape.len() == 5 {
        return Err(Error::unsupported(format!(
            "{}: `{}` is {}, an axis of image tiles (SmolVLM/Idefics3): only one whole image [1, 3, H, W] \
             per run is supported",
            path.display(),
            pixels.name,
            shape_text(&pixels.shape)
        )));
    }
    g.expect(&pixels, TensorElementType::Float32, &[-1, 3, -1, -1])?;
    let features = g.output(FEATURES)?;
    if features.ty != TensorElementType::Float32 || !(2..=3).contains(&features.shape.len()) {
        return Err(g.error(format!(
            "`{}` must be float32 [1, N, D] or [N, D], it is {} {}",
            features.name,
            features.ty,
            shape_text(&features.shape)
        )));
    }
    let width = fixed(&features, features.shape.len() - 1);
    let fixed_size = fixed(&pixels, 2).zip(fixed(&pixels, 3));
    Ok((
        VisionLayout {
            pixels: pixels.name,
            fixed_size,
            features: features.name,
        },
        width,
    ))
}

fn check_embed(path: &Path, session: &Session) -> Result<(EmbedLayout, Option<usize>), Error> {
    let g = Graph::new(path, session);
    let ids = g.input(INPUT_IDS)?;
    g.expect(&ids, TensorElementType::Int64, &[-1, -1])?;
    let embeds = g.output(EMBEDS)?;
    g.expect(&embeds, TensorElementType::Float32, &[-1, -1, -1])?;
    let width = fixed(&embeds, 2);
    Ok((
        EmbedLayout {
            input_ids: ids.name,
            embeds: embeds.name,
        },
        width,
    ))
}

fn check_decoder(path: &Path, session: &Session) -> Result<(DecoderLayout, Option<usize>), Error> {
    let g = Graph::new(path, session);
    let f32t = TensorElementType::Float32;
    let embeds = g.input(EMBEDS)?;
    g.expect(&embeds, f32t, &[-1, -1, -1])?;
    let attention_mask = g.optional_input(ATTENTION_MASK)?;
    if let Some(spec) = &attention_mask {
        g.expect(spec, TensorElementType::Int64, &[-1, -1])?;
    }
    let position_ids = g.optional_input(POSITION_IDS)?;
    if let Some(spec) = &position_ids {
        if spec.shape.len() == 3 {
            return Err(Error::unsupported(format!(
                "{}: `{}` is {}: multimodal rotary positions (Qwen2-VL's M-RoPE) are not supported, only \
                 one position per token",
                path.display(),
                spec.name,
                shape_text(&spec.shape)
            )));
        }
        g.expect(spec, TensorElementType::Int64, &[-1, -1])?;
    }
    let use_cache_branch = g.optional_input(USE_CACHE_BRANCH)?;
    if let Some(spec) = &use_cache_branch {
        g.expect(spec, TensorElementType::Bool, &[1])?;
    }
    let logits = g.output(LOGITS)?;
    g.expect(&logits, f32t, &[-1, -1, -1])?;

    let mut kv = Vec::new();
    let mut dims: Option<(String, i64, i64)> = None;
    for layer in 0.. {
        let key = format!("past_key_values.{layer}.key");
        if g.optional_input(&[key.as_str()])?.is_none() {
            break;
        }
        for part in ["key", "value"] {
            let past_name = format!("past_key_values.{layer}.{part}");
            let past = g.input(&[past_name.as_str()])?;
            g.expect(&past, f32t, &[-1, -1, -1, -1])?;
            let (heads, head_dim) = (past.shape[1], past.shape[3]);
            if heads < 1 || head_dim < 1 {
                return Err(g.error(format!(
                    "`{}` has shape {}: the KV heads (axis 1) and head size (axis 3) must be fixed",
                    past.name,
                    shape_text(&past.shape)
                )));
            }
            match &dims {
                None => dims = Some((past.name.clone(), heads, head_dim)),
                Some((first, h, d)) if (*h, *d) != (heads, head_dim) => {
                    return Err(g.error(format!(
                        "`{}` has {heads} heads of {head_dim}, but `{first}` has {h} of {d}",
                        past.name
                    )));
                }
                Some(_) => {}
            }
            let present_name = format!("present.{layer}.{part}");
            let present = g.output(&[present_name.as_str()])?;
            g.expect(&present, f32t, &[-1, heads, -1, head_dim])?;
            kv.push(KvNames {
                past: past.name,
                present: present.name,
            });
        }
    }
    let Some((_, kv_heads, head_dim)) = dims else {
        return Err(g.error(
            "the graph has no input `past_key_values.0.key`: a decoder with past (decoder_model_merged) is needed",
        ));
    };
    let known: Vec<&str> = [
        Some(embeds.name.as_str()),
        attention_mask.as_ref().map(|s| s.name.as_str()),
        position_ids.as_ref().map(|s| s.name.as_str()),
        use_cache_branch.as_ref().map(|s| s.name.as_str()),
    ]
    .into_iter()
    .flatten()
    .chain(kv.iter().map(|n| n.past.as_str()))
    .collect();
    if let Some(other) = session
        .inputs()
        .iter()
        .map(|o| o.name())
        .find(|n| !known.contains(n))
    {
        return Err(g.error(format!(
            "input `{other}` is not one this backend feeds (inputs_embeds, attention_mask, position_ids, \
             use_cache_branch, past_key_values.N.key/value)"
        )));
    }
    Ok((
        DecoderLayout {
            embeds: embeds.name.clone(),
            attention_mask: attention_mask.map(|s| s.name),
            position_ids: position_ids.map(|s| s.name),
            use_cache_branch: use_cache_branch.map(|s| s.name),
            vocab: fixed(&logits, 2),
            logits: logits.name,
            kv,
            kv_heads: kv_heads as usize,
            head_dim: head_dim as usize,
        },
        fixed(&embeds, 2),
    ))
}

impl Layout {
    /// Checks the graphs and that their widths agree (the embedding width `D` of the embedding graph, the
    /// decoder's `inputs_embeds` and the vision features).
    pub(crate) fn check(
        vision: Option<(&Path, &Session)>,
        (embed_path, embed): (&Path, &Session),
        (decoder_path, decoder): (&Path, &Session),
    ) -> Result<Layout, Error> {
        let (embed_layout, embed_width) = check_embed(embed_path, embed)?;
        let (decoder_layout, decoder_width) = check_decoder(decoder_path, decoder)?;
        let width = match (embed_width, decoder_width) {
            (Some(a), Some(b)) if a != b => {
                return Err(Error::model_file(
                    embed_path,
                    format!(
                        "it gives embeddings of width {a}, but {} takes `inputs_embeds` of width {b}",
                        decoder_path.display()
                    ),
                ));
            }
            (Some(w), _) | (None, Some(w)) => w,
            (None, None) => {
                return Err(Error::model_file(
                    decoder_path,
                    "the embedding width (last axis of `inputs_embeds`) must be fixed",
                ));
            }
        };
        let vision = match vision {
            None => None,
            Some((path, session)) => {
                let (layout, features) = check_vision(path, session)?;
                if let Some(f) = features.filter(|f| *f != width) {
                    return Err(Error::model_file(
                        path,
                        format!(
                            "it gives image features of width {f}, but the embeddings have width {width}"
                        ),
                    ));
                }
                Some(layout)
            }
        };
        Ok(Layout {
            vision,
            embed: embed_layout,
            decoder: decoder_layout,
            width,
        })
    }
}
