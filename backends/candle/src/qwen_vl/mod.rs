//! Qwen3-VL from a Hugging Face safetensors folder (`Qwen3VLForConditionalGeneration`): [`QwenVlBuilder`] →
//! [`QwenVlModel`]; and [`vlm_family`], which reads a folder's `model_type` to pick the loader.
//!
//! The model is this crate's own (candle-transformers 0.11.1's `qwen3_vl` keeps one KV cache inside the
//! model, with no way to copy or reset it, evaluates a prompt without a causal mask and gives every position
//! one rotary index instead of Qwen3-VL's three).

mod config;
mod preprocess;
mod session;
mod text;
mod vision;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{Capabilities, ChatTemplate, LocalVlm, Message, PrefixItem, TokenModel};
use ambres_core::scene::Observation;
use ambres_core::segment::EmbeddingCache;
use candle_core::{Device, Tensor};
use tokenizers::Tokenizer;

use crate::folder::{
    FolderJson, FolderSettings, FolderTokenizer, Weights, folder_builder_setters, load_error,
};
use crate::image_session::ImageModel;
use crate::runtime::{Snapshots, candle_error};
use config::QwenVlConfig;
use preprocess::Preprocess;
pub use session::QwenVlSession;
use session::{QwenState, rotary_positions};
use text::TextModel;
use vision::{Encoded, VisionTower};

/// The `model_type`s of the vision-language folders this backend loads, with their loaders.
pub const SUPPORTED_VLM_FAMILIES: &[&str] = &["llava (LlavaBuilder)", "qwen3_vl (QwenVlBuilder)"];

/// A vision-language model family this backend loads from a Hugging Face folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VlmFamily {
    /// `model_type: llava` (LLaVA-1.5, llava-hf): [`crate::LlavaBuilder`].
    Llava,
    /// `model_type: qwen3_vl` (Qwen3-VL dense): [`QwenVlBuilder`].
    Qwen3Vl,
}

/// The family of the model folder `dir`, from `config.json`'s `model_type`.
///
/// # Errors
/// [`Error::ModelFile`] when `config.json` is missing or not JSON, or `model_type` is not a string;
/// [`Error::Unsupported`] for another `model_type` (the message names [`SUPPORTED_VLM_FAMILIES`]).
pub fn vlm_family(dir: &Path) -> Result<VlmFamily, Error> {
    let config = FolderJson::required(dir, "config.json", "model")?;
    match config.keys().str_or("model_type", "")? {
        "llava" => Ok(VlmFamily::Llava),
        "qwen3_vl" => Ok(VlmFamily::Qwen3Vl),
        other => Err(Error::unsupported(format!(
            "model_type `{other}` ({}): the candle backend loads vision-language folders of the families {}",
            config.path.display(),
            SUPPORTED_VLM_FAMILIES.join(", ")
        ))),
    }
}

/// Default number of images whose encodings a [`QwenVlModel`] keeps.
pub const DEFAULT_QWEN_IMAGE_CACHE: usize = 4;

/// Loads a Qwen3-VL checkpoint in the Hugging Face layout (`Qwen3VLForConditionalGeneration`).
///
/// ```no_run
/// use ambres_candle::QwenVlBuilder;
///
/// let model = QwenVlBuilder::new("Qwen3-VL-2B-Instruct").with_context_size(4096).build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct QwenVlBuilder {
    settings: FolderSettings,
}

impl QwenVlBuilder {
    /// A builder for the model folder `dir`.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        QwenVlBuilder {
            settings: FolderSettings::new(dir.into(), DEFAULT_QWEN_IMAGE_CACHE),
        }
    }

    folder_builder_setters!(
        positions: "each image taking one per merged patch",
        cached: "encodings",
        default_cache: "DEFAULT_QWEN_IMAGE_CACHE"
    );

    /// Reads the folder, checks every tensor the config implies (name and shape) and loads the weights
    /// (memory-mapped; F32 on the CPU).
    ///
    /// # Errors
    /// [`Error::ModelFile`] for a missing folder or file (`config.json`, `preprocessor_config.json`,
    /// `tokenizer.json`, the safetensors), a file that is not JSON or not safetensors, a config value of the
    /// wrong type or out of range, a missing tensor or one of the wrong shape, a vision token outside the
    /// tokenizer, a processor whose patch settings are not the tower's; [`Error::Unsupported`] for another
    /// `model_type` or settings this loader does not run (scaled rotary positions, attention biases, another
    /// activation); [`Error::Config`] for bad builder settings or a template that does not render;
    /// [`Error::Vocabulary`] for a tokenizer without an end-of-sequence token.
    pub fn build(self) -> Result<QwenVlModel, Error> {
        let settings = self.settings;
        settings.check()?;
        let dir = &settings.dir;
        let config = QwenVlConfig::read(dir)?;
        let preprocess = Preprocess::read(dir, &config.vision)?;
        let text = FolderTokenizer::read(&settings, &config.eos, "QwenVlBuilder")?;
        let pad_text = text.token_text(config.image_token, "image_token_id")?;
        let marker = format!(
            "{}{pad_text}{}",
            text.token_text(config.vision_start, "vision_start_token_id")?,
            text.token_text(config.vision_end, "vision_end_token_id")?
        );

        let weights = Weights::map(dir)?;
        weights.check_shapes(config.expected_tensors())?;
        let (vb, origin) = weights.into_var_builder(&settings.device);
        let text_model = TextModel::load(&config.text, vb.clone()).map_err(load_error(&origin))?;
        let vision = VisionTower::load(&config.vision, vb.pp("model.visual"))
            .map_err(load_error(&origin))?;
        let context_size = settings.context_size(config.text.max_positions);
        Ok(QwenVlModel {
            inner: Arc::new(QwenVlShared {
                // The family in the name: core's PointingFormat::for_model picks Qwen3-VL's pointing from it.
                name: settings.model_name("qwen3-vl:", "model"),
                config,
                preprocess,
                text: text_model,
                vision,
                vocabulary: Arc::new(text.vocabulary),
                template: text.template,
                marker,
                pad_text,
                tokenizer: text.tokenizer,
                encodings: EmbeddingCache::new(settings.image_cache),
                snapshots: Snapshots::new(settings.reuse_kv_cache),
                context_size,
                batch_size: settings.batch_size,
                device: settings.device,
                dir: settings.dir,
            }),
        })
    }
}

/// What every clone and session of a model shares.
pub(crate) struct QwenVlShared {
    pub(crate) name: String,
    pub(crate) dir: PathBuf,
    pub(crate) config: QwenVlConfig,
    pub(crate) preprocess: Preprocess,
    pub(crate) text: TextModel,
    pub(crate) vision: VisionTower,
    pub(crate) tokenizer: Tokenizer,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) template: ChatTemplate,
    /// How an image is written in the rendered prompt: `<|vision_start|><|image_pad|><|vision_end|>`.
    pub(crate) marker: String,
    /// The image-pad token's text.
    pub(crate) pad_text: String,
    /// Image encodings by `Observation::id`.
    pub(crate) encodings: EmbeddingCache<Encoded>,
    /// Sequences evaluated by earlier sessions, most recent first.
    pub(crate) snapshots: Snapshots<QwenState>,
    pub(crate) context_size: usize,
    pub(crate) batch_size: usize,
    pub(crate) device: Device,
}

impl QwenVlShared {
    pub(crate) fn render(&self, messages: &[Message]) -> Result<String, Error> {
        self.template.render(messages, Some(&self.marker))
    }

    pub(crate) fn image_encoding(&self, observation: &Observation) -> Result<Arc<Encoded>, Error> {
        self.encodings.get_or_encode(observation, |o| {
            let patches = self.preprocess.patches(o.image())?;
            let rows = patches.values.len() / self.config.vision.patch_values();
            Tensor::from_vec(
                patches.values,
                (rows, self.config.vision.patch_values()),
                &self.device,
            )
            .and_then(|p| self.vision.encode(&p, patches.grid))
            .map_err(|e| candle_error("the vision tower failed", e))
        })
    }
}

/// A Qwen3-VL checkpoint (Hugging Face layout) loaded with candle: a [`TokenModel`] for core's
/// guided-decoding loop.
///
/// # The folder
/// | file | what |
/// |---|---|
/// | `config.json` | `model_type: qwen3_vl`; `text_config` (Qwen3 layers, `rope_scaling.mrope_section`, interleaved), `vision_config` (`depth`, `patch_size`, `temporal_patch_size`, `spatial_merge_size`, `num_position_embeddings`, `deepstack_visual_indexes`), `image_token_id`, `vision_start_token_id`, `vision_end_token_id`; absent keys take Hugging Face's defaults |
/// | `model.safetensors` or `model.safetensors.index.json` + shards | `model.visual.*`, `model.language_model.*`, `lm_head.weight` (unless tied) |
/// | `tokenizer.json`, `tokenizer_config.json` (`chat_template`, `eos_token`) | the tokenizer and template |
/// | `preprocessor_config.json` | `Qwen2VLImageProcessor`: `size.{shortest,longest}_edge` or `min_pixels`/`max_pixels`, `patch_size`, `temporal_patch_size`, `merge_size`, `resample`, `rescale_factor`, `image_mean`, `image_std`, `do_*` |
/// | `generation_config.json` (optional) | more `eos_token_id`s |
///
/// # A prompt
/// Messages are rendered with the chat template, each image written as
/// `<|vision_start|><|image_pad|><|vision_end|>`, and tokenized. The image is resized by `smart_resize`
/// (sides multiples of `patch_size * merge_size`, pixels within the limits), cut into patches (the frame
/// repeated to fill a temporal patch) and encoded; its merged features (one per `merge × merge` patches) take
/// the place of the `<|image_pad|>` token, the DeepStack features are added to those positions after the first
/// language-model layers, and the positions carry Qwen3-VL's 3-D rotary indices. Encodings are cached by
/// `Observation::id` ([`QwenVlModel::image_encodings`] counts the tower's runs).
///
/// # The KV cache across turns
/// As [`crate::CandleModel`]: the model keeps the last few evaluated sequences (tokens and image ids), and a
/// session continues from the longest one that is a prefix of its prompt (core's `PrefixReuse`).
///
/// Cloning is cheap (an `Arc`).
#[derive(Clone)]
pub struct QwenVlModel {
    inner: Arc<QwenVlShared>,
}

impl fmt::Debug for QwenVlModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("QwenVlModel")
            .field("name", &self.inner.name)
            .field("dir", &self.inner.dir)
            .field("context_size", &self.inner.context_size)
            .finish_non_exhaustive()
    }
}

impl QwenVlModel {
    /// A builder for the model folder `dir`.
    pub fn builder(dir: impl Into<PathBuf>) -> QwenVlBuilder {
        QwenVlBuilder::new(dir)
    }

    /// This model inside core's guided-decoding loop.
    pub fn into_vlm(self) -> LocalVlm<QwenVlModel> {
        LocalVlm::new(Arc::new(self))
    }

    /// The model folder.
    pub fn dir(&self) -> &Path {
        &self.inner.dir
    }

    /// The context size in positions.
    pub fn context_size(&self) -> usize {
        self.inner.context_size
    }

    /// The prompt text `messages` render to (images as `<|vision_start|><|image_pad|><|vision_end|>`),
    /// ending with the opening of the assistant's turn.
    ///
    /// # Errors
    /// As `ChatTemplate::render`.
    pub fn render_prompt(&self, messages: &[Message]) -> Result<String, Error> {
        self.inner.render(messages)
    }

    /// The pixel values `[patches, 3 * temporal_patch_size * patch_size²]` (row-major) the vision tower gets
    /// for `image`, and the grid `[temporal, height, width]` in patches.
    ///
    /// # Errors
    /// [`Error::Image`] for an empty image; [`Error::InvalidGeometry`] for an aspect ratio above 200.
    pub fn pixel_values(&self, image: &image::RgbImage) -> Result<(Vec<f32>, [usize; 3]), Error> {
        let patches = self.inner.preprocess.patches(image)?;
        Ok((patches.values, patches.grid))
    }

    /// The prompt's items as the language model sees them: tokens, and each image (at its `<|image_pad|>`)
    /// with the positions it takes (merged patches). Encodes the images (cached).
    ///
    /// # Errors
    /// As `TokenModel::start` before evaluation.
    pub fn prompt_items(&self, messages: &[Message]) -> Result<Vec<PrefixItem>, Error> {
        Ok(self.inner.prompt(messages)?.0)
    }

    /// The 3-D rotary positions (temporal, height, width) of the prompt's positions.
    ///
    /// # Errors
    /// As [`QwenVlModel::prompt_items`].
    pub fn rotary_positions(&self, messages: &[Message]) -> Result<Vec<[u32; 3]>, Error> {
        let (items, images) = self.inner.prompt(messages)?;
        Ok(rotary_positions(&items, &images, 0).0)
    }

    /// The merged features of `observation`'s image, one row of the language model's width per position it
    /// takes, row-major (cached by `Observation::id`).
    ///
    /// # Errors
    /// [`Error::Model`] when the vision tower fails; as [`QwenVlModel::pixel_values`].
    pub fn image_features(&self, observation: &Observation) -> Result<Vec<f32>, Error> {
        self.inner
            .image_encoding(observation)?
            .features
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| candle_error("cannot read the image features", e))
    }

    /// How many times the vision tower has run (image-encoding cache misses).
    pub fn image_encodings(&self) -> u64 {
        self.inner.encodings.misses()
    }

    /// Forgets the kept sequences (not the image encodings).
    pub fn clear_cache(&self) {
        self.inner.snapshots.clear();
    }
}

impl TokenModel for QwenVlModel {
    type Session = QwenVlSession;

    fn name(&self) -> String {
        self.inner.name.clone()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities::default()
            .with_images(true)
            .with_logprobs(true)
            .with_deterministic(true)
    }

    fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.inner.vocabulary
    }

    fn start(&self, messages: &[Message]) -> Result<QwenVlSession, Error> {
        QwenVlSession::start(Arc::clone(&self.inner), messages)
    }
}
