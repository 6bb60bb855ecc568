//! LLaVA-1.5 from a Hugging Face (llava-hf) safetensors folder: [`LlavaBuilder`] → [`LlavaModel`].

mod config;
mod preprocess;
mod session;
mod vision;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{Capabilities, ChatTemplate, LocalVlm, Message, TokenModel};
use ambres_core::scene::Observation;
use ambres_core::segment::EmbeddingCache;
use candle_core::{Device, Tensor};
use candle_transformers::models::llama::{Cache, Llama};
use tokenizers::Tokenizer;

use crate::folder::{FolderSettings, FolderTokenizer, Weights, folder_builder_setters, load_error};
use crate::runtime::{Snapshots, candle_error};
use config::{LlavaConfig, Naming};
use preprocess::Preprocess;
pub use session::LlavaSession;
use vision::VisionTower;

/// Default number of images whose features a [`LlavaModel`] keeps.
pub const DEFAULT_IMAGE_CACHE: usize = 4;

/// Loads a LLaVA-1.5 checkpoint in the llava-hf layout (`LlavaForConditionalGeneration`).
///
/// ```no_run
/// use ambres_candle::LlavaBuilder;
///
/// let model = LlavaBuilder::new("llava-1.5-7b-hf").with_context_size(2048).build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct LlavaBuilder {
    settings: FolderSettings,
}

impl LlavaBuilder {
    /// A builder for the model folder `dir`.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        LlavaBuilder {
            settings: FolderSettings::new(dir.into(), DEFAULT_IMAGE_CACHE),
        }
    }

    folder_builder_setters!(
        positions: "each image taking its features' rows",
        cached: "features",
        default_cache: "DEFAULT_IMAGE_CACHE"
    );

    /// Reads the folder, checks every tensor the config implies (name and shape) and loads the weights
    /// (memory-mapped; F32 on the CPU).
    ///
    /// # Errors
    /// [`Error::ModelFile`] for a missing folder or file (`config.json`, `preprocessor_config.json`,
    /// `tokenizer.json`, the safetensors), a file that is not JSON or not safetensors, a config value of the
    /// wrong type, a missing tensor or one of the wrong shape, an image token outside the tokenizer, a
    /// preprocessing that does not give the tower's image size; [`Error::Unsupported`] for settings this
    /// loader does not run (a non-llama language model, rope scaling, another projector or activation);
    /// [`Error::Config`] for bad builder settings or a template that does not render;
    /// [`Error::Vocabulary`] for a tokenizer without an end-of-sequence token.
    pub fn build(self) -> Result<LlavaModel, Error> {
        let settings = self.settings;
        settings.check()?;
        let dir = &settings.dir;
        let config = LlavaConfig::read(dir)?;
        let preprocess = Preprocess::read(dir, config.vision.image_size)?;
        let text = FolderTokenizer::read(&settings, &config.eos, "LlavaBuilder")?;
        let marker = text.token_text(config.image_token, "image token")?;

        let weights = Weights::map(dir)?;
        let naming = config.check_tensors(&weights)?;
        let (vb, origin) = weights.into_var_builder(&settings.device);
        let vb = match naming {
            Naming::Classic => vb,
            Naming::Nested => vb.rename_f(move |name| Naming::Nested.stored(name)),
        };
        let llama =
            Llama::load(vb.pp("language_model"), &config.text).map_err(load_error(&origin))?;
        let vision = VisionTower::load(&vb, &config).map_err(load_error(&origin))?;
        let context_size = settings.context_size(config.text.max_position_embeddings);
        Ok(LlavaModel {
            inner: Arc::new(LlavaShared {
                name: settings.model_name("", "llava"),
                config,
                preprocess,
                llama,
                vision,
                vocabulary: Arc::new(text.vocabulary),
                template: text.template,
                marker,
                bos: text.bos,
                tokenizer: text.tokenizer,
                features: EmbeddingCache::new(settings.image_cache),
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
pub(crate) struct LlavaShared {
    pub(crate) name: String,
    pub(crate) dir: PathBuf,
    pub(crate) config: LlavaConfig,
    pub(crate) preprocess: Preprocess,
    pub(crate) llama: Llama,
    pub(crate) vision: VisionTower,
    pub(crate) tokenizer: Tokenizer,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) template: ChatTemplate,
    /// The image token's text: how an image is written in the rendered prompt.
    pub(crate) marker: String,
    /// The BOS id (`bos_token` of tokenizer_config.json), to drop a doubled one.
    pub(crate) bos: Option<u32>,
    /// Projected image features `[N, hidden]` by `Observation::id`.
    pub(crate) features: EmbeddingCache<Tensor>,
    /// Sequences evaluated by earlier sessions, holding the language model's cache (none kept without
    /// KV-cache reuse).
    pub(crate) snapshots: Snapshots<Cache>,
    pub(crate) context_size: usize,
    pub(crate) batch_size: usize,
    pub(crate) device: Device,
}

/// A LLaVA-1.5 checkpoint (llava-hf layout) loaded with candle: a [`TokenModel`] for core's guided-decoding
/// loop.
///
/// # The folder
/// | file | what |
/// |---|---|
/// | `config.json` | `model_type: llava`; `text_config` (llama), `vision_config` (CLIP), `image_token_index`, `vision_feature_layer`, `vision_feature_select_strategy`, `projector_hidden_act: gelu`; absent keys take Hugging Face's defaults |
/// | `model.safetensors` or `model.safetensors.index.json` + shards | `language_model.*`, `vision_tower.vision_model.*`, `multi_modal_projector.linear_{1,2}.*` (or the later naming under `model.`) |
/// | `tokenizer.json`, `tokenizer_config.json` (`chat_template`, `eos_token`, `bos_token`) | the tokenizer and template |
/// | `preprocessor_config.json` | `CLIPImageProcessor`: `size`, `resample`, `crop_size`, `rescale_factor`, `image_mean`, `image_std`, `do_*` |
/// | `generation_config.json` (optional) | more `eos_token_id`s |
///
/// # A prompt
/// Messages are rendered with the chat template, each image written as the image token's text (`<image>`),
/// and tokenized. Each image token is replaced by the image's features: the image preprocessed as
/// `CLIPImageProcessor` does (PIL-exact resampling, centre crop, rescale, normalize), the CLIP tower's
/// `vision_feature_layer` output without the class token (`default` strategy), through the projector — one
/// row per patch. Features are cached by `Observation::id` ([`LlavaModel::image_encodings`] counts the
/// encoder runs).
///
/// # The KV cache across turns
/// As [`crate::CandleModel`]: the model keeps the last few evaluated sequences (tokens and image ids), and a
/// session continues from the longest one that is a prefix of its prompt (core's `PrefixReuse`).
///
/// Cloning is cheap (an `Arc`).
#[derive(Clone)]
pub struct LlavaModel {
    inner: Arc<LlavaShared>,
}

impl fmt::Debug for LlavaModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LlavaModel")
            .field("name", &self.inner.name)
            .field("dir", &self.inner.dir)
            .field("context_size", &self.inner.context_size)
            .finish_non_exhaustive()
    }
}

impl LlavaModel {
    /// A builder for the model folder `dir`.
    pub fn builder(dir: impl Into<PathBuf>) -> LlavaBuilder {
        LlavaBuilder::new(dir)
    }

    /// This model inside core's guided-decoding loop.
    pub fn into_vlm(self) -> LocalVlm<LlavaModel> {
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

    /// Positions one image takes in a prompt (the tower's patches, plus the class token with the `full`
    /// strategy).
    pub fn image_positions(&self) -> usize {
        self.inner.config.image_positions()
    }

    /// The prompt text `messages` render to (images as the image token's text), ending with the opening of
    /// the assistant's turn.
    ///
    /// # Errors
    /// As `ChatTemplate::render`.
    pub fn render_prompt(&self, messages: &[Message]) -> Result<String, Error> {
        self.inner.render(messages)
    }

    /// The pixel values `[3, S, S]` (channels first) the vision tower gets for `image`.
    ///
    /// # Errors
    /// [`Error::Image`] for an empty image.
    pub fn pixel_values(&self, image: &image::RgbImage) -> Result<Vec<f32>, Error> {
        self.inner.preprocess.pixels(image)
    }

    /// The projected features of `observation`'s image, `image_positions()` rows of the language model's
    /// width, row-major (cached by `Observation::id`).
    ///
    /// # Errors
    /// [`Error::Model`] when the vision tower fails.
    pub fn image_features(&self, observation: &Observation) -> Result<Vec<f32>, Error> {
        let features = self.inner.image_features(observation)?;
        features
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| candle_error("cannot read the image features", e))
    }

    /// How many times the vision tower has run (image-feature cache misses).
    pub fn image_encodings(&self) -> u64 {
        self.inner.features.misses()
    }

    /// Forgets the kept sequences (not the image features).
    pub fn clear_cache(&self) {
        self.inner.snapshots.clear();
    }
}

impl LlavaShared {
    pub(crate) fn render(&self, messages: &[Message]) -> Result<String, Error> {
        self.template.render(messages, Some(&self.marker))
    }

    pub(crate) fn image_features(&self, observation: &Observation) -> Result<Arc<Tensor>, Error> {
        self.features.get_or_encode(observation, |o| {
            let side = self.preprocess.side as usize;
            let pixels = self.preprocess.pixels(o.image())?;
            Tensor::from_vec(pixels, (1, 3, side, side), &self.device)
                .and_then(|p| self.vision.features(&p))
                .map_err(|e| candle_error("the vision tower failed", e))
        })
    }
}

impl TokenModel for LlavaModel {
    type Session = LlavaSession;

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

    fn start(&self, messages: &[Message]) -> Result<LlavaSession, Error> {
        LlavaSession::start(Arc::clone(&self.inner), messages)
    }
}
