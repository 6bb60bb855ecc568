//! The process-wide compile cache: each (constraint, vocabulary, options) is indexed once.

use std::sync::{Arc, Mutex, OnceLock};

use super::{CompileOptions, Constraint, TokenIndex, Vocabulary};
use crate::error::Result;

/// Indexes kept at most (least recently used ones are dropped first).
pub const COMPILE_CACHE_CAPACITY: usize = 64;

#[derive(Clone, PartialEq)]
struct Key {
    constraint: String,
    vocabulary: (u64, usize),
    options: CompileOptions,
}

/// Entries, least recently used first.
type Entries = Vec<(Key, Arc<TokenIndex>)>;

fn cache() -> &'static Mutex<Entries> {
    static CACHE: OnceLock<Mutex<Entries>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(Vec::new()))
}

fn constraint_key(constraint: &Constraint) -> String {
    match constraint {
        Constraint::JsonSchema(schema) => format!("schema:{schema}"),
        Constraint::Regex(pattern) => format!("regex:{pattern}"),
    }
}

/// [`TokenIndex::build`] through the process-wide cache: the same constraint (same JSON text), vocabulary
/// (same [`Vocabulary::fingerprint`] and length) and options return the same `Arc` without rebuilding.
///
/// Errors are not cached. Two threads asking for a new key at once may both build it; one result is kept.
/// At most [`COMPILE_CACHE_CAPACITY`] indexes are kept.
pub fn compile(
    constraint: &Constraint,
    vocabulary: &Arc<Vocabulary>,
    options: &CompileOptions,
) -> Result<Arc<TokenIndex>> {
    let key = Key {
        constraint: constraint_key(constraint),
        vocabulary: (vocabulary.fingerprint(), vocabulary.len()),
        options: options.clone(),
    };
    {
        let mut entries = cache().lock().unwrap_or_else(|poison| poison.into_inner());
        if let Some(at) = entries.iter().position(|(k, _)| *k == key) {
            let entry = entries.remove(at);
            let index = Arc::clone(&entry.1);
            entries.push(entry);
            return Ok(index);
        }
    }
    let index = Arc::new(TokenIndex::build(constraint, vocabulary, options)?);
    let mut entries = cache().lock().unwrap_or_else(|poison| poison.into_inner());
    if let Some((_, existing)) = entries.iter().find(|(k, _)| *k == key) {
        return Ok(Arc::clone(existing));
    }
    if entries.len() >= COMPILE_CACHE_CAPACITY {
        entries.remove(0);
    }
    entries.push((key, Arc::clone(&index)));
    Ok(index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_index() {
        let vocab = Arc::new(Vocabulary::byte_level());
        let c = Constraint::Regex("cache-test-[0-9]{3}".into());
        let options = CompileOptions::default();
        let a = compile(&c, &vocab, &options).unwrap();
        let b = compile(&c, &Arc::new(Vocabulary::byte_level()), &options).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        let other = options.clone().with_max_dfa_states(1000);
        let d = compile(&c, &vocab, &other).unwrap();
        assert!(!Arc::ptr_eq(&a, &d));
        let e = compile(
            &Constraint::Regex("cache-test-[0-9]{4}".into()),
            &vocab,
            &options,
        )
        .unwrap();
        assert!(!Arc::ptr_eq(&a, &e));
    }

    #[test]
    fn errors_are_not_cached() {
        let vocab = Arc::new(Vocabulary::byte_level());
        let c = Constraint::Regex("(unclosed".into());
        assert!(compile(&c, &vocab, &CompileOptions::default()).is_err());
        assert!(compile(&c, &vocab, &CompileOptions::default()).is_err());
    }
}
