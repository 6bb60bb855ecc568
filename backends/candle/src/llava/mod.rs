//! LLaVA-1.5 from a Hugging Face (llava-hf) safetensors folder: [`LlavaBuilder`] → [`LlavaModel`].

pub(crate) mod config;
pub(crate) mod preprocess;
mod session;
mod vision;

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{
    Capabilities, ChatTemplate, LocalVlm, Message, TokenModel, read_folder_json,
};
use ambres_core::scene::Observation;
use ambres_core::segment::EmbeddingCache;
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::llama::{Cache, Llama};
use serde_json::Value;
use tokenizers::Tokenizer;

use crate::model::DEFAULT_BATCH_SIZE;
use crate::runtime::{Snapshots, candle_error};
use config::{LlavaConfig, Naming, weight_files};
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
    dir: PathBuf,
    chat_template: Option<String>,
    context_size: Option<usize>,
    batch_size: usize,
    reuse_kv_cache: bool,
    image_cache: usize,
    device: Device,
}

impl LlavaBuilder {
    /// A builder for the model folder `dir`.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        LlavaBuilder {
            dir: dir.into(),
            chat_template: None,
            context_size: None,
            batch_size: DEFAULT_BATCH_SIZE,
            reuse_kv_cache: true,
            image_cache: DEFAULT_IMAGE_CACHE,
            device: Device::Cpu,
        }
    }

    /// Overrides the chat template (Jinja text). Default: the folder's (`chat_template.jinja`,
    /// `chat_template.json` or `tokenizer_config.json`).
    pub fn with_chat_template(mut self, template: impl Into<String>) -> Self {
        self.chat_template = Some(template.into());
        self
    }

    /// The most positions a prompt (each image taking its features' rows) plus its reply may take. Default
    /// and cap: `text_config.max_position_embeddings`.
    pub fn with_context_size(mut self, positions: usize) -> Self {
        self.context_size = Some(positions);
        self
    }

    /// Positions per forward pass while evaluating a prompt. Default [`DEFAULT_BATCH_SIZE`].
    pub fn with_batch_size(mut self, positions: usize) -> Self {
        self.batch_size = positions;
        self
    }

    /// Whether a new session continues from a sequence an earlier one evaluated when that sequence is a
    /// prefix of its prompt (tokens and image ids). Default `true`.
    pub fn with_reuse_kv_cache(mut self, reuse: bool) -> Self {
        self.reuse_kv_cache = reuse;
        self
    }

    /// How many images' features are kept, by `Observation::id` (0: encode every time). Default
    /// [`DEFAULT_IMAGE_CACHE`].
    pub fn with_image_cache(mut self, images: usize) -> Self {
        self.image_cache = images;
        self
    }

    /// The device to run on. Default the CPU.
    pub fn with_device(mut self, device: Device) -> Self {
        self.device = device;
        self
    }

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
        if self.batch_size == 0 {
            return Err(Error::config("batch_size must be at least 1"));
        }
        if self.context_size.is_some_and(|n| n < 2) {
            return Err(Error::config("context_size must be at least 2"));
        }
        let dir = &self.dir;
        if !dir.is_dir() {
            return Err(Error::model_file(dir, "not a folder"));
        }
        let config = LlavaConfig::read(dir)?;
        let preprocess = Preprocess::read(dir, config.vision.image_size)?;

        let tokenizer_path = dir.join("tokenizer.json");
        let tokenizer_json = std::fs::read(&tokenizer_path).map_err(|e| {
            Error::model_file(&tokenizer_path, format!("cannot read the tokenizer: {e}"))
        })?;
        let tokenizer = Tokenizer::from_bytes(&tokenizer_json).map_err(|e| {
            Error::model_file(
                &tokenizer_path,
                format!("the tokenizers crate cannot read it: {e}"),
            )
        })?;
        let marker = tokenizer.id_to_token(config.image_token).ok_or_else(|| {
            Error::model_file(
                &tokenizer_path,
                format!(
                    "the image token {} (config.json) is not in the tokenizer",
                    config.image_token
                ),
            )
        })?;
        let tokenizer_config = read_folder_json(dir, "tokenizer_config.json")?.unwrap_or_default();
        let token_text = |key: &str| special_token_text(&tokenizer_config, key);
        let mut eos = config.eos.clone();
        if let Some(id) = token_text("eos_token").and_then(|t| tokenizer.token_to_id(&t))
            && !eos.contains(&id)
        {
            eos.push(id);
        }
        let vocabulary = Vocabulary::from_tokenizer_json(&tokenizer_json)?;
        let vocabulary = if eos.is_empty() {
            vocabulary
        } else {
            vocabulary.with_eos(eos)?
        };
        let (source, origin) = match &self.chat_template {
            Some(text) => (text.clone(), "override".to_owned()),
            None => ChatTemplate::source_in_folder(dir)?.ok_or_else(|| {
                Error::config(format!(
                    "{} has no chat template (no chat_template.jinja, chat_template.json or `chat_template` in \
                     tokenizer_config.json); set one with LlavaBuilder::with_chat_template",
                    dir.display()
                ))
            })?,
        };
        let template = ChatTemplate::new(
            &source,
            &token_text("bos_token").unwrap_or_default(),
            &token_text("eos_token").unwrap_or_default(),
            origin,
        )?;

        let files = weight_files(dir)?;
        // SAFETY: the files are memory-mapped read-only; like every safetensors loader, this relies on no
        // one changing them while the model is loaded.
        let stored = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| {
            Error::model_file(&files[0], format!("not a readable safetensors file: {e}"))
        })?;
        let shapes: HashMap<String, Vec<usize>> = stored
            .tensors()
            .into_iter()
            .map(|(name, view)| (name, view.shape().to_vec()))
            .collect();
        let naming = config.check_tensors(&shapes, &files[0])?;
        let vb = VarBuilder::from_backend(Box::new(stored), DType::F32, self.device.clone());
        let vb = match naming {
            Naming::Classic => vb,
            Naming::Nested => vb.rename_f(move |name| Naming::Nested.stored(name)),
        };
        let load_error = |e: candle_core::Error| {
            Error::model_file(&files[0], format!("candle could not load the weights: {e}"))
        };
        let llama = Llama::load(vb.pp("language_model"), &config.text).map_err(load_error)?;
        let vision = VisionTower::load(&vb, &config).map_err(load_error)?;
        let max_positions = config.text.max_position_embeddings;
        let context_size = self
            .context_size
            .unwrap_or(max_positions)
            .min(max_positions);
        let name = format!(
            "candle:{}",
            dir.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "llava".into())
        );
        Ok(LlavaModel {
            inner: Arc::new(LlavaShared {
                name,
                dir: self.dir.clone(),
                config,
                preprocess,
                llama,
                vision,
                vocabulary: Arc::new(vocabulary),
                template,
                marker,
                bos: token_text("bos_token").and_then(|t| tokenizer.token_to_id(&t)),
                tokenizer,
                features: EmbeddingCache::new(self.image_cache),
                snapshots: Snapshots::new(self.reuse_kv_cache),
                context_size,
                batch_size: self.batch_size,
                device: self.device,
            }),
        })
    }
}

/// The text of a special token in `tokenizer_config.json` (a string or an `{content}` object).
pub(crate) fn special_token_text(tokenizer_config: &Value, key: &str) -> Option<String> {
    match tokenizer_config.get(key)? {
        Value::String(s) => Some(s.clone()),
        Value::Object(o) => o.get("content").and_then(Value::as_str).map(str::to_owned),
        _ => None,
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
