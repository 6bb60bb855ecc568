//! Token id → the exact bytes it emits, and the end-of-sequence ids.
//!
//! Sources: a plain list (what a backend knows), a Hugging Face `tokenizer.json` (byte-level BPE and
//! SentencePiece-style vocabularies), or tiktoken rank files.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use base64::Engine;
use serde_json::Value;

use super::trie::VocabularyTries;
use crate::error::{Error, Result};

/// Names of special tokens taken as end-of-sequence by [`Vocabulary::from_tokenizer_json`].
///
/// A `tokenizer.json` does not say which token ends a reply (that lives in `tokenizer_config.json` and
/// `generation_config.json`), so every *special* added token whose content is one of these is an EOS id.
pub const EOS_TOKEN_NAMES: &[&str] = &[
    "</s>",
    "<eos>",
    "<|endoftext|>",
    "<|im_end|>",
    "<|end_of_text|>",
    "<|eot_id|>",
    "<|eom_id|>",
    "<end_of_turn>",
    "<|end|>",
    "<|return|>",
    "<|end_of_turn|>",
];

/// A model vocabulary: the exact bytes each token id emits, and the end-of-sequence ids.
///
/// EOS ids are never text. Ids without text (special and control tokens, gaps) are `None` and never
/// allowed by a guide. Cheap to share behind `Arc`; the token trie used to build indexes is computed once,
/// on first use (about 100 ms for Qwen3's 151k tokens in a release build) and shared by clones.
#[derive(Clone)]
pub struct Vocabulary {
    data: Vec<u8>,
    /// `(start, end)` into `data`, or `(u32::MAX, 0)` for an id without text.
    spans: Vec<(u32, u32)>,
    eos: Vec<u32>,
    strip_leading_space: bool,
    fingerprint: u64,
    tries: Arc<OnceLock<VocabularyTries>>,
}

const NO_TEXT: (u32, u32) = (u32::MAX, 0);

impl std::fmt::Debug for Vocabulary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vocabulary")
            .field("len", &self.len())
            .field("eos", &self.eos)
            .field("strip_leading_space", &self.strip_leading_space)
            .field("fingerprint", &format_args!("{:016x}", self.fingerprint))
            .finish()
    }
}

impl PartialEq for Vocabulary {
    fn eq(&self, other: &Self) -> bool {
        self.fingerprint == other.fingerprint
            && self.eos == other.eos
            && self.strip_leading_space == other.strip_leading_space
            && self.len() == other.len()
            && (0..self.len() as u32).all(|id| self.token_bytes(id) == other.token_bytes(id))
    }
}

impl Eq for Vocabulary {}

impl Vocabulary {
    /// A vocabulary from a list: entry `id` is the bytes token `id` emits, `None` for ids without text.
    ///
    /// `eos` must be non-empty and in range; EOS entries are treated as non-text whatever bytes they carry.
    /// A token with empty text (`Some(vec![])`) is kept but never allowed by a guide (it could repeat forever).
    /// Errors ([`Error::Vocabulary`]): no EOS id, an EOS id out of range, more than `u32::MAX - 1` ids, a
    /// token longer than 65,535 bytes.
    pub fn new(tokens: Vec<Option<Vec<u8>>>, eos: Vec<u32>) -> Result<Self> {
        if tokens.len() >= u32::MAX as usize {
            return Err(vocab_error(format!(
                "{} token ids is too many",
                tokens.len()
            )));
        }
        if eos.is_empty() {
            return Err(vocab_error(
                "no end-of-sequence id: a guide could never finish",
            ));
        }
        if let Some(&bad) = eos.iter().find(|&&id| id as usize >= tokens.len()) {
            return Err(vocab_error(format!(
                "EOS id {bad} is out of range for {} tokens",
                tokens.len()
            )));
        }
        let mut eos = eos;
        eos.sort_unstable();
        eos.dedup();
        let mut data = Vec::new();
        let mut spans = Vec::with_capacity(tokens.len());
        for (id, token) in tokens.into_iter().enumerate() {
            match token {
                Some(bytes) if eos.binary_search(&(id as u32)).is_err() => {
                    if bytes.len() > u16::MAX as usize {
                        return Err(vocab_error(format!(
                            "token {id} is {} bytes long (at most 65535)",
                            bytes.len()
                        )));
                    }
                    let start = data.len();
                    data.extend_from_slice(&bytes);
                    if data.len() >= u32::MAX as usize {
                        return Err(vocab_error("token texts exceed 4 GiB"));
                    }
                    spans.push((start as u32, data.len() as u32));
                }
                _ => spans.push(NO_TEXT),
            }
        }
        let mut vocabulary = Vocabulary {
            data,
            spans,
            eos,
            strip_leading_space: false,
            fingerprint: 0,
            tries: Arc::new(OnceLock::new()),
        };
        vocabulary.fingerprint = vocabulary.compute_fingerprint();
        Ok(vocabulary)
    }

    /// The built-in byte-level vocabulary: ids 0–255 are the single bytes, id 256 is EOS.
    pub fn byte_level() -> Self {
        let mut tokens: Vec<Option<Vec<u8>>> = (0..=255u8).map(|b| Some(vec![b])).collect();
        tokens.push(None);
        Vocabulary::new(tokens, vec![256]).expect("the byte-level vocabulary is valid")
    }

    /// Reads a Hugging Face `tokenizer.json`.
    ///
    /// - Byte-level BPE (GPT-2, Llama 3, Qwen2/Qwen3: a `ByteLevel` pre-tokenizer or decoder): each
    ///   character of a token maps back to one byte through GPT-2's byte↔unicode table.
    /// - SentencePiece style (Mistral, Llama 2, Gemma: a decoder that replaces `▁` with a space, or
    ///   `byte_fallback`): `▁` is a space and `<0xNN>` is the byte `NN`; everything else is its UTF-8.
    /// - Added tokens marked `special` (`<|im_end|>`, `<s>`, …) have no text; other added tokens emit their
    ///   content (with `▁` read as a space in SentencePiece-style vocabularies).
    /// - EOS ids: the special added tokens named in [`EOS_TOKEN_NAMES`]; none found is an error (use
    ///   [`Vocabulary::with_eos`] on a vocabulary built another way to choose them yourself).
    /// - When the decoder strips one leading space (`Strip` with `start ≥ 1`, or a `Metaspace` decoder that
    ///   prepends), [`Vocabulary::strips_leading_space`] is set: the tokenizer prepends `▁` to the text it
    ///   encodes, and the guide therefore reads the first token without its leading space.
    ///
    /// Model types other than BPE and Unigram, and decoders that are neither byte-level nor
    /// SentencePiece-like, are refused with [`Error::Vocabulary`]; build such a vocabulary from the
    /// backend's own token list with [`Vocabulary::new`].
    pub fn from_tokenizer_json(bytes: &[u8]) -> Result<Self> {
        let json: Value = serde_json::from_slice(bytes)
            .map_err(|err| vocab_error(format!("tokenizer.json is not JSON: {err}")))?;
        let model = json
            .get("model")
            .ok_or_else(|| vocab_error("tokenizer.json has no `model`"))?;
        let model_type = model.get("type").and_then(Value::as_str).unwrap_or("");
        let mut pieces: Vec<(u32, String)> = Vec::new();
        match model_type {
            "BPE" => {
                let vocab = model
                    .get("vocab")
                    .and_then(Value::as_object)
                    .ok_or_else(|| vocab_error("BPE model without a `vocab` object"))?;
                for (piece, id) in vocab {
                    let id = id
                        .as_u64()
                        .filter(|&id| id < u32::MAX as u64)
                        .ok_or_else(|| vocab_error(format!("token {piece:?} has no valid id")))?;
                    pieces.push((id as u32, piece.clone()));
                }
            }
            "Unigram" => {
                let vocab = model
                    .get("vocab")
                    .and_then(Value::as_array)
                    .ok_or_else(|| vocab_error("Unigram model without a `vocab` list"))?;
                for (id, entry) in vocab.iter().enumerate() {
                    let piece = entry
                        .get(0)
                        .and_then(Value::as_str)
                        .ok_or_else(|| vocab_error(format!("Unigram entry {id} is malformed")))?;
                    pieces.push((id as u32, piece.to_string()));
                }
            }
            other => {
                return Err(vocab_error(format!(
                    "tokenizer model type `{other}` is not supported (BPE and Unigram are)"
                )));
            }
        }
        let byte_level = has_component(&json["pre_tokenizer"], "ByteLevel")
            || has_component(&json["decoder"], "ByteLevel");
        let byte_fallback = model
            .get("byte_fallback")
            .and_then(Value::as_bool)
            .unwrap_or(false)
            || has_component(&json["decoder"], "ByteFallback");
        let sentencepiece = byte_fallback
            || has_component(&json["decoder"], "Metaspace")
            || has_replace(&json["decoder"], "\u{2581}", " ");
        if !byte_level && !sentencepiece {
            return Err(vocab_error(
                "the tokenizer's decoding is neither byte-level nor SentencePiece-style, so the \
                 bytes its tokens emit cannot be derived from tokenizer.json",
            ));
        }
        let strip_leading_space = !byte_level && strips_leading_space(&json["decoder"]);

        let added: Vec<&Value> = json
            .get("added_tokens")
            .and_then(Value::as_array)
            .map(|list| list.iter().collect())
            .unwrap_or_default();
        let mut len = pieces
            .iter()
            .map(|(id, _)| *id as usize + 1)
            .max()
            .unwrap_or(0);
        for token in &added {
            if let Some(id) = token.get("id").and_then(Value::as_u64) {
                if id >= u32::MAX as u64 - 1 {
                    return Err(vocab_error(format!("added token id {id} is too large")));
                }
                len = len.max(id as usize + 1);
            }
        }
        let mut tokens: Vec<Option<Vec<u8>>> = vec![None; len];
        let inverse = byte_level.then(byte_level_inverse);
        for (id, piece) in &pieces {
            tokens[*id as usize] = match &inverse {
                Some(table) => piece
                    .chars()
                    .map(|c| table.get(&c).copied())
                    .collect::<Option<Vec<u8>>>(),
                None => Some(sentencepiece_bytes(piece, byte_fallback)),
            };
        }
        let mut eos = Vec::new();
        for token in &added {
            let (Some(id), Some(content)) = (
                token.get("id").and_then(Value::as_u64),
                token.get("content").and_then(Value::as_str),
            ) else {
                return Err(vocab_error("an added token lacks `id` or `content`"));
            };
            let special = token
                .get("special")
                .and_then(Value::as_bool)
                .unwrap_or(false);
            if special {
                tokens[id as usize] = None;
                if EOS_TOKEN_NAMES.contains(&content) {
                    eos.push(id as u32);
                }
            } else if byte_level {
                tokens[id as usize] = Some(content.as_bytes().to_vec());
            } else {
                // The decoder's `▁` → space replacement applies to added tokens too (Gemma's runs of `▁`).
                tokens[id as usize] = Some(sentencepiece_bytes(content, false));
            }
        }
        if eos.is_empty() {
            return Err(vocab_error(format!(
                "no end-of-sequence token among the special added tokens (looked for {})",
                EOS_TOKEN_NAMES.join(" ")
            )));
        }
        let mut vocabulary = Vocabulary::new(tokens, eos)?;
        vocabulary.strip_leading_space = strip_leading_space;
        vocabulary.fingerprint = vocabulary.compute_fingerprint();
        Ok(vocabulary)
    }

    /// [`Vocabulary::from_tokenizer_json`] on a file.
    pub fn from_tokenizer_json_path(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|err| Error::io(path, err))?;
        Self::from_tokenizer_json(&bytes)
    }

    /// Reads a tiktoken rank file (`BASE64 RANK` per line, e.g. `cl100k_base.tiktoken`).
    ///
    /// Rank `r` is token id `r`. Special tokens are not in rank files: pass the EOS ids (for cl100k,
    /// `<|endoftext|>` is 100257); the vocabulary grows to cover them, and ids between the last rank and
    /// them have no text. Malformed lines, duplicate ranks and an empty EOS list are [`Error::Vocabulary`].
    pub fn from_tiktoken(ranks: &str, eos: &[u32]) -> Result<Self> {
        let mut tokens: Vec<Option<Vec<u8>>> = Vec::new();
        for (number, line) in ranks.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let bad = || {
                vocab_error(format!(
                    "tiktoken line {} is malformed: {line:?}",
                    number + 1
                ))
            };
            let (encoded, rank) = line.split_once(' ').ok_or_else(bad)?;
            let rank: u32 = rank.trim().parse().map_err(|_| bad())?;
            if rank >= u32::MAX - 1 {
                return Err(bad());
            }
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(encoded)
                .map_err(|_| bad())?;
            let at = rank as usize;
            if tokens.len() <= at {
                tokens.resize(at + 1, None);
            }
            if tokens[at].is_some() {
                return Err(vocab_error(format!("tiktoken rank {rank} appears twice")));
            }
            tokens[at] = Some(bytes);
        }
        if let Some(&top) = eos.iter().max()
            && tokens.len() <= top as usize
        {
            tokens.resize(top as usize + 1, None);
        }
        Vocabulary::new(tokens, eos.to_vec())
    }

    /// The same vocabulary with other EOS ids (same rules as [`Vocabulary::new`]).
    pub fn with_eos(self, eos: Vec<u32>) -> Result<Self> {
        let strip = self.strip_leading_space;
        let tokens = (0..self.len() as u32)
            .map(|id| self.token_bytes(id).map(<[u8]>::to_vec))
            .collect();
        let mut vocabulary = Vocabulary::new(tokens, eos)?;
        vocabulary.strip_leading_space = strip;
        vocabulary.fingerprint = vocabulary.compute_fingerprint();
        Ok(vocabulary)
    }

    /// The same vocabulary, with the first token of a reply read without one leading space (or not).
    ///
    /// This is what SentencePiece tokenizers with a prepended `▁` do when they decode.
    pub fn with_strip_leading_space(mut self, yes: bool) -> Self {
        self.strip_leading_space = yes;
        self.fingerprint = self.compute_fingerprint();
        self
    }

    /// Number of token ids (the length of a logit vector).
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    /// Whether there are no ids at all (never true for a valid vocabulary: it has an EOS id).
    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// The bytes token `id` emits; `None` for EOS, special and unknown ids.
    #[inline]
    pub fn token_bytes(&self, id: u32) -> Option<&[u8]> {
        let &(start, end) = self.spans.get(id as usize)?;
        if start == u32::MAX {
            return None;
        }
        Some(&self.data[start as usize..end as usize])
    }

    /// Whether the bytes of `ids` are exactly `text`: what [`TokenModel::encode`](crate::model::TokenModel::encode)
    /// must check of a tokenizer's output before handing it over (a normalizer that prepends `▁`, or a
    /// special or unknown id, spells something else). Cost: one comparison per byte of `text`.
    pub fn spells(&self, ids: &[u32], text: &str) -> bool {
        let mut rest = text.as_bytes();
        for &id in ids {
            match self
                .token_bytes(id)
                .and_then(|bytes| rest.strip_prefix(bytes))
            {
                Some(tail) => rest = tail,
                None => return false,
            }
        }
        rest.is_empty()
    }

    /// The end-of-sequence ids, sorted.
    pub fn eos_ids(&self) -> &[u32] {
        &self.eos
    }

    /// Whether `id` ends a sequence.
    #[inline]
    pub fn is_eos(&self, id: u32) -> bool {
        self.eos.contains(&id)
    }

    /// Whether the first token of a reply is read without one leading space (see
    /// [`Vocabulary::from_tokenizer_json`]).
    pub fn strips_leading_space(&self) -> bool {
        self.strip_leading_space
    }

    /// The text a token sequence stands for, as a guide reads it: token bytes concatenated, EOS and
    /// non-text ids skipped, one leading space dropped when [`Vocabulary::strips_leading_space`].
    pub fn decode(&self, ids: &[u32]) -> Vec<u8> {
        let mut text = Vec::new();
        for &id in ids {
            if let Some(bytes) = self.token_bytes(id) {
                text.extend_from_slice(bytes);
            }
        }
        if self.strip_leading_space && text.first() == Some(&b' ') {
            text.remove(0);
        }
        text
    }

    /// A 64-bit digest of the ids, their bytes, the EOS ids and the leading-space rule (FNV-1a; stable
    /// across processes and releases). Used as the compile cache key.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// The token tries, built on first use and shared by clones.
    pub(crate) fn tries(&self) -> &VocabularyTries {
        self.tries.get_or_init(|| VocabularyTries::new(self))
    }

    fn compute_fingerprint(&self) -> u64 {
        let mut hash = Fnv::new();
        hash.write(&(self.spans.len() as u64).to_le_bytes());
        for id in 0..self.len() as u32 {
            match self.token_bytes(id) {
                Some(bytes) => {
                    hash.write(&(bytes.len() as u64).to_le_bytes());
                    hash.write(bytes);
                }
                None => hash.write(&u64::MAX.to_le_bytes()),
            }
        }
        for &id in &self.eos {
            hash.write(&id.to_le_bytes());
        }
        hash.write(&[self.strip_leading_space as u8]);
        hash.0
    }
}

struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &byte in bytes {
            self.0 ^= byte as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

fn vocab_error(reason: impl Into<String>) -> Error {
    Error::Vocabulary {
        reason: reason.into(),
    }
}

/// Whether a tokenizer component (or any member of a `Sequence`) has type `kind`.
fn has_component(component: &Value, kind: &str) -> bool {
    components(component).any(|c| c.get("type").and_then(Value::as_str) == Some(kind))
}

fn components(component: &Value) -> Box<dyn Iterator<Item = &Value> + '_> {
    let nested = ["decoders", "pretokenizers", "normalizers"]
        .iter()
        .filter_map(|key| component.get(*key).and_then(Value::as_array))
        .flatten()
        .flat_map(components);
    Box::new(std::iter::once(component).chain(nested))
}

fn has_replace(component: &Value, from: &str, to: &str) -> bool {
    components(component).any(|c| {
        c.get("type").and_then(Value::as_str) == Some("Replace")
            && c.pointer("/pattern/String").and_then(Value::as_str) == Some(from)
            && c.get("content").and_then(Value::as_str) == Some(to)
    })
}

fn strips_leading_space(decoder: &Value) -> bool {
    components(decoder).any(|c| match c.get("type").and_then(Value::as_str) {
        Some("Strip") => {
            c.get("content").and_then(Value::as_str) == Some(" ")
                && c.get("start").and_then(Value::as_u64).unwrap_or(0) >= 1
        }
        Some("Metaspace") => {
            let scheme = c.get("prepend_scheme").and_then(Value::as_str);
            let legacy = c.get("add_prefix_space").and_then(Value::as_bool);
            matches!(scheme, Some("always") | Some("first"))
                || (scheme.is_none() && legacy == Some(true))
        }
        _ => false,
    })
}

/// `▁` → space, `<0xNN>` → byte `NN` (when byte fallback is on), else UTF-8.
fn sentencepiece_bytes(piece: &str, byte_fallback: bool) -> Vec<u8> {
    let byte = piece
        .strip_prefix("<0x")
        .and_then(|rest| rest.strip_suffix('>'))
        .filter(|hex| byte_fallback && hex.len() == 2)
        .and_then(|hex| u8::from_str_radix(hex, 16).ok());
    if let Some(byte) = byte {
        return vec![byte];
    }
    piece.replace('\u{2581}', " ").into_bytes()
}

/// GPT-2's byte → printable character table, inverted.
///
/// Printable Latin-1 bytes (`!`–`~`, `¡`–`¬`, `®`–`ÿ`) stand for themselves; the other 68 bytes map, in
/// increasing order, to U+0100, U+0101, ….
fn byte_level_inverse() -> std::collections::HashMap<char, u8> {
    let mut table = std::collections::HashMap::with_capacity(256);
    let mut extra = 0u32;
    for byte in 0..=255u8 {
        let printable = matches!(byte, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF);
        let c = if printable {
            char::from(byte)
        } else {
            extra += 1;
            char::from_u32(255 + extra).expect("U+0100..U+0143 are chars")
        };
        table.insert(c, byte);
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_level_vocabulary() {
        let v = Vocabulary::byte_level();
        assert_eq!(v.len(), 257);
        assert_eq!(v.token_bytes(b'{' as u32), Some(&b"{"[..]));
        assert_eq!(v.token_bytes(256), None);
        assert!(v.is_eos(256) && !v.is_eos(0));
        assert_eq!(v.eos_ids(), &[256]);
    }

    #[test]
    fn refuses_missing_or_bad_eos() {
        let err = Vocabulary::new(vec![Some(b"a".to_vec())], vec![]).unwrap_err();
        assert!(matches!(err, Error::Vocabulary { .. }), "{err:?}");
        let err = Vocabulary::new(vec![Some(b"a".to_vec())], vec![1]).unwrap_err();
        assert!(matches!(err, Error::Vocabulary { .. }), "{err:?}");
    }

    #[test]
    fn spells_is_exact_byte_for_byte() {
        let bytes = ["{", "\"", "\u{2581}{", "ab", "</s>"];
        let v = Vocabulary::new(
            bytes.iter().map(|b| Some(b.as_bytes().to_vec())).collect(),
            vec![4],
        )
        .unwrap();
        assert!(v.spells(&[0, 1], "{\""));
        assert!(v.spells(&[3, 3], "abab"));
        assert!(v.spells(&[], ""));
        // A prepended `▁`, a missing or extra piece, another order, an EOS or unknown id: not the text.
        assert!(!v.spells(&[2, 1], "{\""));
        assert!(!v.spells(&[0], "{\""));
        assert!(!v.spells(&[0, 1, 3], "{\""));
        assert!(!v.spells(&[1, 0], "{\""));
        assert!(!v.spells(&[0, 1, 4], "{\""));
        assert!(!v.spells(&[0, 99], "{"));
        assert!(!v.spells(&[], "{"));
    }

    #[test]
    fn eos_is_never_text() {
        let v =
            Vocabulary::new(vec![Some(b"a".to_vec()), Some(b"</s>".to_vec())], vec![1]).unwrap();
        assert_eq!(v.token_bytes(1), None);
    }

    #[test]
    fn fingerprint_tracks_content() {
        let a = Vocabulary::byte_level();
        let b = Vocabulary::byte_level();
        assert_eq!(a.fingerprint(), b.fingerprint());
        assert_eq!(a, b);
        let c = b.clone().with_strip_leading_space(true);
        assert_ne!(a.fingerprint(), c.fingerprint());
        let d = a.clone().with_eos(vec![0]).unwrap();
        assert_ne!(a.fingerprint(), d.fingerprint());
        assert_eq!(d.token_bytes(0), None);
    }

    #[test]
    fn gpt2_table_is_a_bijection() {
        let table = byte_level_inverse();
        assert_eq!(table.len(), 256);
        assert_eq!(table[&'\u{0120}'], b' ');
        assert_eq!(table[&'\u{010A}'], b'\n');
        assert_eq!(table[&'a'], b'a');
        assert_eq!(table[&'\u{0100}'], 0);
    }

    fn minimal_tokenizer(model: &str, decoder: &str, added: &str) -> String {
        format!(
            r#"{{"added_tokens": [{added}], "normalizer": null, "pre_tokenizer": null,
               "decoder": {decoder}, "model": {model}}}"#
        )
    }

    #[test]
    fn byte_level_tokenizer_json() {
        let json = minimal_tokenizer(
            r#"{"type": "BPE", "vocab": {"a": 0, "Ġb": 1, "Ċ": 2, "Ã©": 3}, "merges": []}"#,
            r#"{"type": "ByteLevel"}"#,
            r#"{"id": 4, "content": "<|endoftext|>", "special": true},
               {"id": 5, "content": "<think>", "special": false}"#,
        );
        let v = Vocabulary::from_tokenizer_json(json.as_bytes()).unwrap();
        assert_eq!(v.len(), 6);
        assert_eq!(v.token_bytes(1), Some(&b" b"[..]));
        assert_eq!(v.token_bytes(2), Some(&b"\n"[..]));
        assert_eq!(v.token_bytes(3), Some("é".as_bytes()));
        assert_eq!(v.token_bytes(4), None);
        assert_eq!(v.token_bytes(5), Some(&b"<think>"[..]));
        assert_eq!(v.eos_ids(), &[4]);
        assert!(!v.strips_leading_space());
    }

    #[test]
    fn sentencepiece_tokenizer_json() {
        let json = minimal_tokenizer(
            r#"{"type": "BPE", "byte_fallback": true,
                "vocab": {"<unk>": 0, "<s>": 1, "</s>": 2, "<0x0A>": 3, "▁{": 4, "ab": 5}, "merges": []}"#,
            r#"{"type": "Sequence", "decoders": [
                 {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
                 {"type": "ByteFallback"}, {"type": "Fuse"},
                 {"type": "Strip", "content": " ", "start": 1, "stop": 0}]}"#,
            r#"{"id": 0, "content": "<unk>", "special": true},
               {"id": 1, "content": "<s>", "special": true},
               {"id": 2, "content": "</s>", "special": true},
               {"id": 6, "content": "▁▁", "special": false}"#,
        );
        let v = Vocabulary::from_tokenizer_json(json.as_bytes()).unwrap();
        assert_eq!(v.token_bytes(6), Some(&b"  "[..]));
        assert_eq!(v.token_bytes(3), Some(&b"\n"[..]));
        assert_eq!(v.token_bytes(4), Some(&b" {"[..]));
        assert_eq!(v.token_bytes(0), None);
        assert_eq!(v.eos_ids(), &[2]);
        assert!(v.strips_leading_space());
        assert_eq!(v.decode(&[4, 5, 2]), b"{ab");
    }

    #[test]
    fn bad_tokenizer_files_are_vocabulary_errors() {
        for bad in [
            "not json".to_string(),
            "{}".to_string(),
            minimal_tokenizer(r#"{"type": "WordPiece", "vocab": {}}"#, "null", ""),
            minimal_tokenizer(
                r#"{"type": "BPE", "vocab": {"a": 0}, "merges": []}"#,
                "null",
                r#"{"id": 1, "content": "</s>", "special": true}"#,
            ),
            // Byte-level but no EOS among the special tokens.
            minimal_tokenizer(
                r#"{"type": "BPE", "vocab": {"a": 0}, "merges": []}"#,
                r#"{"type": "ByteLevel"}"#,
                r#"{"id": 1, "content": "<pad>", "special": true}"#,
            ),
        ] {
            let err = Vocabulary::from_tokenizer_json(bad.as_bytes()).unwrap_err();
            assert!(matches!(err, Error::Vocabulary { .. }), "{bad}: {err:?}");
        }
        let err = Vocabulary::from_tokenizer_json_path("/nonexistent/tokenizer.json").unwrap_err();
        assert!(matches!(err, Error::Io { .. }), "{err:?}");
    }

    #[test]
    fn tiktoken_ranks() {
        let ranks = "IQ== 0\nIg== 1\n\naGVsbG8= 2\n";
        let v = Vocabulary::from_tiktoken(ranks, &[5]).unwrap();
        assert_eq!(v.len(), 6);
        assert_eq!(v.token_bytes(0), Some(&b"!"[..]));
        assert_eq!(v.token_bytes(2), Some(&b"hello"[..]));
        assert_eq!(v.token_bytes(3), None);
        assert!(v.is_eos(5));
        for bad in ["IQ==", "IQ== x", "!!! 0", "IQ== 0\nIg== 0"] {
            let err = Vocabulary::from_tiktoken(bad, &[5]).unwrap_err();
            assert!(matches!(err, Error::Vocabulary { .. }), "{bad}: {err:?}");
        }
        let err = Vocabulary::from_tiktoken(ranks, &[]).unwrap_err();
        assert!(matches!(err, Error::Vocabulary { .. }), "{err:?}");
    }
}
