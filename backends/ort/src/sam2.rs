//! SAM2 through its common two-graph ONNX export: an image encoder run once per image (cached by
//! [`Observation::id`]) and a prompt decoder run once per object.
//!
//! # The graphs
//! | graph | inputs | outputs |
//! |---|---|---|
//! | encoder | `image` f32 `[1, 3, S, S]` (S = 1024) | `image_embed` `[1, C, S/16, S/16]`, `high_res_feats_0` `[1, C0, S/4, S/4]`, `high_res_feats_1` `[1, C1, S/8, S/8]` |
//! | decoder | the three encoder outputs, `point_coords` f32 `[1, N, 2]`, `point_labels` f32 `[1, N]`, `mask_input` f32 `[1, 1, S/4, S/4]`, `has_mask_input` f32 `[1]`, optionally `orig_im_size` `[2]` (i64, i32 or f32: height, width) | `masks` f32 `[1, M, h, w]`, `iou_predictions` f32 `[1, M]` |
//!
//! Accepted aliases: `input_image` / `pixel_values` for `image`; `image_embeddings` for `image_embed`;
//! `high_res_feat_0/1` for `high_res_feats_0/1`; `labels` is *not* an alias (a graph without
//! `point_labels` is refused). Shapes are checked when the segmenter is built; a fixed encoder side other than
//! 1024 is used as given. Decoders without `orig_im_size` give low-resolution masks (`h × w` = `S/4 × S/4`),
//! which are upsampled here; with it they give masks at the original size.
//!
//! # Pre- and post-processing (as SAM2's `SAM2Transforms`)
//! - The image is resized to `S × S` (no aspect-ratio padding), bilinear with half-pixel centres and no
//!   antialiasing (as OpenCV's `INTER_LINEAR` and SAM2's resize of an upscaled image), scaled to 0–1 and
//!   normalised with the ImageNet mean and std.
//! - Point `(x, y)` in original pixels becomes `(x · S / width, y · S / height)`; foreground label 1,
//!   background 0; a box is two points labelled 2 and 3 (top-left, bottom-right) placed before the points. No
//!   padding point is added.
//! - `mask_input` is zeros and `has_mask_input` is 0 (no mask prompt).
//! - Low-resolution masks are upsampled to the original size (bilinear, half-pixel, as
//!   `F.interpolate(..., align_corners=False)`) and thresholded at 0. Every mask comes back with its
//!   predicted IoU as its score; the best of them (SAM2's multimask output: best of three) is the caller's
//!   pick, e.g. `SegmenterExt::segment_best`.

use std::borrow::Cow;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use ambres_core::scene::{Mask, Observation};
use ambres_core::segment::{EmbeddingCache, PointLabel, ScoredMask, SegmentPrompt};
use ambres_core::{Error, Result};
use ort::session::{Session, SessionInputValue};
use ort::value::{Tensor, TensorElementType, TensorRef};

use crate::graph::{Graph, shape_text};
use crate::imageops::{normalize_imagenet, planar_unit, resize_bilinear};
use crate::runtime::{BACKEND, SessionSettings, ort_error};
use crate::segmenter::{BlockingSegmenter, OrtSegmenter};

/// Encoder input side when the graph leaves it dynamic.
pub const SAM2_IMAGE_SIZE: usize = 1024;
/// Default number of image embeddings kept (one per observation).
pub const DEFAULT_EMBEDDING_CACHE: usize = 4;

const IMAGE: &[&str] = &["image", "input_image", "pixel_values"];
const EMBED: &[&str] = &["image_embed", "image_embeddings"];
const FEATS_0: &[&str] = &["high_res_feats_0", "high_res_feat_0"];
const FEATS_1: &[&str] = &["high_res_feats_1", "high_res_feat_1"];
const POINT_COORDS: &[&str] = &["point_coords"];
const POINT_LABELS: &[&str] = &["point_labels"];
const MASK_INPUT: &[&str] = &["mask_input"];
const HAS_MASK_INPUT: &[&str] = &["has_mask_input"];
const ORIG_SIZE: &[&str] = &["orig_im_size"];
const MASKS: &[&str] = &["masks"];
const IOU: &[&str] = &["iou_predictions"];

/// Builds a [`Sam2Segmenter`] from an encoder and a decoder graph.
///
/// ```no_run
/// use ambres_ort::{Sam2Builder, SessionSettings};
///
/// let sam2 = Sam2Builder::new("sam2_encoder.onnx", "sam2_decoder.onnx")
///     .with_settings(SessionSettings::new().with_threads(2))
///     .build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct Sam2Builder {
    encoder: PathBuf,
    decoder: PathBuf,
    settings: SessionSettings,
    cache: usize,
}

impl Sam2Builder {
    /// A builder for these two graphs, with default session settings and a cache of
    /// [`DEFAULT_EMBEDDING_CACHE`] embeddings.
    pub fn new(encoder: impl Into<PathBuf>, decoder: impl Into<PathBuf>) -> Self {
        Sam2Builder {
            encoder: encoder.into(),
            decoder: decoder.into(),
            settings: SessionSettings::new(),
            cache: DEFAULT_EMBEDDING_CACHE,
        }
    }

    /// Session settings (library, threads, optimisation) for both graphs.
    pub fn with_settings(mut self, settings: SessionSettings) -> Self {
        self.settings = settings;
        self
    }

    /// How many image embeddings to keep (0: encode on every call). Memory: one embedding of the real SAM2
    /// (hiera) export is about 12 MB.
    pub fn with_embedding_cache(mut self, capacity: usize) -> Self {
        self.cache = capacity;
        self
    }

    /// Loads both graphs (sessions are created once here) and checks their signatures.
    ///
    /// Errors: [`Error::ModelFile`] for a missing file, a graph ONNX Runtime cannot load, a missing input or
    /// output, or a wrong element type or shape (the message names it and lists what the graph has), and
    /// when no ONNX Runtime library is found.
    pub fn build(self) -> Result<Sam2Segmenter> {
        let encoder = self.settings.open(&self.encoder)?;
        let decoder = self.settings.open(&self.decoder)?;
        let layout = Layout::check(&self.encoder, &encoder, &self.decoder, &decoder)?;
        Ok(OrtSegmenter::new(Sam2 {
            name: format!(
                "sam2:{}",
                self.encoder
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            ),
            encoder: Mutex::new(encoder),
            decoder: Mutex::new(decoder),
            layout,
            cache: EmbeddingCache::new(self.cache),
            encoder_runs: AtomicU64::new(0),
            decoder_runs: AtomicU64::new(0),
        }))
    }
}

/// Names and shapes found in the two graphs.
#[derive(Debug)]
struct Layout {
    side: usize,
    image: String,
    /// Encoder output name, decoder input name, per embedding tensor (embed, feats 0, feats 1).
    embeds: [(String, String); 3],
    point_coords: String,
    point_labels: String,
    mask_input: String,
    mask_shape: [usize; 4],
    has_mask_input: String,
    orig_size: Option<(String, TensorElementType)>,
    masks: String,
    iou: String,
}

impl Layout {
    fn check(enc_path: &Path, enc: &Session, dec_path: &Path, dec: &Session) -> Result<Layout> {
        let f32t = TensorElementType::Float32;
        let e = Graph::new(enc_path, enc);
        let image = e.input(IMAGE)?;
        e.expect(&image, f32t, &[1, 3, -1, -1])?;
        let side = match (image.dim(2), image.dim(3)) {
            (Some(h), Some(w)) if h == w && h > 0 => h as usize,
            (None, None) => SAM2_IMAGE_SIZE,
            _ => {
                return Err(e.error(format!(
                    "`{}` has shape {}, expected a square image [1, 3, S, S]",
                    image.name,
                    shape_text(&image.shape)
                )));
            }
        };
        if !side.is_multiple_of(16) {
            return Err(e.error(format!("image side {side} is not a multiple of 16")));
        }
        let s = side as i64;
        let enc_outs = [
            (e.output(EMBED)?, EMBED, s / 16),
            (e.output(FEATS_0)?, FEATS_0, s / 4),
            (e.output(FEATS_1)?, FEATS_1, s / 8),
        ];
        let d = Graph::new(dec_path, dec);
        let mut embeds: Vec<(String, String)> = Vec::new();
        for (out, names, grid) in &enc_outs {
            e.expect(out, f32t, &[1, -1, *grid, *grid])?;
            let input = d.input(names)?;
            d.expect(&input, f32t, &out.shape)?;
            embeds.push((out.name.clone(), input.name.clone()));
        }
        let coords = d.input(POINT_COORDS)?;
        d.expect(&coords, f32t, &[1, -1, 2])?;
        let labels = d.input(POINT_LABELS)?;
        d.expect(&labels, f32t, &[1, -1])?;
        let mask_input = d.input(MASK_INPUT)?;
        d.expect(&mask_input, f32t, &[1, 1, s / 4, s / 4])?;
        let has_mask = d.input(HAS_MASK_INPUT)?;
        d.expect(&has_mask, f32t, &[1])?;
        let orig_size = match d.optional_input(ORIG_SIZE)? {
            None => None,
            Some(spec) => {
                let ty = spec.ty;
                if !matches!(
                    ty,
                    TensorElementType::Int64
                        | TensorElementType::Int32
                        | TensorElementType::Float32
                ) {
                    return Err(d.error(format!(
                        "`{}` has element type {ty}, expected int64, int32 or float32",
                        spec.name
                    )));
                }
                d.expect(&spec, ty, &[2])?;
                Some((spec.name, ty))
            }
        };
        let masks = d.output(MASKS)?;
        d.expect(&masks, f32t, &[1, -1, -1, -1])?;
        let iou = d.output(IOU)?;
        d.expect(&iou, f32t, &[1, -1])?;
        let [embed, feats0, feats1]: [(String, String); 3] =
            embeds.try_into().expect("three embedding tensors");
        Ok(Layout {
            side,
            image: image.name,
            embeds: [embed, feats0, feats1],
            point_coords: coords.name,
            point_labels: labels.name,
            mask_input: mask_input.name,
            mask_shape: [1, 1, side / 4, side / 4],
            has_mask_input: has_mask.name,
            orig_size,
            masks: masks.name,
            iou: iou.name,
        })
    }
}

/// One image's encoding: the three encoder outputs (shape, values).
struct Embedding {
    tensors: Vec<(Vec<i64>, Vec<f32>)>,
}

/// How many times each graph has run (for checking the embedding cache).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[non_exhaustive]
pub struct Sam2Runs {
    /// Image encoder runs.
    pub encoder: u64,
    /// Prompt decoder runs.
    pub decoder: u64,
}

/// SAM2 over ONNX Runtime, behind the crate's async face ([`OrtSegmenter`]): a `Segmenter` giving every mask
/// of the decoder with its predicted IoU. [`Sam2Builder::build`] makes one.
pub type Sam2Segmenter = OrtSegmenter<Sam2>;

/// SAM2 over ONNX Runtime, synchronous: [`Sam2Segmenter`] runs it on a blocking thread.
///
/// Sessions are created once and shared; calls are serialised per graph (ONNX Runtime parallelises inside a
/// run). An image is encoded once per [`Observation::id`] while it stays in the embedding cache; every
/// further object on it runs the decoder alone.
pub struct Sam2 {
    name: String,
    encoder: Mutex<Session>,
    decoder: Mutex<Session>,
    layout: Layout,
    cache: EmbeddingCache<Embedding>,
    encoder_runs: AtomicU64,
    decoder_runs: AtomicU64,
}

impl fmt::Debug for Sam2 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Sam2Segmenter")
            .field("name", &self.name)
            .field("side", &self.layout.side)
            .field("runs", &self.runs())
            .finish_non_exhaustive()
    }
}

fn run_error(graph: &str) -> impl Fn(ort::Error) -> Error + '_ {
    move |e| ort_error(format!("the SAM2 {graph} failed: {e}"), e)
}

impl BlockingSegmenter for Sam2 {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn segment_blocking(
        &self,
        observation: &Observation,
        prompt: &SegmentPrompt,
    ) -> Result<Vec<ScoredMask>> {
        prompt.validate(observation.width(), observation.height())?;
        let embedding = self.cache.get_or_encode(observation, |o| self.encode(o))?;
        self.decode(observation, &embedding, prompt)
    }
}

impl Sam2 {
    /// How many times the encoder and the decoder have run.
    pub fn runs(&self) -> Sam2Runs {
        Sam2Runs {
            encoder: self.encoder_runs.load(Ordering::Relaxed),
            decoder: self.decoder_runs.load(Ordering::Relaxed),
        }
    }

    /// The encoder's input side `S` (1024 for the usual export).
    pub fn image_size(&self) -> usize {
        self.layout.side
    }

    fn encode(&self, observation: &Observation) -> Result<Embedding> {
        let side = self.layout.side;
        let image = observation.image();
        let (w, h) = (image.width() as usize, image.height() as usize);
        let mut pixels = resize_bilinear(&planar_unit(image), 3, (h, w), (side, side));
        normalize_imagenet(&mut pixels);
        let input = Tensor::from_array(([1usize, 3, side, side], pixels))
            .map_err(|e| ort_error(format!("cannot build the image tensor: {e}"), e))?;
        let mut session = self.encoder.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![self.layout.image.as_str() => input])
            .map_err(run_error("encoder"))?;
        self.encoder_runs.fetch_add(1, Ordering::Relaxed);
        let mut tensors = Vec::with_capacity(3);
        for (name, _) in &self.layout.embeds {
            let value = outputs.get(name).ok_or_else(|| {
                Error::model(BACKEND, format!("the SAM2 encoder gave no `{name}`"))
            })?;
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| ort_error(format!("SAM2 encoder output `{name}`: {e}"), e))?;
            tensors.push((shape.to_vec(), data.to_vec()));
        }
        Ok(Embedding { tensors })
    }

    fn decode(
        &self,
        observation: &Observation,
        embedding: &Embedding,
        prompt: &SegmentPrompt,
    ) -> Result<Vec<ScoredMask>> {
        let layout = &self.layout;
        let (w, h) = (observation.width() as usize, observation.height() as usize);
        let (sx, sy) = (layout.side as f32 / w as f32, layout.side as f32 / h as f32);
        let mut coords = Vec::new();
        let mut labels = Vec::new();
        if let Some(b) = prompt.bbox() {
            coords.extend([b.x0() * sx, b.y0() * sy, b.x1() * sx, b.y1() * sy]);
            labels.extend([2.0f32, 3.0]);
        }
        for p in prompt.points() {
            coords.extend([p.point.x * sx, p.point.y * sy]);
            labels.push(match p.label {
                PointLabel::Foreground => 1.0,
                PointLabel::Background => 0.0,
            });
        }
        let n = labels.len();
        let bad = |e: ort::Error| ort_error(format!("cannot build a SAM2 decoder input: {e}"), e);
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> = Vec::with_capacity(8);
        for ((_, input), (shape, data)) in layout.embeds.iter().zip(&embedding.tensors) {
            let view =
                TensorRef::from_array_view((shape.as_slice(), data.as_slice())).map_err(bad)?;
            inputs.push((Cow::from(input.as_str()), view.into()));
        }
        inputs.push((
            Cow::from(layout.point_coords.as_str()),
            Tensor::from_array(([1usize, n, 2], coords))
                .map_err(bad)?
                .into(),
        ));
        inputs.push((
            Cow::from(layout.point_labels.as_str()),
            Tensor::from_array(([1usize, n], labels))
                .map_err(bad)?
                .into(),
        ));
        let mask_len = layout.mask_shape.iter().product();
        inputs.push((
            Cow::from(layout.mask_input.as_str()),
            Tensor::from_array((layout.mask_shape, vec![0.0f32; mask_len]))
                .map_err(bad)?
                .into(),
        ));
        inputs.push((
            Cow::from(layout.has_mask_input.as_str()),
            Tensor::from_array(([1usize], vec![0.0f32]))
                .map_err(bad)?
                .into(),
        ));
        if let Some((name, ty)) = &layout.orig_size {
            let value: SessionInputValue<'_> = match ty {
                TensorElementType::Int64 => {
                    Tensor::from_array(([2usize], vec![h as i64, w as i64]))
                        .map_err(bad)?
                        .into()
                }
                TensorElementType::Int32 => {
                    Tensor::from_array(([2usize], vec![h as i32, w as i32]))
                        .map_err(bad)?
                        .into()
                }
                _ => Tensor::from_array(([2usize], vec![h as f32, w as f32]))
                    .map_err(bad)?
                    .into(),
            };
            inputs.push((Cow::from(name.as_str()), value));
        }
        let mut session = self.decoder.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session.run(inputs).map_err(run_error("decoder"))?;
        self.decoder_runs.fetch_add(1, Ordering::Relaxed);
        let extract = |name: &str| {
            outputs
                .get(name)
                .ok_or_else(|| Error::model(BACKEND, format!("the SAM2 decoder gave no `{name}`")))?
                .try_extract_tensor::<f32>()
                .map_err(|e| ort_error(format!("SAM2 decoder output `{name}`: {e}"), e))
        };
        let (mshape, logits) = extract(&layout.masks)?;
        let (_, scores) = extract(&layout.iou)?;
        let (m, mh, mw) = match **mshape {
            [1, m, mh, mw] if m >= 0 && mh > 0 && mw > 0 => (m as usize, mh as usize, mw as usize),
            _ => {
                return Err(Error::model(
                    BACKEND,
                    format!(
                        "SAM2 masks have shape {}, expected [1, M, h, w]",
                        shape_text(mshape)
                    ),
                ));
            }
        };
        if scores.len() != m {
            return Err(Error::model(
                BACKEND,
                format!("SAM2 gave {m} masks but {} IoU predictions", scores.len()),
            ));
        }
        let full = if (mh, mw) == (h, w) {
            Cow::Borrowed(logits)
        } else {
            Cow::Owned(resize_bilinear(logits, m, (mh, mw), (h, w)))
        };
        full.chunks(h * w)
            .zip(scores)
            .map(|(plane, &score)| {
                let mask = Mask::new(w as u32, h as u32, plane.iter().map(|v| *v > 0.0).collect())?;
                ScoredMask::new(mask, score)
            })
            .collect()
    }
}
