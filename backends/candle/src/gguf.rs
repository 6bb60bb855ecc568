//! Reading GGUF files: the header and metadata, the architecture, and the tokenizer stored in the metadata.
//!
//! A byte-level BPE vocabulary in the metadata (`tokenizer.ggml.model = "gpt2"`: tokens, merges, token types)
//! is turned into a Hugging Face `tokenizer.json` document, so one description feeds both the `tokenizers`
//! crate (encoding prompts) and core's `Vocabulary` (the exact bytes of each token for the guide). The
//! pre-tokenizer follows the GGUF's `tokenizer.ggml.pre` with the splitting rules llama.cpp uses for it, so
//! both backends cut text the same way. SentencePiece vocabularies (`"llama"`) need the model's own
//! `tokenizer.json` ([`crate::CandleBuilder::with_tokenizer`]).

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use ambres_core::Error;
use candle_core::quantized::gguf_file::{Content, Value};
use serde_json::{Map, Value as Json, json};

/// One architecture's hyper-parameters in a GGUF's metadata (`{architecture}.{name}`), as the model modules
/// read them: a required key that is missing is an error naming it.
pub(crate) struct Hyperparameters<'a> {
    content: &'a Content,
    architecture: &'a str,
}

impl<'a> Hyperparameters<'a> {
    pub(crate) fn new(content: &'a Content, architecture: &'a str) -> Self {
        Hyperparameters {
            content,
            architecture,
        }
    }

    fn value(&self, name: &str) -> candle_core::Result<&'a Value> {
        let key = format!("{}.{name}", self.architecture);
        self.content
            .metadata
            .get(&key)
            .ok_or_else(|| candle_core::Error::Msg(format!("no `{key}` in the metadata")))
    }

    /// A required unsigned integer.
    pub(crate) fn usize(&self, name: &str) -> candle_core::Result<usize> {
        Ok(self.value(name)?.to_u32()? as usize)
    }

    /// A required float.
    pub(crate) fn f32(&self, name: &str) -> candle_core::Result<f32> {
        self.value(name)?.to_f32()
    }

    /// An optional float: `default` when absent; present, it must be a float.
    pub(crate) fn f32_or(&self, name: &str, default: f32) -> candle_core::Result<f32> {
        let key = format!("{}.{name}", self.architecture);
        match self.content.metadata.get(&key) {
            None => Ok(default),
            Some(v) => v
                .to_f32()
                .map_err(|e| candle_core::Error::Msg(format!("`{key}`: {e}"))),
        }
    }
}

/// The token embedding table and the output layer of a GGUF model: `output.weight` when the file has one (one
/// that is there but unreadable is an error), else the embedding table itself (tied: the same quantized
/// tensor, shared, not copied).
pub(crate) fn embeddings_and_output<R: std::io::Read + std::io::Seek>(
    content: &Content,
    reader: &mut R,
    device: &candle_core::Device,
) -> candle_core::Result<(candle_core::quantized::QMatMul, crate::kernels::QLinear)> {
    use crate::kernels::QLinear;
    let table = std::sync::Arc::new(content.tensor(reader, "token_embd.weight", device)?);
    let embeddings = candle_core::quantized::QMatMul::from_arc(table.clone())?;
    let output = if content.tensor_infos.contains_key("output.weight") {
        QLinear::from_qtensor(content.tensor(reader, "output.weight", device)?)?
    } else {
        QLinear::from_arc(table)?
    };
    Ok((embeddings, output))
}

/// A GGUF file whose header and metadata have been read (tensors not yet).
pub(crate) struct GgufFile<R = BufReader<File>> {
    pub(crate) path: PathBuf,
    pub(crate) content: Content,
    pub(crate) reader: R,
}

impl<R> std::fmt::Debug for GgufFile<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GgufFile")
            .field("path", &self.path)
            .field("tensors", &self.content.tensor_infos.len())
            .finish_non_exhaustive()
    }
}

impl GgufFile {
    /// Opens `path`: it must be a regular file starting with the `GGUF` magic with a readable header.
    pub(crate) fn open(path: &Path) -> Result<Self, Error> {
        let meta = std::fs::metadata(path)
            .map_err(|e| Error::model_file(path, format!("cannot read it: {e}")))?;
        if !meta.is_file() {
            return Err(Error::model_file(path, "not a regular file"));
        }
        let mut file = File::open(path)
            .map_err(|e| Error::model_file(path, format!("cannot open it: {e}")))?;
        let mut magic = [0u8; 4];
        if file.read_exact(&mut magic).is_err() || &magic != b"GGUF" {
            return Err(Error::model_file(
                path,
                "not a GGUF file (it does not start with the `GGUF` magic bytes)",
            ));
        }
        let mut reader = BufReader::new(
            File::open(path)
                .map_err(|e| Error::model_file(path, format!("cannot open it: {e}")))?,
        );
        let content = Content::read(&mut reader)
            .map_err(|e| Error::model_file(path, format!("unreadable GGUF header: {e}")))?;
        Ok(GgufFile {
            path: path.to_path_buf(),
            content,
            reader,
        })
    }
}

impl<R> GgufFile<R> {
    /// A string value of the metadata.
    pub(crate) fn string(&self, key: &str) -> Option<&str> {
        self.content
            .metadata
            .get(key)
            .and_then(|v| v.to_string().ok())
            .map(String::as_str)
    }

    /// An unsigned integer value of the metadata.
    pub(crate) fn u32(&self, key: &str) -> Option<u32> {
        self.content.metadata.get(key).and_then(|v| v.to_u32().ok())
    }

    /// A boolean value of the metadata.
    pub(crate) fn bool(&self, key: &str) -> Option<bool> {
        self.content
            .metadata
            .get(key)
            .and_then(|v| v.to_bool().ok())
    }

    /// `general.architecture`.
    pub(crate) fn architecture(&self) -> Result<&str, Error> {
        self.string("general.architecture").ok_or_else(|| {
            Error::model_file(
                &self.path,
                "the GGUF metadata has no `general.architecture`",
            )
        })
    }

    fn strings(&self, key: &str) -> Result<Vec<&str>, Error> {
        let values = self
            .content
            .metadata
            .get(key)
            .ok_or_else(|| {
                Error::model_file(&self.path, format!("the GGUF metadata has no `{key}`"))
            })?
            .to_vec()
            .map_err(|_| Error::model_file(&self.path, format!("`{key}` is not an array")))?;
        values
            .iter()
            .map(|v| {
                v.to_string().map(String::as_str).map_err(|_| {
                    Error::model_file(&self.path, format!("`{key}` holds a non-string"))
                })
            })
            .collect()
    }

    fn token_types(&self, n: usize) -> Result<Vec<i32>, Error> {
        let Some(values) = self.content.metadata.get("tokenizer.ggml.token_type") else {
            return Ok(vec![TOKEN_NORMAL; n]);
        };
        let values = values.to_vec().map_err(|_| {
            Error::model_file(&self.path, "`tokenizer.ggml.token_type` is not an array")
        })?;
        if values.len() != n {
            return Err(Error::model_file(
                &self.path,
                format!(
                    "`tokenizer.ggml.token_type` has {} entries for {n} tokens",
                    values.len()
                ),
            ));
        }
        values
            .iter()
            .map(|v| match v {
                Value::I32(t) => Ok(*t),
                Value::U32(t) => i32::try_from(*t).map_err(|_| ()),
                Value::I8(t) => Ok(i32::from(*t)),
                Value::U8(t) => Ok(i32::from(*t)),
                _ => Err(()),
            })
            .collect::<Result<Vec<_>, ()>>()
            .map_err(|()| {
                Error::model_file(
                    &self.path,
                    "`tokenizer.ggml.token_type` holds a non-integer",
                )
            })
    }

    /// The tokenizer of the metadata as a Hugging Face `tokenizer.json` document.
    ///
    /// Supported: byte-level BPE (`tokenizer.ggml.model = "gpt2"`) with the pre-tokenizers `default`/`gpt2`,
    /// `smollm`, `qwen2`, `llama-bpe`. Anything else is [`Error::Unsupported`] asking for a
    /// `tokenizer.json`.
    pub(crate) fn tokenizer_json(&self) -> Result<Json, Error> {
        let model = self.string("tokenizer.ggml.model").unwrap_or("");
        if model != "gpt2" {
            return Err(Error::unsupported(format!(
                "the GGUF's own tokenizer of type `{model}` ({}): only byte-level BPE (`gpt2`) vocabularies are \
                 read from GGUF metadata; pass the model's tokenizer.json (CandleBuilder::with_tokenizer, \
                 `--tokenizer`)",
                self.path.display()
            )));
        }
        let pre = self.string("tokenizer.ggml.pre").unwrap_or("default");
        let (pre_tokenizer, ignore_merges) = byte_level_pre_tokenizer(pre).ok_or_else(|| {
            Error::unsupported(format!(
                "the GGUF pre-tokenizer `{pre}` ({}); known: {}; pass the model's tokenizer.json \
                 (CandleBuilder::with_tokenizer, `--tokenizer`)",
                self.path.display(),
                KNOWN_PRE_TOKENIZERS.join(", ")
            ))
        })?;
        let tokens = self.strings("tokenizer.ggml.tokens")?;
        let merges = self.strings("tokenizer.ggml.merges")?;
        let types = self.token_types(tokens.len())?;
        let mut vocab = Map::with_capacity(tokens.len());
        let mut added = Vec::new();
        for (id, (&token, &kind)) in tokens.iter().zip(&types).enumerate() {
            match kind {
                TOKEN_CONTROL | TOKEN_USER_DEFINED => added.push(json!({
                    "id": id,
                    "content": token,
                    "single_word": false,
                    "lstrip": false,
                    "rstrip": false,
                    "normalized": false,
                    "special": kind == TOKEN_CONTROL,
                })),
                _ => {}
            }
            // Later duplicates of a piece would shadow earlier ids; the first id wins, as in llama.cpp.
            vocab.entry(token.to_owned()).or_insert(json!(id));
        }
        Ok(json!({
            "version": "1.0",
            "truncation": null,
            "padding": null,
            "added_tokens": added,
            "normalizer": null,
            "pre_tokenizer": pre_tokenizer,
            "post_processor": null,
            "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true, "use_regex": true},
            "model": {
                "type": "BPE",
                "dropout": null,
                "unk_token": null,
                "continuing_subword_prefix": null,
                "end_of_word_suffix": null,
                "fuse_unk": false,
                "byte_fallback": false,
                "ignore_merges": ignore_merges,
                "vocab": vocab,
                "merges": merges,
            },
        }))
    }
}

/// `llama_token_type` values (llama.cpp's `llama-vocab.h`).
const TOKEN_NORMAL: i32 = 1;
const TOKEN_CONTROL: i32 = 3;
const TOKEN_USER_DEFINED: i32 = 4;

/// The `tokenizer.ggml.pre` values [`GgufFile::tokenizer_json`] understands.
pub(crate) const KNOWN_PRE_TOKENIZERS: &[&str] =
    &["default", "gpt2", "smollm", "qwen2", "llama-bpe"];

/// GPT-2's split rule (what llama.cpp uses for `gpt2`, and after single digits for `smollm`).
const GPT2_SPLIT: &str =
    r"'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+";
/// Qwen2's split rule (single digits).
const QWEN2_SPLIT: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";
/// Llama 3's split rule (digits in groups of up to three).
const LLAMA3_SPLIT: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}{1,3}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

/// The `tokenizers` pre-tokenizer for a GGUF `tokenizer.ggml.pre`, and whether BPE merges are skipped for
/// words that are whole tokens (Llama 3).
fn byte_level_pre_tokenizer(pre: &str) -> Option<(Json, bool)> {
    let byte_level = |use_regex: bool| json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": use_regex});
    let split = |rule: &str| json!({"type": "Split", "pattern": {"Regex": rule}, "behavior": "Isolated", "invert": false});
    Some(match pre {
        "default" | "gpt2" => (
            json!({"type": "Sequence", "pretokenizers": [split(GPT2_SPLIT), byte_level(false)]}),
            false,
        ),
        "smollm" => (
            json!({"type": "Sequence", "pretokenizers": [
                {"type": "Digits", "individual_digits": true},
                split(GPT2_SPLIT),
                byte_level(false),
            ]}),
            false,
        ),
        "qwen2" => (
            json!({"type": "Sequence", "pretokenizers": [split(QWEN2_SPLIT), byte_level(false)]}),
            false,
        ),
        "llama-bpe" => (
            json!({"type": "Sequence", "pretokenizers": [split(LLAMA3_SPLIT), byte_level(false)]}),
            true,
        ),
        _ => return None,
    })
}
