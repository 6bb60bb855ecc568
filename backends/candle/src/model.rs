//! The loaded text model ([`CandleModel`]) and its builder ([`CandleBuilder`]).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{Capabilities, ChatTemplate, LocalVlm, Message, TokenModel};
use candle_core::Device;
use tokenizers::Tokenizer;

use crate::gguf::GgufFile;
use crate::lora::LoraAdapter;
use crate::runtime::Snapshots;
use crate::session::CandleSession;
use crate::text::{SUPPORTED_ARCHITECTURES, TextWeights};

/// Default context size in tokens (prompt plus generated text).
pub const DEFAULT_CONTEXT_SIZE: usize = 4096;
/// Default batch size (tokens per forward pass while evaluating a prompt).
pub const DEFAULT_BATCH_SIZE: usize = 512;

/// The longest sequence candle-transformers' quantized llama can position (its rotary table).
const LLAMA_MAX_POSITIONS: usize = 4096;

/// Loads a GGUF text model with candle.
///
/// Every setting has a documented default; [`CandleBuilder::build`] validates them all at once and checks
/// the files before loading.
///
/// ```no_run
/// use ambres_candle::CandleBuilder;
///
/// let model = CandleBuilder::new("SmolLM2-135M-Instruct.Q4_1.gguf").with_context_size(2048).build()?;
/// # Ok::<(), ambres_core::Error>(())
/// ```
#[derive(Clone, Debug)]
#[must_use]
pub struct CandleBuilder {
    model: PathBuf,
    tokenizer: Option<PathBuf>,
    chat_template: Option<String>,
    context_size: usize,
    batch_size: usize,
    reuse_kv_cache: bool,
    cut_kv_cache: bool,
    device: Device,
    lora: Option<PathBuf>,
}

impl CandleBuilder {
    /// A builder for the GGUF model at `model`.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        CandleBuilder {
            model: model.into(),
            tokenizer: None,
            chat_template: None,
            context_size: DEFAULT_CONTEXT_SIZE,
            batch_size: DEFAULT_BATCH_SIZE,
            reuse_kv_cache: true,
            cut_kv_cache: false,
            device: Device::Cpu,
            lora: None,
        }
    }

    /// A PEFT LoRA adapter folder (`adapter_config.json` + `adapter_model.safetensors`), merged into the
    /// weights at load (see the crate docs for what is supported). Default: none.
    pub fn with_lora(mut self, dir: impl Into<PathBuf>) -> Self {
        self.lora = Some(dir.into());
        self
    }

    /// The model's Hugging Face `tokenizer.json`. Default: the byte-level BPE vocabulary in the GGUF metadata
    /// (SentencePiece GGUFs such as Gemma's need this). A `tokenizer_config.json` (its `chat_template`) or
    /// `chat_template.jinja` beside it is used when the GGUF has no template.
    pub fn with_tokenizer(mut self, path: impl Into<PathBuf>) -> Self {
        self.tokenizer = Some(path.into());
        self
    }

    /// Overrides the chat template with a Jinja text. Default: the GGUF's `tokenizer.chat_template`, else the
    /// template beside the tokenizer file.
    pub fn with_chat_template(mut self, template: impl Into<String>) -> Self {
        self.chat_template = Some(template.into());
        self
    }

    /// Context size in tokens. Default [`DEFAULT_CONTEXT_SIZE`]; capped by what the architecture's module
    /// can position (4,096 for the llama family, the GGUF's `context_length` for the others).
    pub fn with_context_size(mut self, tokens: usize) -> Self {
        self.context_size = tokens;
        self
    }

    /// Tokens per forward pass while evaluating a prompt or a batch of forced tokens
    /// (`TokenSession::accept_many`). Default [`DEFAULT_BATCH_SIZE`].
    ///
    /// candle is not batch-invariant: a sequence evaluated in batches gives logits that differ from the
    /// same sequence evaluated one token at a time by float noise (up to about 1 on logits of magnitude
    /// 10–20 on SmolLM2 and Gemma 3). candle picks its kernels by the number of rows: on x86 with AVX-512
    /// VNNI, Q6_K weights go through repacked tiles for several rows and a compact product for one, and Q4_K
    /// through AMX tiles from 32 rows; SmolLM2's Q4_1 product is the same for every row, so there the
    /// difference must come from the F32 parts (attention), not located yet. 8-bit activation quantization
    /// can turn a last-bit difference into a different rounding. A batch size of 1 makes every evaluation the
    /// one-token path, so results do not depend on how a sequence was split (prompt evaluation is then
    /// slower).
    pub fn with_batch_size(mut self, tokens: usize) -> Self {
        self.batch_size = tokens;
        self
    }

    /// Whether a new session continues from a sequence an earlier session evaluated when that sequence is a
    /// prefix of its prompt (the turns of one dialogue). Default `true`.
    pub fn with_reuse_kv_cache(mut self, reuse: bool) -> Self {
        self.reuse_kv_cache = reuse;
        self
    }

    /// Whether a session may also start from a kept sequence that shares only a prefix with its prompt,
    /// cutting the KV cache back to the longest common prefix less the prompt's last token, as llama.cpp
    /// keeps its context (this crate's llama and Gemma 3 modules; candle-transformers' modules cannot cut
    /// and continue whole kept sequences only). Default `false`.
    ///
    /// With it, a session evaluates the same positions in the same batches as the llama.cpp backend (the
    /// parity bench and tests set it: on a CPU where both run ggml's arithmetic the logits are then the
    /// same bit for bit) and dialogues that share a beginning reuse more of it. Without it, a prompt is
    /// evaluated fresh or after a kept sequence that is all its prefix, and a prompt equal to a kept one
    /// takes that one's logits. The products round differently by batch, so with cutting a prompt's
    /// logits can differ in their last bits with what other sessions kept: the model then does not claim
    /// determinism (`Capabilities::deterministic`), unless the batch size is 1.
    pub fn with_cut_kv_cache(mut self, cut: bool) -> Self {
        self.cut_kv_cache = cut;
        self
    }

    /// The device to run on. Default the CPU; CUDA and Metal need the crate features `cuda` / `metal`.
    pub fn with_device(mut self, device: Device) -> Self {
        self.device = device;
        self
    }

    /// Loads the model. Slow (it reads the weights): load once and share the [`CandleModel`] (a cheap clone).
    ///
    /// # Errors
    /// [`Error::Config`] for invalid settings or a chat template that cannot render; [`Error::ModelFile`]
    /// for a missing or unreadable file, a file that is not GGUF, missing tensors; [`Error::Unsupported`]
    /// for an architecture this backend does not load (the message names those it does) or a GGUF
    /// tokenizer that needs a `tokenizer.json`; [`Error::Vocabulary`] for a tokenizer without EOS.
    pub fn build(self) -> Result<CandleModel, Error> {
        if self.context_size < 2 {
            return Err(Error::config("context_size must be at least 2"));
        }
        if self.batch_size == 0 {
            return Err(Error::config("batch_size must be at least 1"));
        }
        let file = GgufFile::open(&self.model)?;
        let arch = file.architecture()?.to_owned();
        if !SUPPORTED_ARCHITECTURES.contains(&arch.as_str()) {
            return Err(Error::unsupported(format!(
                "GGUF architecture `{arch}` ({}): the candle backend loads {}",
                self.model.display(),
                SUPPORTED_ARCHITECTURES.join(", ")
            )));
        }
        let tokenizer_json = match &self.tokenizer {
            Some(path) => std::fs::read(path).map_err(|e| Error::io(path, e))?,
            None => serde_json::to_vec(&file.tokenizer_json()?)
                .map_err(|e| Error::model_file(&self.model, format!("tokenizer metadata: {e}")))?,
        };
        let tokenizer_origin = self.tokenizer.as_deref().unwrap_or(&self.model);
        let tokenizer = Tokenizer::from_bytes(&tokenizer_json).map_err(|e| {
            Error::model_file(
                tokenizer_origin,
                format!("the tokenizers crate cannot read the tokenizer: {e}"),
            )
        })?;
        let vocabulary = Vocabulary::from_tokenizer_json(&tokenizer_json)?;
        let token_text = |key: &str| {
            file.u32(key)
                .and_then(|id| tokenizer.id_to_token(id))
                .unwrap_or_default()
        };
        let bos_text = token_text("tokenizer.ggml.bos_token_id");
        let eos_text = token_text("tokenizer.ggml.eos_token_id");
        let bos = file
            .bool("tokenizer.ggml.add_bos_token")
            .unwrap_or(false)
            .then(|| file.u32("tokenizer.ggml.bos_token_id"))
            .flatten();
        let (source, origin) = template_source(&self, &file)?;
        let template = ChatTemplate::new(&source, &bos_text, &eos_text, origin)?;
        let context_size = self.context_size.min(match arch.as_str() {
            "llama" => LLAMA_MAX_POSITIONS,
            _ => file
                .u32(&format!("{arch}.context_length"))
                .map_or(usize::MAX, |n| n as usize),
        });
        let name = file
            .string("general.name")
            .filter(|n| !n.trim().is_empty())
            .map(str::to_owned)
            .or_else(|| {
                self.model
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
            })
            .unwrap_or_else(|| arch.clone());
        let weights = match &self.lora {
            Some(dir) => TextWeights::load(
                LoraAdapter::open(dir)?.merge(file)?,
                context_size,
                &self.device,
            )?,
            None => TextWeights::load(file, context_size, &self.device)?,
        };
        Ok(CandleModel {
            inner: Arc::new(Shared {
                snapshots: Snapshots::new(self.reuse_kv_cache),
                pristine: weights,
                plain_tokenizer: {
                    let mut plain = tokenizer.clone();
                    plain.set_encode_special_tokens(true);
                    plain
                },
                tokenizer,
                vocabulary: Arc::new(vocabulary),
                template,
                bos,
                context_size,
                batch_size: self.batch_size,
                cut_kv_cache: self.cut_kv_cache && self.reuse_kv_cache,
                device: self.device,
                name: format!("candle:{name}"),
                model_path: self.model,
            }),
        })
    }
}

/// Where the chat template comes from: the override, the GGUF, or the files beside the tokenizer.
fn template_source(builder: &CandleBuilder, file: &GgufFile) -> Result<(String, String), Error> {
    if let Some(text) = &builder.chat_template {
        return Ok((text.clone(), "override".into()));
    }
    if let Some(text) = file.string("tokenizer.chat_template") {
        return Ok((text.to_owned(), "GGUF metadata".into()));
    }
    if let Some(dir) = builder.tokenizer.as_deref().and_then(Path::parent)
        && let Some(found) = ChatTemplate::source_in_folder(dir)?
    {
        return Ok(found);
    }
    Err(Error::config(format!(
        "{} has no chat template (no `tokenizer.chat_template` in the GGUF, no chat_template.jinja or \
         tokenizer_config.json beside the tokenizer); set one with CandleBuilder::with_chat_template",
        builder.model.display()
    )))
}

/// A GGUF text model loaded with candle, ready to start sessions.
///
/// Cloning is cheap (an `Arc`); clones share the weights, the vocabulary and the kept sequences. Implements
/// [`TokenModel`], so `ambres_core::model::LocalVlm` runs the guided-decoding loop on it.
#[derive(Clone)]
pub struct CandleModel {
    pub(crate) inner: Arc<Shared>,
}

/// What every clone and session of a model shares.
pub(crate) struct Shared {
    /// Sequences evaluated by earlier sessions (none kept without KV-cache reuse).
    pub(crate) snapshots: Snapshots<TextWeights>,
    /// The weights with an empty KV cache.
    pub(crate) pristine: TextWeights,
    pub(crate) tokenizer: Tokenizer,
    /// The same tokenizer reading special-token texts as plain text ([`TokenModel::encode`]).
    pub(crate) plain_tokenizer: Tokenizer,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) template: ChatTemplate,
    /// The BOS id when the model wants one at the start of every prompt.
    pub(crate) bos: Option<u32>,
    pub(crate) context_size: usize,
    pub(crate) batch_size: usize,
    /// Sessions cut a kept sequence's KV cache to the longest common prefix ([`CandleBuilder::with_cut_kv_cache`]).
    pub(crate) cut_kv_cache: bool,
    pub(crate) device: Device,
    pub(crate) name: String,
    pub(crate) model_path: PathBuf,
}

impl fmt::Debug for CandleModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CandleModel")
            .field("name", &self.inner.name)
            .field("path", &self.inner.model_path)
            .field("context_size", &self.inner.context_size)
            .finish_non_exhaustive()
    }
}

impl CandleModel {
    /// A builder for the model at `path`.
    pub fn builder(path: impl Into<PathBuf>) -> CandleBuilder {
        CandleBuilder::new(path)
    }

    /// This model inside core's guided-decoding loop: a `Vlm` that answers chat requests.
    pub fn into_vlm(self) -> LocalVlm<CandleModel> {
        LocalVlm::new(Arc::new(self))
    }

    /// The context size in tokens (after the architecture's cap).
    pub fn context_size(&self) -> usize {
        self.inner.context_size
    }

    /// The prompt text `messages` render to with this model's chat template, ending with the opening of the
    /// assistant's turn.
    ///
    /// # Errors
    /// [`Error::Config`] when the template fails; [`Error::Unsupported`] for images (text-only model).
    pub fn render_prompt(&self, messages: &[Message]) -> Result<String, Error> {
        self.inner.template.render(messages, None)
    }

    /// Token ids of `text` by the model's tokenizer (special-token texts such as `<|im_start|>` become their
    /// ids; no BOS added).
    ///
    /// # Errors
    /// [`Error::Model`] when the tokenizer fails.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, Error> {
        self.inner.tokenize(text)
    }

    /// Forgets the kept sequences, so the next session evaluates its prompt from scratch.
    pub fn clear_cache(&self) {
        self.inner.snapshots.clear();
    }
}

impl Shared {
    pub(crate) fn tokenize(&self, text: &str) -> Result<Vec<u32>, Error> {
        self.tokenizer
            .encode(text, false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| {
                Error::model(
                    crate::runtime::BACKEND,
                    format!("the tokenizer failed: {e}"),
                )
            })
    }
}

impl TokenModel for CandleModel {
    type Session = CandleSession;

    fn name(&self) -> String {
        self.inner.name.clone()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities::default()
            .with_logprobs(true)
            .with_deterministic(!self.inner.cut_kv_cache || self.inner.batch_size == 1)
    }

    fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.inner.vocabulary
    }

    fn start(&self, messages: &[Message]) -> Result<CandleSession, Error> {
        CandleSession::start(Arc::clone(&self.inner), messages)
    }

    /// The model's tokenizer with special-token texts as plain text (no BOS), so `LocalVlm` fast-forwards
    /// forced text through [`TokenSession::accept_many`](ambres_core::model::TokenSession::accept_many).
    /// `None` when the tokenizer fails on `text` or its tokens do not spell `text` byte for byte (a
    /// SentencePiece normalizer that prepends `▁` turns `{"` into `▁{`, a space the constraint never forced):
    /// the text is then generated token by token.
    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        encode_exactly(&self.inner.plain_tokenizer, &self.inner.vocabulary, text)
    }
}

/// `tokenizer`'s ids for `text` when they spell it in `vocabulary`, else `None`.
fn encode_exactly(tokenizer: &Tokenizer, vocabulary: &Vocabulary, text: &str) -> Option<Vec<u32>> {
    let ids = tokenizer.encode(text, false).ok()?.get_ids().to_vec();
    vocabulary.spells(&ids, text).then_some(ids)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A SentencePiece-style BPE tokenizer whose normalizer prepends `▁` (as Llama 2's does).
    fn prepending_tokenizer(prepend: bool) -> Vec<u8> {
        let mut normalizers = vec![serde_json::json!({
            "type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"
        })];
        if prepend {
            normalizers.insert(
                0,
                serde_json::json!({"type": "Prepend", "prepend": "\u{2581}"}),
            );
        }
        serde_json::to_vec(&serde_json::json!({
            "version": "1.0",
            "added_tokens": [
                {"id": 0, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false,
                 "normalized": false, "special": true}
            ],
            "normalizer": {"type": "Sequence", "normalizers": normalizers},
            "pre_tokenizer": null,
            "post_processor": null,
            "decoder": {"type": "Sequence", "decoders": [
                {"type": "Replace", "pattern": {"String": "\u{2581}"}, "content": " "}
            ]},
            "model": {
                "type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
                "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false,
                "vocab": {"</s>": 0, "\u{2581}": 1, "{": 2, "\"": 3, "\u{2581}{": 4, "a": 5},
                "merges": ["\u{2581} {"]
            }
        }))
        .unwrap()
    }

    #[test]
    fn encode_refuses_tokens_that_do_not_spell_the_text() {
        for prepend in [false, true] {
            let json = prepending_tokenizer(prepend);
            let tokenizer = Tokenizer::from_bytes(&json).unwrap();
            let vocabulary = Vocabulary::from_tokenizer_json(&json).unwrap();
            let ids = tokenizer.encode("{\"", false).unwrap().get_ids().to_vec();
            let encoded = encode_exactly(&tokenizer, &vocabulary, "{\"");
            if prepend {
                assert_eq!(ids, [4, 3], "the tokenizer inserts `▁`");
                assert_eq!(encoded, None, "the tokens spell a space before the brace");
            } else {
                assert_eq!(encoded, Some(vec![2, 3]));
            }
        }
    }
}
