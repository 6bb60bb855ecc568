//! SAM (Segment Anything) as a `Segmenter`: candle-transformers' `segment_anything` modules (the SAM ViT
//! image encoder or MobileSAM's TinyViT, the prompt encoder, the mask decoder) loaded from a checkpoint in
//! the official key naming, with the official predictor's pre- and post-processing.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use ambres_core::model::run_blocking;
use ambres_core::roles::Segmenter;
use ambres_core::scene::{Mask, Observation};
use ambres_core::segment::{EmbeddingCache, PointLabel, ScoredMask, SegmentPrompt};
use ambres_core::{Error, Result};
use async_trait::async_trait;
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::segment_anything::image_encoder::ImageEncoderViT;
use candle_transformers::models::segment_anything::mask_decoder::MaskDecoder;
use candle_transformers::models::segment_anything::prompt_encoder::PromptEncoder;
use candle_transformers::models::segment_anything::tiny_vit::{TinyViT, tiny_vit_5m};

use crate::imageops::{Filter, resample};
use crate::runtime::{BACKEND, candle_error};

/// Default number of images whose embeddings a [`CandleSam`] keeps.
pub const DEFAULT_SAM_IMAGE_CACHE: usize = 4;

/// SAM's pixel mean and std (0–255 scale).
const PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// What the official mask decoder's two-way transformer has (candle-transformers builds exactly this).
const DECODER_DEPTH: usize = 2;
const DECODER_MLP: usize = 2048;

/// Loads a SAM checkpoint (`.safetensors` with the official `segment_anything` key names).
///
/// ```no_run
/// use ambres_candle::SamBuilder;
///
/// let sam = SamBuilder::new("sam_vit_b_01ec64.safetensors").build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct SamBuilder {
    path: PathBuf,
    image_cache: usize,
    device: Device,
}

impl SamBuilder {
    /// A builder for the checkpoint at `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        SamBuilder {
            path: path.into(),
            image_cache: DEFAULT_SAM_IMAGE_CACHE,
            device: Device::Cpu,
        }
    }

    /// How many images' embeddings are kept, by `Observation::id` (0: encode every time). Default
    /// [`DEFAULT_SAM_IMAGE_CACHE`].
    pub fn with_image_cache(mut self, images: usize) -> Self {
        self.image_cache = images;
        self
    }

    /// The device to run on. Default the CPU.
    pub fn with_device(mut self, device: Device) -> Self {
        self.device = device;
        self
    }

    /// Reads the checkpoint, finds every size from its tensor shapes and loads it (memory-mapped, F32).
    ///
    /// # Errors
    /// [`Error::ModelFile`] for a missing or unreadable file, one that is not safetensors, no SAM ViT or
    /// TinyViT encoder keys, or a missing tensor or one of the wrong shape (the message names it);
    /// [`Error::Unsupported`] for a mask decoder other than SAM's (two-way transformer depth 2, MLP 2048).
    pub fn build(self) -> Result<CandleSam> {
        let path = &self.path;
        if !path.is_file() {
            return Err(Error::model_file(path, "missing: no such SAM checkpoint"));
        }
        // SAFETY: the file is memory-mapped read-only; like every safetensors loader this relies on no one
        // changing it while the model is loaded.
        let stored = unsafe { MmapedSafetensors::new(path) }.map_err(|e| {
            Error::model_file(path, format!("not a readable safetensors file: {e}"))
        })?;
        let shapes: HashMap<String, Vec<usize>> = stored
            .tensors()
            .into_iter()
            .map(|(name, view)| (name, view.shape().to_vec()))
            .collect();
        let layout = Layout::read(&shapes, path)?;
        let vb = VarBuilder::from_backend(Box::new(stored), DType::F32, self.device.clone());
        let load = |e: candle_core::Error| {
            Error::model_file(path, format!("candle could not load the SAM weights: {e}"))
        };
        let encoder = match &layout.encoder {
            EncoderLayout::Vit {
                width,
                depth,
                heads,
                window,
                global,
                patch,
            } => Encoder::Vit(Box::new(
                ImageEncoderViT::new(
                    layout.input,
                    *patch,
                    3,
                    *width,
                    *depth,
                    *heads,
                    layout.prompt_width,
                    true,
                    true,
                    true,
                    *window,
                    global,
                    vb.pp("image_encoder"),
                )
                .map_err(load)?,
            )),
            EncoderLayout::TinyVit => {
                Encoder::TinyVit(Box::new(tiny_vit_5m(vb.pp("image_encoder")).map_err(load)?))
            }
        };
        let prompt = PromptEncoder::new(
            layout.prompt_width,
            (layout.grid, layout.grid),
            (layout.input, layout.input),
            layout.mask_in_chans,
            vb.pp("prompt_encoder"),
        )
        .map_err(load)?;
        let sparse =
            SparsePrompt::load(&vb.pp("prompt_encoder"), layout.prompt_width, layout.input)
                .map_err(load)?;
        let decoder = MaskDecoder::new(
            layout.prompt_width,
            layout.multimask_outputs,
            layout.iou_depth,
            layout.iou_hidden,
            vb.pp("mask_decoder"),
        )
        .map_err(load)?;
        let name = match layout.encoder {
            EncoderLayout::Vit { .. } => "sam",
            EncoderLayout::TinyVit => "mobile-sam",
        };
        Ok(CandleSam {
            inner: Arc::new(SamShared {
                name,
                path: self.path.clone(),
                encoder,
                prompt,
                sparse,
                decoder,
                input: layout.input,
                grid: layout.grid,
                cache: EmbeddingCache::new(self.image_cache),
                decoder_runs: AtomicU64::new(0),
                device: self.device,
            }),
        })
    }
}

/// The image encoder's sizes, read from the tensor shapes.
#[derive(Clone, Debug, PartialEq)]
enum EncoderLayout {
    Vit {
        width: usize,
        depth: usize,
        heads: usize,
        window: usize,
        global: Vec<usize>,
        patch: usize,
    },
    /// MobileSAM's TinyViT-5M (its sizes are fixed).
    TinyVit,
}

/// Every size the modules need, read from the checkpoint's tensor shapes.
#[derive(Clone, Debug, PartialEq)]
struct Layout {
    encoder: EncoderLayout,
    /// The side of the square the encoder takes (1024 for the released checkpoints).
    input: usize,
    /// The side of the image embedding.
    grid: usize,
    prompt_width: usize,
    mask_in_chans: usize,
    multimask_outputs: usize,
    iou_depth: usize,
    iou_hidden: usize,
}

impl Layout {
    fn read(shapes: &HashMap<String, Vec<usize>>, path: &Path) -> Result<Layout> {
        let shape = |name: &str, rank: usize| -> Result<&[usize]> {
            let s = shapes
                .get(name)
                .ok_or_else(|| Error::model_file(path, format!("missing tensor `{name}`")))?;
            if s.len() != rank {
                return Err(Error::model_file(
                    path,
                    format!("tensor `{name}` has shape {s:?}, expected {rank} dimensions"),
                ));
            }
            Ok(s)
        };
        let count = |prefix: &str, suffix: &str| {
            (0..)
                .take_while(|i| shapes.contains_key(&format!("{prefix}.{i}.{suffix}")))
                .count()
        };
        let e = "image_encoder";
        let (encoder, input, grid, out_chans) = if shapes
            .contains_key(&format!("{e}.patch_embed.proj.weight"))
        {
            let p = shape(&format!("{e}.patch_embed.proj.weight"), 4)?;
            let (width, patch) = (p[0], p[2]);
            let pos = shape(&format!("{e}.pos_embed"), 4)?;
            let grid = pos[1];
            let depth = count(&format!("{e}.blocks"), "norm1.weight");
            if depth == 0 {
                return Err(Error::model_file(
                    path,
                    format!("missing tensor `{e}.blocks.0.norm1.weight`"),
                ));
            }
            let mut global = Vec::new();
            let mut window = None;
            let mut head_dim = None;
            for i in 0..depth {
                let r = shape(&format!("{e}.blocks.{i}.attn.rel_pos_h"), 2)?;
                let side = r[0].div_ceil(2);
                head_dim.get_or_insert(r[1]);
                if side == grid {
                    global.push(i);
                } else if *window.get_or_insert(side) != side {
                    return Err(Error::model_file(
                        path,
                        format!(
                            "block {i}'s relative positions span a {side}-token window; earlier blocks use another"
                        ),
                    ));
                }
            }
            let head_dim = head_dim.unwrap_or(width).max(1);
            if width % head_dim != 0 {
                return Err(Error::model_file(
                    path,
                    format!(
                        "the encoder width {width} is not a multiple of the head width {head_dim}"
                    ),
                ));
            }
            let out = shape(&format!("{e}.neck.0.weight"), 4)?[0];
            (
                EncoderLayout::Vit {
                    width,
                    depth,
                    heads: width / head_dim,
                    window: window.unwrap_or(14),
                    global,
                    patch,
                },
                grid * patch,
                grid,
                out,
            )
        } else if shapes.contains_key(&format!("{e}.patch_embed.seq.0.c.weight")) {
            (EncoderLayout::TinyVit, 1024, 64, 256)
        } else {
            return Err(Error::model_file(
                path,
                "neither a SAM ViT image encoder (`image_encoder.patch_embed.proj.weight`) nor MobileSAM's \
                 TinyViT (`image_encoder.patch_embed.seq.0.c.weight`)",
            ));
        };
        let prompt_width = shape("prompt_encoder.no_mask_embed.weight", 2)?[1];
        if prompt_width != out_chans {
            return Err(Error::model_file(
                path,
                format!(
                    "the image embedding has {out_chans} channels but the prompt encoder {prompt_width}"
                ),
            ));
        }
        let mask_in_chans = shape("prompt_encoder.mask_downscaling.3.weight", 4)?[0];
        let tokens = shape("mask_decoder.mask_tokens.weight", 2)?[0];
        let layers = count("mask_decoder.transformer.layers", "norm1.weight");
        let mlp = shape("mask_decoder.transformer.layers.0.mlp.lin1.weight", 2)?[0];
        if layers != DECODER_DEPTH || mlp != DECODER_MLP || prompt_width % 16 != 0 || tokens < 2 {
            return Err(Error::unsupported(format!(
                "a mask decoder with {layers} two-way layers, MLP {mlp}, width {prompt_width} and {tokens} mask \
                 tokens ({}): SAM's has {DECODER_DEPTH} layers, MLP {DECODER_MLP}, a width that is a multiple of \
                 16 and at least two mask tokens",
                path.display()
            )));
        }
        let iou_depth = count("mask_decoder.iou_prediction_head.layers", "weight");
        let iou_hidden = shape("mask_decoder.iou_prediction_head.layers.0.weight", 2)?[0];
        Ok(Layout {
            encoder,
            input,
            grid,
            prompt_width,
            mask_in_chans,
            multimask_outputs: tokens - 1,
            iou_depth,
            iou_hidden,
        })
    }
}

/// The prompt encoder's sparse half, computed here as the official `PromptEncoder` does: candle-transformers'
/// box embedding loses a dimension (`embed_boxes` indexes the corner axis away), so boxes and points are
/// embedded from the checkpoint's tensors directly.
struct SparsePrompt {
    /// `pe_layer.positional_encoding_gaussian_matrix` `[2, width / 2]`.
    gaussian: Tensor,
    /// `point_embeddings.{0..3}`: background, foreground, box top-left, box bottom-right; each `[1, width]`.
    points: [Tensor; 4],
    not_a_point: Tensor,
    input: usize,
}

impl SparsePrompt {
    fn load(vb: &VarBuilder<'_>, width: usize, input: usize) -> candle_core::Result<Self> {
        let point = |i: usize| vb.get((1, width), &format!("point_embeddings.{i}.weight"));
        Ok(SparsePrompt {
            gaussian: vb.get(
                (2, width / 2),
                "pe_layer.positional_encoding_gaussian_matrix",
            )?,
            points: [point(0)?, point(1)?, point(2)?, point(3)?],
            not_a_point: vb.get((1, width), "not_a_point_embed.weight")?,
            input,
        })
    }

    /// Random Fourier features of pixel positions `[n, 2]` in the input frame (pixel centres): `[n, width]`.
    fn position(&self, coords: &[f32]) -> candle_core::Result<Tensor> {
        let n = coords.len() / 2;
        let unit: Vec<f32> = coords
            .iter()
            .map(|c| 2.0 * ((c + 0.5) / self.input as f32) - 1.0)
            .collect();
        let projected = (Tensor::from_vec(unit, (n, 2), self.gaussian.device())?
            .matmul(&self.gaussian)?
            * (2.0 * std::f64::consts::PI))?;
        Tensor::cat(&[projected.sin()?, projected.cos()?], 1)
    }

    /// The sparse prompt embeddings `[1, tokens, width]`: each point (`not_a_point` for padding, plus the
    /// background or foreground embedding), a padding point when there is no box, then the box corners.
    fn embed(
        &self,
        points: &[(f32, f32, PointLabel)],
        bbox: Option<[f32; 4]>,
    ) -> candle_core::Result<Tensor> {
        let mut rows = Vec::new();
        if !points.is_empty() || bbox.is_none() {
            let coords: Vec<f32> = points.iter().flat_map(|(x, y, _)| [*x, *y]).collect();
            let encoded = if coords.is_empty() {
                None
            } else {
                Some(self.position(&coords)?)
            };
            for (i, (_, _, label)) in points.iter().enumerate() {
                let pe = encoded.as_ref().map(|e| e.narrow(0, i, 1)).transpose()?;
                let extra = match label {
                    PointLabel::Background => &self.points[0],
                    PointLabel::Foreground => &self.points[1],
                };
                if let Some(pe) = pe {
                    rows.push((pe + extra)?);
                }
            }
            if bbox.is_none() {
                rows.push(self.not_a_point.clone());
            }
        }
        if let Some([x0, y0, x1, y1]) = bbox {
            let corners = self.position(&[x0, y0, x1, y1])?;
            rows.push(corners.narrow(0, 0, 1)?.broadcast_add(&self.points[2])?);
            rows.push(corners.narrow(0, 1, 1)?.broadcast_add(&self.points[3])?);
        }
        Tensor::cat(&rows, 0)?.unsqueeze(0)
    }
}

enum Encoder {
    Vit(Box<ImageEncoderViT>),
    TinyVit(Box<TinyViT>),
}

struct SamShared {
    name: &'static str,
    path: PathBuf,
    encoder: Encoder,
    prompt: PromptEncoder,
    sparse: SparsePrompt,
    decoder: MaskDecoder,
    input: usize,
    grid: usize,
    /// Image embeddings `[1, C, grid, grid]` by `Observation::id`.
    cache: EmbeddingCache<Tensor>,
    decoder_runs: AtomicU64,
    device: Device,
}

/// SAM (ViT) or MobileSAM (TinyViT) on candle, as an `ambres_core` [`Segmenter`].
///
/// As the official `SamPredictor`: the image is resized so its longer side is the encoder's input size
/// (PIL bilinear, as `ResizeLongestSide`), normalised with SAM's pixel mean and std and padded at the bottom
/// and right; its embedding is cached by `Observation::id`, so a second prompt on the same image runs only
/// the prompt encoder and the mask decoder ([`CandleSam::encoder_runs`], [`CandleSam::decoder_runs`]).
/// Prompt points and boxes are scaled into the resized frame. The low-resolution mask logits are upsampled
/// bilinearly (half-pixel centres) to the input size, cropped to the resized image, upsampled to the original
/// size and thresholded at 0. One foreground point alone gives the multimask output (three masks); several
/// points or a box give the single-mask output. Scores are the predicted IoUs, clamped to [0, 1].
///
/// Work runs on a blocking thread, never on the async executor. Cloning is cheap (an `Arc`).
#[derive(Clone)]
pub struct CandleSam {
    inner: Arc<SamShared>,
}

impl fmt::Debug for CandleSam {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CandleSam")
            .field("name", &self.inner.name)
            .field("path", &self.inner.path)
            .field("input", &self.inner.input)
            .finish_non_exhaustive()
    }
}

/// The size an image of `width`×`height` is resized to so its longer side is `target` (rounded as
/// `ResizeLongestSide.get_preprocess_shape`).
fn resized_size(width: u32, height: u32, target: usize) -> (u32, u32) {
    let scale = target as f64 / f64::from(width.max(height));
    let w = (f64::from(width) * scale + 0.5) as u32;
    let h = (f64::from(height) * scale + 0.5) as u32;
    (w.max(1), h.max(1))
}

/// Bilinear resampling of one plane as `F.interpolate(..., mode="bilinear", align_corners=False)`.
fn interpolate(plane: &[f32], from: (usize, usize), to: (usize, usize)) -> Vec<f32> {
    let axis = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32)> {
        let scale = n_in as f32 / n_out as f32;
        (0..n_out)
            .map(|i| {
                let src = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (src as usize).min(n_in - 1);
                let i1 = (i0 + 1).min(n_in - 1);
                (i0, i1, src - i0 as f32)
            })
            .collect()
    };
    let ((ih, iw), (oh, ow)) = (from, to);
    let (ys, xs) = (axis(ih, oh), axis(iw, ow));
    let mut out = Vec::with_capacity(oh * ow);
    for &(y0, y1, ly) in &ys {
        for &(x0, x1, lx) in &xs {
            let at = |y: usize, x: usize| plane[y * iw + x];
            let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
            let bottom = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
            out.push(top * (1.0 - ly) + bottom * ly);
        }
    }
    out
}

/// A low-resolution mask (`side`×`side` logits over the padded input) as a mask of the original image:
/// upsampled to the input size, cropped to the resized image, upsampled to the original size, logits > 0.
fn postprocess(
    low: &[f32],
    side: usize,
    input: usize,
    resized: (u32, u32),
    original: (u32, u32),
) -> Result<Mask> {
    let full = interpolate(low, (side, side), (input, input));
    let (rw, rh) = (resized.0 as usize, resized.1 as usize);
    let cropped: Vec<f32> = (0..rh)
        .flat_map(|y| full[y * input..y * input + rw].iter().copied())
        .collect();
    let (w, h) = original;
    let logits = interpolate(&cropped, (rh, rw), (h as usize, w as usize));
    Mask::new(w, h, logits.iter().map(|&v| v > 0.0).collect())
}

impl CandleSam {
    /// A builder for the checkpoint at `path`.
    pub fn builder(path: impl Into<PathBuf>) -> SamBuilder {
        SamBuilder::new(path)
    }

    /// How many times the image encoder has run (embedding-cache misses).
    pub fn encoder_runs(&self) -> u64 {
        self.inner.cache.misses()
    }

    /// How many times the mask decoder has run (one per prompt).
    pub fn decoder_runs(&self) -> u64 {
        self.inner.decoder_runs.load(Ordering::Relaxed)
    }

    /// The side of the square the encoder takes.
    pub fn input_size(&self) -> usize {
        self.inner.input
    }

    /// The image embedding of `observation` (cached).
    fn embedding(&self, observation: &Observation) -> Result<Arc<Tensor>> {
        let s = &self.inner;
        s.cache.get_or_encode(observation, |o| {
            let (w, h) = resized_size(o.width(), o.height(), s.input);
            let image = resample(o.image(), w, h, Filter::Bilinear);
            let side = s.input;
            let mut pixels = vec![0.0f32; 3 * side * side];
            for (x, y, p) in image.enumerate_pixels() {
                for c in 0..3 {
                    pixels[(c * side + y as usize) * side + x as usize] =
                        (f32::from(p.0[c]) - PIXEL_MEAN[c]) / PIXEL_STD[c];
                }
            }
            let input = Tensor::from_vec(pixels, (1, 3, side, side), &s.device)
                .map_err(|e| candle_error("cannot build the image tensor", e))?;
            match &s.encoder {
                Encoder::Vit(vit) => vit.forward(&input),
                Encoder::TinyVit(vit) => vit.forward(&input),
            }
            .map_err(|e| candle_error("the SAM image encoder failed", e))
        })
    }

    /// Every mask for `prompt` on `observation`, with its score, computed on the calling thread.
    ///
    /// # Errors
    /// As `SegmentPrompt::validate` for a prompt that does not fit the observation; [`Error::Model`] when
    /// candle fails.
    pub fn segment_blocking(
        &self,
        observation: &Observation,
        prompt: &SegmentPrompt,
    ) -> Result<Vec<ScoredMask>> {
        let (w, h) = (observation.width(), observation.height());
        prompt.validate(w, h)?;
        let s = &self.inner;
        let embedding = self.embedding(observation)?;
        let (rw, rh) = resized_size(w, h, s.input);
        let (sx, sy) = (rw as f32 / w as f32, rh as f32 / h as f32);
        let failed = |e| candle_error("the SAM prompt encoder or mask decoder failed", e);
        let points: Vec<(f32, f32, PointLabel)> = prompt
            .points()
            .iter()
            .map(|p| (p.point.x * sx, p.point.y * sy, p.label))
            .collect();
        let bbox = prompt
            .bbox()
            .map(|b| [b.x0() * sx, b.y0() * sy, b.x1() * sx, b.y1() * sy]);
        let multimask = points.len() == 1 && bbox.is_none();
        let sparse = s.sparse.embed(&points, bbox).map_err(failed)?;
        let (_, dense) = s.prompt.forward(None, None, None).map_err(failed)?;
        let pe = s.prompt.get_dense_pe().map_err(failed)?;
        let (masks, iou) = s
            .decoder
            .forward(&embedding, &pe, &sparse, &dense, multimask)
            .map_err(failed)?;
        s.decoder_runs.fetch_add(1, Ordering::Relaxed);
        let side = s.grid * 4;
        let masks = masks
            .squeeze(0)
            .and_then(|m| m.flatten_from(1))
            .and_then(|m| m.to_vec2::<f32>())
            .map_err(failed)?;
        let scores = iou
            .squeeze(0)
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(failed)?;
        if masks.len() != scores.len() || masks.iter().any(|m| m.len() != side * side) {
            return Err(Error::model(
                BACKEND,
                format!(
                    "the SAM decoder gave {} masks and {} scores, expected {side}x{side} masks",
                    masks.len(),
                    scores.len()
                ),
            ));
        }
        masks
            .iter()
            .zip(scores)
            .map(|(low, score)| {
                let mask = postprocess(low, side, s.input, (rw, rh), (w, h))?;
                ScoredMask::new(
                    mask,
                    if score.is_nan() {
                        0.0
                    } else {
                        score.clamp(0.0, 1.0)
                    },
                )
            })
            .collect()
    }
}

#[async_trait]
impl Segmenter for CandleSam {
    fn name(&self) -> String {
        format!("candle:{}", self.inner.name)
    }

    async fn segment(
        &self,
        observation: &Arc<Observation>,
        prompt: &SegmentPrompt,
    ) -> Result<Vec<ScoredMask>> {
        let this = self.clone();
        let observation = Arc::clone(observation);
        let prompt = prompt.clone();
        run_blocking(BACKEND, move || {
            this.segment_blocking(&observation, &prompt)
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_longer_side_goes_to_the_input_size() {
        assert_eq!(resized_size(640, 480, 1024), (1024, 768));
        assert_eq!(resized_size(480, 640, 1024), (768, 1024));
        assert_eq!(
            resized_size(45, 37, 256),
            (256, 210),
            "37 * 256 / 45 = 210.49, rounded"
        );
        assert_eq!(resized_size(1, 1000, 256), (1, 256));
    }

    #[test]
    fn interpolation_has_half_pixel_centres() {
        // 2 -> 4: outputs at source positions -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to the last).
        let out = interpolate(&[0.0, 4.0], (1, 2), (1, 4));
        assert_eq!(out, vec![0.0, 1.0, 3.0, 4.0]);
        let same = interpolate(&[1.0, 2.0, 3.0, 4.0], (2, 2), (2, 2));
        assert_eq!(same, vec![1.0, 2.0, 3.0, 4.0]);
    }

    #[test]
    fn postprocessing_crops_the_padding_and_maps_back_to_the_original_frame() {
        // A 64x32 image in a 256 input: resized to 256x128, the padded bottom half of the input is dropped.
        // Low-resolution logits (64x64) positive in the left quarter of the top half, and everywhere in
        // the (padded) bottom half.
        let side = 64;
        let low: Vec<f32> = (0..side * side)
            .map(|i| {
                let (y, x) = (i / side, i % side);
                if y >= 32 || x < 16 { 1.0 } else { -1.0 }
            })
            .collect();
        let mask = postprocess(&low, side, 256, (256, 128), (64, 32)).unwrap();
        assert_eq!((mask.width(), mask.height()), (64, 32));
        let at = |x: u32, y: u32| mask.bits()[(y * 64 + x) as usize];
        // The left quarter (x < 16 of 64) is in the mask, the rest is not: the padding never shows.
        for y in 0..32 {
            assert!(at(2, y) && at(14, y), "row {y}");
            assert!(!at(18, y) && !at(63, y), "row {y}");
        }
        assert!(
            !at(40, 31),
            "the bottom row is inside the image, not the padding"
        );
    }

    #[test]
    fn sparse_point_embeddings_match_candles_prompt_encoder() {
        let Some(path) = ambres_test_support::fixture("models/tiny-sam/tiny-sam-vit.safetensors")
        else {
            return;
        };
        let sam = SamBuilder::new(path).build().unwrap();
        let s = &sam.inner;
        let points = [
            (10.0f32, 200.5f32, PointLabel::Foreground),
            (99.0, 3.0, PointLabel::Background),
        ];
        let ours = s.sparse.embed(&points, None).unwrap();
        let coords = Tensor::new(&[[[10.0f32, 200.5], [99.0, 3.0]]], &s.device).unwrap();
        let labels = Tensor::new(&[[1.0f32, 0.0]], &s.device).unwrap();
        let (theirs, _) = s
            .prompt
            .forward(Some((&coords, &labels)), None, None)
            .unwrap();
        assert_eq!(
            ours.dims(),
            theirs.dims(),
            "two points and the padding point"
        );
        let diff = crate::test_util::largest_difference(&ours, &theirs);
        assert!(diff < 1e-5, "{diff}");
        // A box: its two corners, no padding point.
        let boxed = s
            .sparse
            .embed(&points[..1], Some([1.0, 2.0, 30.0, 40.0]))
            .unwrap();
        assert_eq!(boxed.dims(), &[1, 3, 32]);
    }
}
