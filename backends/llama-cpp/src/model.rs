//! The loaded model ([`LlamaCppModel`]) and its builder ([`LlamaCppBuilder`]).

use std::fmt;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{Capabilities, LocalVlm, Message, TokenModel};
use llama_cpp_2::context::params::{KvCacheType, LlamaContextParams};
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::mtmd::{MtmdContext, MtmdContextParams};

use crate::files::{GgufHeader, file_error};
use crate::lora::{self, LoadedLora, LoraSpec};
use crate::runtime::{model_error, shared_backend};
use crate::session::{ContextCell, Evaluated, LlamaCppSession};
use crate::template::{PromptTemplate, media_marker};
use crate::vocab::vocabulary_of;

/// Default context size in tokens.
pub const DEFAULT_CONTEXT_SIZE: u32 = 4096;
/// Default batch size (tokens per `llama_decode` call while evaluating a prompt).
pub const DEFAULT_BATCH_SIZE: u32 = 512;

/// The number type llama.cpp stores the KV cache in ([`LlamaCppBuilder::with_kv_cache`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[non_exhaustive]
pub enum KvCache {
    /// Half precision (llama.cpp's default): half the memory of F32; keys and values are rounded to 11
    /// significant bits as they are stored.
    #[default]
    F16,
    /// Single precision: keys and values exactly as computed, twice the memory of F16, and the attention
    /// F32 throughout, as candle's is. Never with flash attention: llama.cpp's flash-attention graph casts
    /// F32 keys and values to F16 before its kernel, so that pair would silently compute what
    /// [`KvCache::F16`] does; [`FlashAttention::Enabled`] with it is an [`Error::Config`] at build, and
    /// [`FlashAttention::Auto`] with it turns flash attention off.
    F32,
}

/// Whether llama.cpp computes attention with its fused flash-attention kernel
/// ([`LlamaCppBuilder::with_flash_attention`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[non_exhaustive]
pub enum FlashAttention {
    /// llama.cpp decides (its default): on where the device supports it, which includes every CPU. The
    /// kernel reads F16 keys and values; on the CPU its one-row kernel (generation) also rounds the query
    /// to F16 and accumulates the weighted values in F16. With [`KvCache::F32`] this backend decides
    /// instead: off ([`FlashAttention::Disabled`]), since an F32 cache asks for F32 attention, which the
    /// kernel would not compute.
    #[default]
    Auto,
    /// Always the fused kernel. Not with [`KvCache::F32`] (an [`Error::Config`] at build).
    Enabled,
    /// Separate matrix products and softmax (F32 scores and softmax; with an F16 cache the products round
    /// the query and the attention weights to F16, with an F32 cache nothing is rounded).
    Disabled,
}

/// Loads a GGUF model (and optionally an `mmproj` GGUF for images) with llama.cpp.
///
/// Every setting has a documented default; [`LlamaCppBuilder::build`] validates them all at once and checks
/// the files before loading (missing, not a GGUF, wrong architecture, projector that does not fit the model
/// all give [`Error::ModelFile`]).
///
/// ```no_run
/// use ambres_llama_cpp::LlamaCppBuilder;
///
/// let model = LlamaCppBuilder::new("SmolLM2-135M-Instruct.Q4_1.gguf")
///     .with_context_size(2048)
///     .with_threads(2)
///     .build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct LlamaCppBuilder {
    model: PathBuf,
    mmproj: Option<PathBuf>,
    context_size: u32,
    batch_size: u32,
    threads: Option<u32>,
    gpu_layers: u32,
    chat_template: Option<String>,
    reuse_kv_cache: bool,
    loras: Vec<LoraSpec>,
    kv_cache: KvCache,
    flash_attention: FlashAttention,
}

impl LlamaCppBuilder {
    /// A builder for the GGUF language model at `model`.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        LlamaCppBuilder {
            model: model.into(),
            mmproj: None,
            context_size: DEFAULT_CONTEXT_SIZE,
            batch_size: DEFAULT_BATCH_SIZE,
            threads: None,
            gpu_layers: 0,
            chat_template: None,
            reuse_kv_cache: true,
            loras: Vec::new(),
            kv_cache: KvCache::default(),
            flash_attention: FlashAttention::default(),
        }
    }

    /// The number type of the KV cache (keys and values alike). Default [`KvCache::F16`], llama.cpp's own
    /// default. [`KvCache::F32`] doubles the cache's memory and makes the attention F32 like candle's:
    /// the setting for comparing the two backends' numbers. It runs without flash attention (with
    /// [`FlashAttention::Auto`] that is what it gets; [`FlashAttention::Enabled`] is refused at build).
    pub fn with_kv_cache(mut self, kv_cache: KvCache) -> Self {
        self.kv_cache = kv_cache;
        self
    }

    /// llama.cpp's flash-attention policy. Default [`FlashAttention::Auto`], llama.cpp's own default (on
    /// for the CPU), except with [`KvCache::F32`] (off).
    pub fn with_flash_attention(mut self, policy: FlashAttention) -> Self {
        self.flash_attention = policy;
        self
    }

    /// A multimodal projector GGUF (`mmproj-*.gguf`, architecture `clip`) for images through mtmd. Without
    /// one the model is text-only and requests with images fail with [`Error::Unsupported`].
    pub fn with_mmproj(mut self, path: impl Into<PathBuf>) -> Self {
        self.mmproj = Some(path.into());
        self
    }

    /// Context size in tokens (prompt plus generated text, images included). Default
    /// [`DEFAULT_CONTEXT_SIZE`]. Memory grows linearly with it (the KV cache).
    pub fn with_context_size(mut self, tokens: u32) -> Self {
        self.context_size = tokens;
        self
    }

    /// Tokens per `llama_decode` call while evaluating a prompt. Default [`DEFAULT_BATCH_SIZE`].
    pub fn with_batch_size(mut self, tokens: u32) -> Self {
        self.batch_size = tokens;
        self
    }

    /// CPU threads for llama.cpp and mtmd. Default: the number of available cores.
    pub fn with_threads(mut self, threads: u32) -> Self {
        self.threads = Some(threads);
        self
    }

    /// Layers offloaded to a GPU. Default 0 (CPU only). Needs a GPU build: the crate features `cuda`,
    /// `metal` or `vulkan`; with none of them the layers stay on the CPU.
    pub fn with_gpu_layers(mut self, layers: u32) -> Self {
        self.gpu_layers = layers;
        self
    }

    /// Overrides the chat template, for models whose GGUF has none (or a wrong one). Either the name of a
    /// template llama.cpp knows (`"chatml"`, `"llama2"`, `"llama3"`, `"mistral-v7"`, `"gemma"`, `"phi3"`, …)
    /// or a Jinja template text that llama.cpp recognises. Default: the model's `tokenizer.chat_template`.
    pub fn with_chat_template(mut self, template: impl Into<String>) -> Self {
        self.chat_template = Some(template.into());
        self
    }

    /// Whether a new session reuses the KV cache of the previous one for their common prefix (the turns of
    /// one dialogue). Default `true`; `false` evaluates every prompt from scratch.
    pub fn with_reuse_kv_cache(mut self, reuse: bool) -> Self {
        self.reuse_kv_cache = reuse;
        self
    }

    /// A LoRA adapter in GGUF (as llama.cpp's `convert_lora_to_gguf.py` writes it) applied at `scale`: every
    /// adapted weight's output gains `scale * (alpha / rank) * B(A x)`. Scale 0 leaves the model as it is;
    /// negative scales subtract. The adapter must be for this model's architecture and shapes.
    ///
    /// llama-cpp-2 0.1.160 sets one adapter per context, so [`LlamaCppBuilder::build`] refuses a second one
    /// with [`Error::Unsupported`] (merge adapters before converting them). Cost: the adapter's tensors are
    /// loaded beside the model's (memory grows by the adapter's size); generation does one extra low-rank
    /// product per adapted weight.
    pub fn with_lora(mut self, path: impl Into<PathBuf>, scale: f32) -> Self {
        self.loras.push(LoraSpec {
            path: path.into(),
            scale,
        });
        self
    }

    /// The flash-attention policy llama.cpp gets: the setting, with an F32 cache only where it is off.
    fn flash_attention_policy(&self) -> Result<FlashAttention, Error> {
        match (self.kv_cache, self.flash_attention) {
            (KvCache::F32, FlashAttention::Enabled) => Err(Error::config(
                "kv_cache F32 with flash attention enabled: llama.cpp's flash-attention kernel casts an \
                 F32 cache to F16, so it would compute what an F16 cache does; use FlashAttention::Disabled \
                 (or Auto, which turns it off for an F32 cache), or KvCache::F16",
            )),
            (KvCache::F32, FlashAttention::Auto) => Ok(FlashAttention::Disabled),
            (_, policy) => Ok(policy),
        }
    }

    fn check_settings(&self) -> Result<(NonZeroU32, u32, i32), Error> {
        let context = NonZeroU32::new(self.context_size)
            .ok_or_else(|| Error::config("context_size must be at least 1"))?;
        if self.batch_size == 0 {
            return Err(Error::config("batch_size must be at least 1"));
        }
        let threads = match self.threads {
            Some(0) => return Err(Error::config("threads must be at least 1")),
            Some(n) => n,
            None => std::thread::available_parallelism().map_or(1, |n| n.get() as u32),
        };
        let threads = i32::try_from(threads).map_err(|_| Error::config("threads is too large"))?;
        self.flash_attention_policy()?;
        Ok((context, self.batch_size, threads))
    }

    /// Loads the model (and projector). Slow (it reads the weights) and memory-heavy: load once and share the
    /// [`LlamaCppModel`] (it is a cheap `Arc` clone).
    ///
    /// # Errors
    /// [`Error::Config`] for invalid settings (a LoRA scale that is not finite, [`KvCache::F32`] with
    /// [`FlashAttention::Enabled`]) or an unusable chat template;
    /// [`Error::ModelFile`] for a missing or unreadable file, a file that is not GGUF, an architecture that
    /// cannot generate text, a projector that is not one or does not match the model, a LoRA adapter that is
    /// not one, is for another architecture, or whose tensors do not fit the model; [`Error::Unsupported`]
    /// for more than one LoRA adapter; [`Error::Model`] when llama.cpp fails.
    pub fn build(self) -> Result<LlamaCppModel, Error> {
        let (context_size, batch_size, threads) = self.check_settings()?;
        let header = GgufHeader::open(&self.model)?;
        let arch = header.check_language_model()?;
        lora::check(&self.loras, &arch)?;
        let projector = self
            .mmproj
            .as_deref()
            .map(|path| GgufHeader::open(path).map(|header| (path, header)))
            .transpose()?;
        let backend = shared_backend()?;
        let params = LlamaModelParams::default().with_n_gpu_layers(self.gpu_layers);
        let mut model = LlamaModel::load_from_file(backend, &self.model, &params).map_err(|e| {
            file_error(
                &self.model,
                format!(
                    "llama.cpp could not load it ({e}): architecture `{arch}` unsupported by this llama.cpp, \
                     or tensors missing or corrupt"
                ),
            )
        })?;
        let loras = lora::load(&mut model, &self.loras)?;
        let model = Arc::new(model);
        let template = PromptTemplate::resolve(&model, self.chat_template.as_deref())?;
        let vocabulary = Arc::new(vocabulary_of(&model)?);

        let mtmd = match projector {
            Some((path, projector)) => {
                projector.check_projector(model.n_embd())?;
                Some(Mutex::new(load_projector(
                    path,
                    &model,
                    threads,
                    self.gpu_layers > 0,
                )?))
            }
            None => None,
        };

        let name = header
            .string("general.name")
            .filter(|n| !n.trim().is_empty())
            .or_else(|| {
                self.model
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
            })
            .unwrap_or_else(|| arch.clone());
        let context_params = LlamaContextParams::default()
            .with_n_ctx(Some(context_size))
            .with_n_batch(batch_size)
            .with_n_ubatch(batch_size)
            .with_n_threads(threads)
            .with_n_threads_batch(threads)
            .with_type_k(self.kv_cache.ggml_type())
            .with_type_v(self.kv_cache.ggml_type())
            .with_flash_attention_policy(self.flash_attention_policy()?.llama_type());
        Ok(LlamaCppModel {
            inner: Arc::new(Shared {
                cache: Mutex::new(None),
                mtmd,
                template,
                vocabulary,
                context_params,
                context_size: context_size.get(),
                batch_size,
                reuse_kv_cache: self.reuse_kv_cache,
                loras,
                name: format!("llama-cpp:{name}{}", lora::name_suffix(&self.loras)),
                model_path: self.model,
                model,
            }),
        })
    }
}

impl KvCache {
    fn ggml_type(self) -> KvCacheType {
        match self {
            KvCache::F16 => KvCacheType::F16,
            KvCache::F32 => KvCacheType::F32,
        }
    }
}

impl FlashAttention {
    fn llama_type(self) -> llama_cpp_sys_2::llama_flash_attn_type {
        use llama_cpp_sys_2 as sys;
        match self {
            FlashAttention::Auto => sys::LLAMA_FLASH_ATTN_TYPE_AUTO,
            FlashAttention::Enabled => sys::LLAMA_FLASH_ATTN_TYPE_ENABLED,
            FlashAttention::Disabled => sys::LLAMA_FLASH_ATTN_TYPE_DISABLED,
        }
    }
}

fn load_projector(
    path: &Path,
    model: &LlamaModel,
    threads: i32,
    use_gpu: bool,
) -> Result<MtmdContext, Error> {
    let file_error = |reason: String| file_error(path, reason);
    let path_str = path
        .to_str()
        .ok_or_else(|| file_error("the path is not valid UTF-8".into()))?;
    let params = MtmdContextParams {
        use_gpu,
        print_timings: false,
        n_threads: threads,
        ..MtmdContextParams::default()
    };
    let mtmd = MtmdContext::init_from_file(path_str, model, &params).map_err(|e| {
        file_error(format!(
            "mtmd could not load the projector ({e}); it may be corrupt, of a projector type this llama.cpp \
             does not know, or made for another model"
        ))
    })?;
    if !mtmd.support_vision() {
        return Err(file_error("the projector has no vision encoder".into()));
    }
    Ok(mtmd)
}

/// A GGUF model loaded with llama.cpp, ready to start sessions.
///
/// Cloning is cheap (an `Arc`); clones share the weights, the vocabulary, the projector and the cached KV
/// state. Implements [`TokenModel`], so `ambres_core::model::LocalVlm` runs the guided-decoding loop on it.
#[derive(Clone)]
pub struct LlamaCppModel {
    pub(crate) inner: Arc<Shared>,
}

/// What every clone and session of a model shares. Field order is drop order: cached contexts and the
/// projector refer to the model, so they go first.
pub(crate) struct Shared {
    /// The KV state left by the last finished session, reused by the next one.
    pub(crate) cache: Mutex<Option<Evaluated>>,
    /// The vision projector, when loaded. Encoding is not thread-safe, hence the lock.
    pub(crate) mtmd: Option<Mutex<MtmdContext>>,
    pub(crate) template: PromptTemplate,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) context_params: LlamaContextParams,
    pub(crate) context_size: u32,
    pub(crate) batch_size: u32,
    pub(crate) reuse_kv_cache: bool,
    /// LoRA adapters set on every context (freed by llama.cpp with the model).
    pub(crate) loras: Vec<LoadedLora>,
    pub(crate) name: String,
    pub(crate) model_path: PathBuf,
    pub(crate) model: Arc<LlamaModel>,
}

impl Shared {
    /// A fresh llama.cpp context for this model (allocates the KV cache), with the LoRA adapters set.
    pub(crate) fn new_context(&self) -> Result<ContextCell, Error> {
        let backend = shared_backend()?;
        let mut cell = ContextCell::try_new(Arc::clone(&self.model), |model| {
            model.new_context(backend, self.context_params.clone())
        })
        .map_err(|e| model_error("cannot create a llama.cpp context (out of memory?)", e))?;
        cell.with_dependent_mut(|_, context| lora::apply(&self.loras, context))?;
        Ok(cell)
    }
}

impl fmt::Debug for LlamaCppModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LlamaCppModel")
            .field("name", &self.inner.name)
            .field("path", &self.inner.model_path)
            .field("vision", &self.inner.mtmd.is_some())
            .field("context_size", &self.inner.context_size)
            .field("loras", &self.inner.loras)
            .finish_non_exhaustive()
    }
}

impl LlamaCppModel {
    /// A builder for the model at `path`.
    pub fn builder(path: impl Into<PathBuf>) -> LlamaCppBuilder {
        LlamaCppBuilder::new(path)
    }

    /// This model inside core's guided-decoding loop: a `Vlm` that answers chat requests, schemas and
    /// regexes enforced token by token, top log-probabilities on request.
    pub fn into_vlm(self) -> LocalVlm<LlamaCppModel> {
        LocalVlm::new(Arc::new(self))
    }

    /// Whether a projector is loaded (images accepted).
    pub fn has_vision(&self) -> bool {
        self.inner.mtmd.is_some()
    }

    /// The context size in tokens.
    pub fn context_size(&self) -> u32 {
        self.inner.context_size
    }

    /// The prompt text `messages` render to with this model's chat template (images as the media marker,
    /// [`media_marker_text`]), ending with the opening of the assistant's turn.
    ///
    /// # Errors
    /// [`Error::Config`] when the template cannot be applied or a text contains the media marker.
    pub fn render_prompt(&self, messages: &[Message]) -> Result<String, Error> {
        self.inner.template.render(&self.inner.model, messages)
    }

    /// Token ids of `text` by the model's own tokenizer (no BOS, special tokens as plain text).
    pub fn tokenize(&self, text: &str) -> Vec<u32> {
        self.inner
            .model
            .vocab()
            .tokenize(text.as_bytes(), false, false)
            .into_iter()
            .filter_map(|t| u32::try_from(t.0).ok())
            .collect()
    }

    /// Forgets the cached KV state, so the next session evaluates its prompt from scratch.
    pub fn clear_cache(&self) {
        if let Ok(mut cache) = self.inner.cache.lock() {
            *cache = None;
        }
    }
}

/// The text that stands for an image in rendered prompts.
pub fn media_marker_text() -> &'static str {
    media_marker()
}

impl TokenModel for LlamaCppModel {
    type Session = LlamaCppSession;

    fn name(&self) -> String {
        self.inner.name.clone()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities::default()
            .with_images(self.has_vision())
            .with_logprobs(true)
            .with_deterministic(true)
    }

    /// One: each session holds a llama.cpp context of `context_size` tokens running on every configured
    /// thread, and the model keeps one cached context for KV reuse, so concurrent sessions would only
    /// compete for the same cores and memory. `LocalVlm::with_max_concurrent` raises it.
    fn max_concurrent(&self) -> Option<usize> {
        Some(1)
    }

    fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.inner.vocabulary
    }

    fn start(&self, messages: &[Message]) -> Result<LlamaCppSession, Error> {
        LlamaCppSession::start(Arc::clone(&self.inner), messages)
    }

    /// [`LlamaCppModel::tokenize`]: the model's own tokenizer, so forced text is fast-forwarded; `None` when
    /// its tokens do not spell `text` byte for byte (a SentencePiece vocabulary that adds a space prefix).
    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        let ids = self.tokenize(text);
        self.inner.vocabulary.spells(&ids, text).then_some(ids)
    }
}
