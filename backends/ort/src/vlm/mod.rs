//! Vision-language models in the ONNX export layout: [`OrtVlmBuilder`] → [`OrtVlm`] (layout and behaviour in
//! [`OrtVlm`]'s docs).

mod files;
mod layout;
mod session;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use ambres_core::decoding::Vocabulary;
use ambres_core::model::{
    Capabilities, ChatTemplate, LocalVlm, Message, TokenModel, read_folder_json,
};
use ambres_core::segment::EmbeddingCache;
use ambres_core::{Error, Result};
use ort::session::Session;
use tokenizers::Tokenizer;

use crate::runtime::{GraphOptimization, SessionSettings};
use files::{ModelConfig, Preprocess, continuation_tokenizer_json, graph_path, special_token_text};
use layout::Layout;
pub use session::OrtVlmSession;
use session::{ImageFeatures, KvState};

/// Default number of images whose features are kept.
pub const DEFAULT_IMAGE_CACHE: usize = 4;

/// The graph files of the layout.
const VISION: &str = "vision_encoder.onnx";
const EMBED: &str = "embed_tokens.onnx";
const DECODER: &str = "decoder_model_merged.onnx";

/// Loads an ONNX-exported VLM folder (the layout is in [`OrtVlm`]'s docs).
///
/// ```no_run
/// use ambres_ort::{GraphOptimization, OrtVlmBuilder};
///
/// let model = OrtVlmBuilder::new("models/my-vlm-onnx")
///     .with_threads(2)
///     .with_optimization(GraphOptimization::All)
///     .build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct OrtVlmBuilder {
    dir: PathBuf,
    settings: SessionSettings,
    chat_template: Option<String>,
    image_marker: Option<String>,
    context_size: Option<usize>,
    reuse_kv_cache: bool,
    image_cache: usize,
}

impl OrtVlmBuilder {
    /// A builder for the model folder `dir`, with default session settings.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        OrtVlmBuilder {
            dir: dir.into(),
            settings: SessionSettings::new(),
            chat_template: None,
            image_marker: None,
            context_size: None,
            reuse_kv_cache: true,
            image_cache: DEFAULT_IMAGE_CACHE,
        }
    }

    /// Session settings (library, threads, optimisation) for all three graphs.
    pub fn with_settings(mut self, settings: SessionSettings) -> Self {
        self.settings = settings;
        self
    }

    /// Intra-op threads per graph (at least 1). Default: ONNX Runtime's (the physical cores).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.settings = self.settings.with_threads(threads);
        self
    }

    /// The graph optimisation level. Default [`GraphOptimization::All`].
    pub fn with_optimization(mut self, optimization: GraphOptimization) -> Self {
        self.settings = self.settings.with_optimization(optimization);
        self
    }

    /// Overrides the chat template (Jinja text). Default: the folder's.
    pub fn with_chat_template(mut self, template: impl Into<String>) -> Self {
        self.chat_template = Some(template.into());
        self
    }

    /// The text an image is written as in the rendered prompt; it must tokenize to text holding the image
    /// token once (e.g. `<|vision_start|><|image_pad|><|vision_end|>`). Default: the image token's own text.
    pub fn with_image_marker(mut self, marker: impl Into<String>) -> Self {
        self.image_marker = Some(marker.into());
        self
    }

    /// The most positions a prompt plus its reply may take. Default: `max_position_embeddings` of
    /// `config.json`, else no limit.
    pub fn with_context_size(mut self, positions: usize) -> Self {
        self.context_size = Some(positions);
        self
    }

    /// Whether a session reuses the previous one's KV cache for their common prefix. Default `true`.
    pub fn with_reuse_kv_cache(mut self, reuse: bool) -> Self {
        self.reuse_kv_cache = reuse;
        self
    }

    /// How many images' features are kept (0: encode every time). Default [`DEFAULT_IMAGE_CACHE`].
    pub fn with_image_cache(mut self, images: usize) -> Self {
        self.image_cache = images;
        self
    }

    /// Reads the folder, opens the graphs (sessions are created once here, shared by every session of the
    /// model) and checks their signatures.
    ///
    /// # Errors
    /// [`Error::ModelFile`] for a missing graph, tokenizer or preprocessor config, a graph ONNX Runtime cannot
    /// load, a missing input or output, a wrong element type or shape, widths that disagree, an image token
    /// that is not in the tokenizer, or no end-of-sequence token; [`Error::Unsupported`] for a graph input
    /// this backend cannot feed (three-axis positions; a vision encoder taking SmolVLM-style image tiles or a
    /// `pixel_attention_mask`); [`Error::Config`] for bad settings or a template that
    /// does not render; also when no ONNX Runtime library is found.
    pub fn build(self) -> Result<OrtVlm> {
        if self.context_size == Some(0) {
            return Err(Error::config("ort: context_size must be at least 1"));
        }
        let dir = &self.dir;
        if !dir.is_dir() {
            return Err(Error::model_file(dir, "not a folder"));
        }
        let need = |name: &str| {
            graph_path(dir, name).ok_or_else(|| {
                Error::model_file(
                    dir.join("onnx").join(name),
                    format!("missing: no {name} in {0}/onnx or {0}", dir.display()),
                )
            })
        };
        let embed_path = need(EMBED)?;
        let decoder_path = need(DECODER)?;
        let vision_path = graph_path(dir, VISION);
        let embed = self.settings.open(&embed_path)?;
        let decoder = self.settings.open(&decoder_path)?;
        let vision = vision_path
            .as_deref()
            .map(|p| self.settings.open(p))
            .transpose()?;
        let layout = Layout::check(
            vision_path.as_deref().zip(vision.as_ref()),
            (&embed_path, &embed),
            (&decoder_path, &decoder),
        )?;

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
        // Forced reply text is tokenized as a continuation (no `▁` or space put before it).
        let reply_tokenizer = continuation_tokenizer_json(&tokenizer_json)
            .and_then(|json| Tokenizer::from_bytes(&json).ok());
        let config = ModelConfig::read(dir)?;
        let tokenizer_config = read_folder_json(dir, "tokenizer_config.json")?.unwrap_or_default();
        let token_text = |key: &str| special_token_text(&tokenizer_config, key).unwrap_or_default();
        let mut eos = config.eos.clone();
        if let Some(id) = special_token_text(&tokenizer_config, "eos_token")
            .and_then(|t| tokenizer.token_to_id(&t))
            .filter(|id| !eos.contains(id))
        {
            eos.push(id);
        }
        let vocabulary = Vocabulary::from_tokenizer_json(&tokenizer_json)?;
        let vocabulary = if eos.is_empty() {
            vocabulary
        } else {
            vocabulary.with_eos(eos)?
        };
        if let Some(v) = layout.decoder.vocab.filter(|v| *v < vocabulary.len()) {
            return Err(Error::model_file(
                &decoder_path,
                format!(
                    "its logits have {v} entries, fewer than the tokenizer's {} tokens",
                    vocabulary.len()
                ),
            ));
        }

        let (source, origin) = match &self.chat_template {
            Some(text) => (text.clone(), "override".to_owned()),
            None => ChatTemplate::source_in_folder(dir)?.ok_or_else(|| {
                Error::config(format!(
                    "{} has no chat template (no chat_template.jinja, chat_template.json or `chat_template` \
                     in tokenizer_config.json); set one with OrtVlmBuilder::with_chat_template",
                    dir.display()
                ))
            })?,
        };
        let template = ChatTemplate::new(
            &source,
            &token_text("bos_token"),
            &token_text("eos_token"),
            origin,
        )?;

        let vision = match (vision, &layout.vision) {
            (Some(session), Some(v)) => {
                let image_token = config.image_token.ok_or_else(|| {
                    Error::model_file(
                        dir.join("config.json"),
                        "the model has a vision encoder but no `image_token_id` (or `image_token_index`)",
                    )
                })?;
                let token_text = tokenizer.id_to_token(image_token).ok_or_else(|| {
                    Error::model_file(
                        &tokenizer_path,
                        format!("the image token {image_token} is not in the tokenizer"),
                    )
                })?;
                let marker = self.image_marker.clone().unwrap_or(token_text);
                Some(Vision {
                    session: Mutex::new(session),
                    preprocess: Preprocess::read(dir, v.fixed_size)?,
                    image_token,
                    marker,
                    cache: EmbeddingCache::new(self.image_cache),
                })
            }
            _ => None,
        };
        if let (Some(v), Some(l)) = (&vision, &layout.vision)
            && let Some(fixed) = l.fixed_size.filter(|s| *s != v.preprocess.size)
        {
            return Err(Error::model_file(
                vision_path.unwrap_or_default(),
                format!(
                    "it takes {}x{} images but preprocessor_config.json resizes to {}x{}",
                    fixed.1, fixed.0, v.preprocess.size.1, v.preprocess.size.0
                ),
            ));
        }
        let name = format!(
            "ort:{}",
            dir.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        );
        Ok(OrtVlm {
            inner: Arc::new(Shared {
                name,
                dir: self.dir.clone(),
                embed: Mutex::new(embed),
                decoder: Mutex::new(decoder),
                vision,
                layout,
                tokenizer,
                reply_tokenizer,
                template,
                vocabulary: Arc::new(vocabulary),
                context_size: self.context_size.or(config.max_positions),
                reuse_kv_cache: self.reuse_kv_cache,
                cache: Mutex::new(None),
                decoder_runs: AtomicU64::new(0),
            }),
        })
    }
}

/// The vision half: encoder session, preprocessing, the image token and its marker, features per image.
pub(crate) struct Vision {
    pub(crate) session: Mutex<Session>,
    pub(crate) preprocess: Preprocess,
    pub(crate) image_token: u32,
    pub(crate) marker: String,
    pub(crate) cache: EmbeddingCache<ImageFeatures>,
}

/// What every clone and session of a model shares.
pub(crate) struct Shared {
    pub(crate) name: String,
    pub(crate) dir: PathBuf,
    pub(crate) embed: Mutex<Session>,
    pub(crate) decoder: Mutex<Session>,
    pub(crate) vision: Option<Vision>,
    pub(crate) layout: Layout,
    pub(crate) tokenizer: Tokenizer,
    /// The tokenizer for text inside a reply, when it differs from `tokenizer` (see
    /// [`continuation_tokenizer_json`]).
    pub(crate) reply_tokenizer: Option<Tokenizer>,
    pub(crate) template: ChatTemplate,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) context_size: Option<usize>,
    pub(crate) reuse_kv_cache: bool,
    /// The KV cache left by the last finished session.
    pub(crate) cache: Mutex<Option<KvState>>,
    /// How many times the decoder graph has run.
    pub(crate) decoder_runs: AtomicU64,
}

/// An ONNX-exported VLM (or text model) over ONNX Runtime, ready to start sessions: a
/// [`TokenModel`](ambres_core::model::TokenModel) for core's guided-decoding loop.
///
/// # The folder
/// | file | what |
/// |---|---|
/// | `onnx/vision_encoder.onnx` (optional) | `pixel_values` f32 `[1, 3, H, W]` → `image_features` (or `image_embeds`, `vision_embeds`) f32 `[1, N, D]` or `[N, D]` |
/// | `onnx/embed_tokens.onnx` | `input_ids` i64 `[1, S]` → `inputs_embeds` f32 `[1, S, D]` |
/// | `onnx/decoder_model_merged.onnx` | `inputs_embeds` `[1, S, D]`, optionally `attention_mask` i64 `[1, P + S]`, `position_ids` i64 `[1, S]`, `use_cache_branch` bool `[1]`, and `past_key_values.N.key` / `.value` f32 `[1, KV, P, HD]` for every layer N → `logits` f32 `[1, S, V]` and `present.N.key` / `.value` `[1, KV, P + S, HD]` |
/// | `tokenizer.json` | the tokenizer (also gives the vocabulary's token bytes) |
/// | `tokenizer_config.json`, `chat_template.json` or `chat_template.jinja` | the Jinja `chat_template`; `eos_token` |
/// | `config.json` (and `generation_config.json`) | `image_token_id` (or `image_token_index`), `eos_token_id`, `max_position_embeddings` (also under `text_config`) |
/// | `preprocessor_config.json` (with a vision encoder) | `size` (`{height, width}`, `{shortest_edge}` or a number), `rescale_factor`, `image_mean`, `image_std`, `do_rescale`, `do_normalize` |
///
/// Graphs are looked for in `onnx/`, then in the folder itself. Without a vision encoder the model takes
/// text only. Quantized or float16 variants (`decoder_model_merged_q4.onnx`, …) are not picked up: a
/// float16 cache is refused by the signature check. Positions are one per token (`position_ids`
/// `[1, S]`); Qwen2-VL's three-axis positions are refused with `Error::Unsupported`.
///
/// # A prompt
/// The messages are rendered with the chat template (core's [`ChatTemplate`](ambres_core::model::ChatTemplate)),
/// each image written as the image marker (default: the image token's text, e.g. `<image>` or
/// `<|image_pad|>`; see [`OrtVlmBuilder::with_image_marker`]), and tokenized without added special tokens
/// (templates write their own). Each image token then stands for the image's `N` features, which replace the
/// embeddings of `N` positions, in order. Images are resized to the preprocessor's size (bilinear,
/// half-pixel centres) when they differ, rescaled and normalised; their features are cached by
/// `Observation::id`.
///
/// # The KV cache across turns
/// The model keeps the cache of the last finished session and what it holds (tokens and image ids); the next
/// session keeps the longest common prefix (core's [`PrefixReuse`](ambres_core::model::PrefixReuse)) and
/// evaluates only the rest, so a dialogue's later turns do not recompute the image or the earlier turns.
///
/// Cloning is cheap (an `Arc`): clones share the sessions, tokenizer, image features and cached KV state.
/// Graph runs are serialised per graph (ONNX Runtime parallelises inside a run).
#[derive(Clone)]
pub struct OrtVlm {
    inner: Arc<Shared>,
}

impl fmt::Debug for OrtVlm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OrtVlm")
            .field("name", &self.inner.name)
            .field("dir", &self.inner.dir)
            .field("vision", &self.inner.vision.is_some())
            .field("layers", &(self.inner.layout.decoder.kv.len() / 2))
            .finish_non_exhaustive()
    }
}

impl OrtVlm {
    /// A builder for the model folder `dir`.
    pub fn builder(dir: impl Into<PathBuf>) -> OrtVlmBuilder {
        OrtVlmBuilder::new(dir)
    }

    /// This model inside core's guided-decoding loop.
    pub fn into_vlm(self) -> LocalVlm<OrtVlm> {
        LocalVlm::new(Arc::new(self))
    }

    /// The model folder.
    pub fn dir(&self) -> &Path {
        &self.inner.dir
    }

    /// Whether a vision encoder is loaded (images accepted).
    pub fn has_vision(&self) -> bool {
        self.inner.vision.is_some()
    }

    /// The prompt text `messages` render to (images as the image marker), ending with the opening of the
    /// assistant's turn.
    ///
    /// # Errors
    /// As [`ChatTemplate::render`].
    pub fn render_prompt(&self, messages: &[Message]) -> Result<String> {
        self.inner.render(messages)
    }

    /// The token ids of `messages`' rendered prompt, before images are expanded (one image token each).
    ///
    /// # Errors
    /// As [`OrtVlm::render_prompt`], and [`Error::Model`] when the tokenizer fails.
    pub fn prompt_tokens(&self, messages: &[Message]) -> Result<Vec<u32>> {
        let text = self.inner.render(messages)?;
        self.inner.encode(&text)
    }

    /// How many times the decoder graph has run, over every session of this model and its clones (a
    /// prompt is one run, each accepted token or batch of tokens one more).
    pub fn decoder_runs(&self) -> u64 {
        self.inner.decoder_runs.load(Ordering::Relaxed)
    }

    /// Forgets the cached KV state, so the next session evaluates its prompt from scratch.
    pub fn clear_cache(&self) {
        if let Ok(mut cache) = self.inner.cache.lock() {
            *cache = None;
        }
    }
}

impl TokenModel for OrtVlm {
    type Session = OrtVlmSession;

    fn name(&self) -> String {
        self.inner.name.clone()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities::default()
            .with_images(self.has_vision())
            .with_logprobs(true)
            .with_deterministic(true)
    }

    fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.inner.vocabulary
    }

    fn start(&self, messages: &[Message]) -> Result<OrtVlmSession> {
        OrtVlmSession::start(Arc::clone(&self.inner), messages)
    }

    /// The tokenizer's ids for `text` as it continues a reply (no special tokens added, no `▁` or space
    /// prepended), so core fast-forwards forced text in one [`OrtVlmSession`] decoder run; `None` when
    /// the tokenizer fails or its tokens do not spell `text` byte for byte (special tokens, normalisation).
    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        self.inner.encode_reply(text)
    }
}
