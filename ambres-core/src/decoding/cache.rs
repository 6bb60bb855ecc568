//! The process-wide compile cache: each (constraint, vocabulary, options) is indexed once.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Sender, channel};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock, Weak};

use super::{CompileOptions, Constraint, TokenIndex, Vocabulary};
use crate::error::Result;

/// Default bound of the cache: the indexes it keeps take at most this many bytes (256 MiB) by their
/// [`IndexStats::index_bytes`](super::IndexStats::index_bytes); least recently used ones are dropped first.
/// Change it with [`set_compile_cache_max_bytes`].
pub const DEFAULT_COMPILE_CACHE_BYTES: usize = 256 << 20;

static MAX_BYTES: AtomicUsize = AtomicUsize::new(DEFAULT_COMPILE_CACHE_BYTES);

#[derive(Clone, PartialEq)]
struct Key {
    constraint: String,
    vocabulary: (u64, usize),
    options: CompileOptions,
}

/// One key's slot: its build lock and, once built, its index.
type Slot = Arc<Mutex<Option<Arc<TokenIndex>>>>;

/// Slots, least recently used first.
type Entries = Vec<(Key, Slot)>;

fn cache() -> MutexGuard<'static, Entries> {
    static CACHE: OnceLock<Mutex<Entries>> = OnceLock::new();
    CACHE
        .get_or_init(|| Mutex::new(Vec::new()))
        .lock()
        .unwrap_or_else(|poison| poison.into_inner())
}

fn lock(slot: &Slot) -> MutexGuard<'_, Option<Arc<TokenIndex>>> {
    slot.lock().unwrap_or_else(|poison| poison.into_inner())
}

fn constraint_key(constraint: &Constraint) -> String {
    match constraint {
        Constraint::JsonSchema(schema) => format!("schema:{schema}"),
        Constraint::Regex(pattern) => format!("regex:{pattern}"),
    }
}

/// Bounds the cache to `bytes` of indexes (0 keeps none), dropping the least recently used ones now if
/// it holds more.
pub fn set_compile_cache_max_bytes(bytes: usize) {
    MAX_BYTES.store(bytes, Ordering::Relaxed);
    evict(&mut cache(), None);
}

/// Drops every cached index (indexes still held by guides stay alive until those end).
pub fn clear_compile_cache() {
    cache().clear();
}

/// Bytes of the indexes the cache holds now.
pub fn compile_cache_bytes() -> usize {
    cache()
        .iter()
        .filter_map(|(_, slot)| slot.try_lock().ok().and_then(|s| s.as_ref().map(bytes_of)))
        .sum()
}

fn bytes_of(index: &Arc<TokenIndex>) -> usize {
    index.stats().index_bytes
}

/// Drops least recently used built entries until the total fits the bound; `keep` is never dropped.
fn evict(entries: &mut Entries, keep: Option<&Key>) {
    let max = MAX_BYTES.load(Ordering::Relaxed);
    let mut total: usize = entries
        .iter()
        .filter_map(|(_, slot)| slot.try_lock().ok().and_then(|s| s.as_ref().map(bytes_of)))
        .sum();
    let mut at = 0;
    while total > max && at < entries.len() {
        let built = entries[at]
            .1
            .try_lock()
            .ok()
            .and_then(|s| s.as_ref().map(bytes_of));
        match built {
            Some(bytes) if Some(&entries[at].0) != keep => {
                entries.remove(at);
                total -= bytes;
            }
            _ => at += 1,
        }
    }
}

/// [`TokenIndex::build`] through the process-wide cache: the same constraint (same JSON text), vocabulary
/// (equal token bytes, EOS ids and leading-space rule, checked in full on a hit unless it is the very
/// same `Arc`) and options return the same `Arc` without rebuilding.
///
/// Two threads asking for a new key at once build it once: the second waits for the first. Errors are
/// not cached (the next caller builds again). The cache holds at most [`DEFAULT_COMPILE_CACHE_BYTES`] of
/// indexes unless [`set_compile_cache_max_bytes`] says otherwise; [`clear_compile_cache`] empties it.
/// A new index is returned as soon as its first mask is ready; a background thread then computes its other
/// masks ([`TokenIndex::complete`]) while that takes at most half of `max_dfa_states` and of
/// `max_index_bytes` (a lazy DFA is determinized on the way), so that a cached constraint's later
/// generations rarely walk the trie (guides running meanwhile compute what they reach first themselves).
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
    let slot = {
        let mut entries = cache();
        let slot = match entries.iter().position(|(k, _)| *k == key) {
            Some(at) => entries.remove(at).1,
            None => Slot::default(),
        };
        entries.push((key.clone(), Arc::clone(&slot)));
        slot
    };
    let mut built = lock(&slot);
    if let Some(index) = built.as_ref()
        && (Arc::ptr_eq(index.vocabulary(), vocabulary) || **index.vocabulary() == **vocabulary)
    {
        return Ok(Arc::clone(index));
    }
    // Not built yet, or a fingerprint collision with another vocabulary: build (and keep) this one.
    let index = match TokenIndex::build(constraint, vocabulary, options) {
        Ok(index) => Arc::new(index),
        Err(e) => {
            // Errors are not cached: drop the empty slot (unless another thread filled it meanwhile).
            let empty = built.is_none();
            drop(built);
            if empty {
                cache().retain(|(k, s)| *k != key || s.try_lock().map_or(true, |s| s.is_some()));
            }
            return Err(e);
        }
    };
    #[cfg(test)]
    tests::BUILT
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .push(key.constraint.clone());
    *built = Some(Arc::clone(&index));
    drop(built);
    evict(&mut cache(), Some(&key));
    complete_in_background(&index);
    Ok(index)
}

/// Hands `index` to the one background thread that completes cached indexes, in order. The thread holds
/// only a weak reference: an index dropped meanwhile is skipped. A completion that reaches half of a limit
/// stops there; the index stays lazy.
fn complete_in_background(index: &Arc<TokenIndex>) {
    static WORKER: OnceLock<Mutex<Option<Sender<Weak<TokenIndex>>>>> = OnceLock::new();
    let worker = WORKER.get_or_init(|| {
        let (send, receive) = channel::<Weak<TokenIndex>>();
        let spawned = std::thread::Builder::new()
            .name("ambres-index-completion".into())
            .spawn(move || {
                for index in receive {
                    if let Some(index) = index.upgrade() {
                        // Stopping at half the limits, or an error, leaves the rest lazy: guides
                        // compute (or report) what they reach themselves.
                        let _ = index.complete_leaving_room();
                    }
                }
            });
        Mutex::new(spawned.ok().map(|_| send))
    });
    if let Some(send) = worker
        .lock()
        .unwrap_or_else(|poison| poison.into_inner())
        .as_ref()
    {
        let _ = send.send(Arc::downgrade(index));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The constraint key of every index built, in order.
    pub(super) static BUILT: Mutex<Vec<String>> = Mutex::new(Vec::new());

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
        let key = constraint_key(&c);
        assert!(
            !cache().iter().any(|(k, _)| k.constraint == key),
            "a failed build leaves no slot behind"
        );
    }

    #[test]
    fn concurrent_requests_for_a_new_key_build_it_once() {
        let vocab = Arc::new(Vocabulary::byte_level());
        let c = Constraint::Regex("cache-concurrent-[a-z]{2,40}x".into());
        let options = CompileOptions::default();
        let indexes: Vec<Arc<TokenIndex>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..4)
                .map(|_| scope.spawn(|| compile(&c, &vocab, &options).unwrap()))
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(indexes.windows(2).all(|w| Arc::ptr_eq(&w[0], &w[1])));
        let key = constraint_key(&c);
        let builds = BUILT.lock().unwrap().iter().filter(|k| **k == key).count();
        assert_eq!(builds, 1, "four threads, one build");
    }
}
