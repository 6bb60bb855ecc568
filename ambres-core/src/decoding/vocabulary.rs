//! Token id → exact bytes (placeholder; the real vocabulary lands with the decoding engine).

/// A model vocabulary: the exact bytes each token id emits, and the end-of-sequence ids.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Vocabulary {
    tokens: Vec<Option<Vec<u8>>>,
    eos: Vec<u32>,
}
