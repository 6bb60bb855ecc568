//! The token index: for every DFA state a token sequence can reach, the ready bitset of allowed tokens.
//!
//! Built by walking the vocabulary's token trie over the DFA once per reachable state: shared prefixes are
//! walked once, and a dead transition skips the whole subtree below it. The next state of an allowed token
//! is not stored per (state, token): it is the DFA walk over the token's bytes (a few table lookups), so
//! the index holds only masks (deduplicated: states with the same allowed set share one) plus the DFA.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use serde::Serialize;

use super::dfa::{ByteDfa, DEAD};
use super::mask::TokenMask;
use super::trie::{TokenTrie, VocabularyTries};
use super::{CompileOptions, Constraint, Vocabulary, constraint_to_regex};
use crate::error::{Error, Result};

/// Sizes and timings of one [`TokenIndex`].
#[derive(Clone, Debug, PartialEq, Serialize)]
#[non_exhaustive]
pub struct IndexStats {
    /// Length of the regex the constraint compiled to.
    pub regex_bytes: usize,
    /// Live DFA states (reachable from start and able to reach a match).
    pub dfa_states: usize,
    /// States a token sequence can reach (each has a mask).
    pub index_states: usize,
    /// Distinct masks after deduplication.
    pub unique_masks: usize,
    /// Bytes held by the index: masks, DFA table, state maps (not the shared vocabulary and its trie).
    pub index_bytes: usize,
    /// Wall time of the whole build (regex, DFA, masks), in milliseconds.
    pub build_ms: f64,
}

/// Allowed tokens per reachable DFA state for one (constraint, vocabulary) pair. `Send + Sync`; share it
/// behind `Arc` and give each request a [`super::Guide`].
///
/// Cost: one trie walk per index state. Walks prune at the first dead byte, so states in fixed text are
/// nearly free; a state inside a JSON string body allows the plain tokens (complete text without `"`, `\`
/// or controls) in bulk and walks only the other tokens. Measured (release, Qwen3's 151,669 tokens, a
/// shared 2-core machine): the AmbRes `task_objects` and `ambiguity` schemas build in 1–4 ms; schemas that
/// allow arbitrary extra properties (hundreds of states) take 20–270 ms. Determinizing and minimizing the
/// DFA is part of the build. Memory: one bitset per distinct allowed set (19 KB at 151k tokens) plus the DFA
/// table: 0.8 MB and 1.6 MB for the two AmbRes schemas at 151k.
#[derive(Debug)]
pub struct TokenIndex {
    vocabulary: Arc<Vocabulary>,
    dfa: ByteDfa,
    /// The distinct masks; the last one is empty (for a finished guide).
    masks: Vec<TokenMask>,
    /// Per mask: whether it allows a token that is not EOS.
    continues: Vec<bool>,
    /// Per DFA state: its mask, or `DEAD` when no token sequence reaches it.
    state_mask: Vec<u32>,
    /// The mask of the first step when the vocabulary strips a leading space (see
    /// [`Vocabulary::strips_leading_space`]).
    initial_mask: Option<u32>,
    /// Per DFA state: the fewest bytes to an accepting state.
    distance: Vec<u32>,
    /// The largest of `distance`.
    max_distance: u32,
    /// Per DFA state, computed on first use: the largest `distance` after any allowed non-EOS token.
    max_next_distance: Vec<OnceLock<u32>>,
    /// Per DFA state, computed the first time a token budget narrows a step there: its allowed tokens
    /// grouped by the distance left after them (`None` when they have too many distinct distances).
    narrowing: Vec<OnceLock<Option<Narrowing>>>,
    /// Bytes the narrowing masks hold, at most [`NARROWING_BYTES_LIMIT`].
    narrowing_bytes: AtomicUsize,
    stats: IndexStats,
}

/// Where a guide stands: a DFA state, and whether the first token (read without its leading space) is
/// still to come.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Cursor {
    pub state: u32,
    pub initial: bool,
}

impl TokenIndex {
    /// Compiles `constraint` and indexes it over `vocabulary`. See [`super::compile`] for the cached form.
    ///
    /// Errors: the constraint's own ([`Error::InvalidRegex`], schema errors, [`Error::LimitExceeded`] for
    /// the regex and DFA limits), [`Error::LimitExceeded`] (`max_index_bytes`) when the masks outgrow the
    /// limit, and [`Error::InvalidRegex`] when nothing at all can match (or no token sequence of this
    /// vocabulary can).
    pub fn build(
        constraint: &Constraint,
        vocabulary: &Arc<Vocabulary>,
        options: &CompileOptions,
    ) -> Result<Self> {
        let started = Instant::now();
        let regex = constraint_to_regex(constraint, options)?;
        let dfa = ByteDfa::build(&regex, options.dfa_limits())?;
        Self::from_dfa(dfa, regex.len(), vocabulary, options, started)
    }

    fn from_dfa(
        dfa: ByteDfa,
        regex_bytes: usize,
        vocabulary: &Arc<Vocabulary>,
        options: &CompileOptions,
        started: Instant,
    ) -> Result<Self> {
        if dfa.start() == DEAD {
            return Err(Error::InvalidRegex {
                reason: "the pattern matches no text at all".into(),
            });
        }
        let tries = vocabulary.tries();
        let strip = vocabulary.strips_leading_space();
        let start = dfa.start();

        // First pass: discover the states tokens reach, and their masks.
        let mut builder = Builder::new(&dfa, tries, vocabulary.len(), true);
        let initial = strip.then(|| builder.walk(start, true));
        if !strip {
            builder.discover(start);
        }
        let mut walked: Vec<(u32, WalkResult)> = Vec::new();
        while let Some(state) = builder.next_queued() {
            let result = builder.walk(state, false);
            walked.push((state, result));
        }
        drop(builder);

        // Which states can still reach a match through tokens (with byte-complete vocabularies, all).
        let mut can_finish = vec![false; dfa.len()];
        let mut reverse: HashMap<u32, Vec<u32>> = HashMap::new();
        for (state, result) in &walked {
            can_finish[*state as usize] |= dfa.is_accepting(*state);
            for &next in &result.successors {
                reverse.entry(next).or_default().push(*state);
            }
        }
        let mut stack: Vec<u32> = walked
            .iter()
            .map(|(s, _)| *s)
            .filter(|&s| can_finish[s as usize])
            .collect();
        while let Some(state) = stack.pop() {
            for &source in reverse.get(&state).map(Vec::as_slice).unwrap_or(&[]) {
                if !can_finish[source as usize] {
                    can_finish[source as usize] = true;
                    stack.push(source);
                }
            }
        }
        let start_ok = match &initial {
            Some(result) => {
                dfa.is_accepting(start) || result.successors.iter().any(|&s| can_finish[s as usize])
            }
            None => can_finish[start as usize],
        };
        if !start_ok {
            return Err(Error::InvalidRegex {
                reason: "no token sequence of this vocabulary produces a matching text".into(),
            });
        }
        let stuck: Vec<u32> = walked
            .iter()
            .map(|(s, _)| *s)
            .filter(|&s| !can_finish[s as usize])
            .collect();
        let (walked, initial) = if stuck.is_empty() {
            (walked, initial)
        } else {
            // Walk again the states that lead into a stuck state, leaving out tokens that end in one.
            let mut builder = Builder::new(&dfa, tries, vocabulary.len(), false);
            builder.ends_allowed = Some(&can_finish);
            let mut again = |state: u32, first: bool, result: WalkResult| {
                if result.successors.iter().any(|&s| !can_finish[s as usize]) {
                    builder.walk(state, first)
                } else {
                    result
                }
            };
            let initial = initial.map(|r| again(start, true, r));
            let walked: Vec<(u32, WalkResult)> = walked
                .into_iter()
                .filter(|(s, _)| can_finish[*s as usize])
                .map(|(s, r)| (s, again(s, false, r)))
                .collect();
            (walked, initial)
        };

        // Add EOS in accepting states and deduplicate the masks.
        let mut store = MaskStore::new(options.max_index_bytes());
        let mut state_mask = vec![DEAD; dfa.len()];
        let with_eos = |state: u32, result: WalkResult| {
            let mut mask = result.mask;
            if dfa.is_accepting(state) {
                for &eos in vocabulary.eos_ids() {
                    mask.insert(eos);
                }
            }
            (mask, result.allowed > 0)
        };
        let index_states = walked.len() + initial.is_some() as usize;
        for (state, result) in walked {
            let (mask, continues) = with_eos(state, result);
            state_mask[state as usize] = store.intern(mask, continues)?;
        }
        let initial_mask = match initial {
            Some(result) => {
                let (mask, continues) = with_eos(start, result);
                Some(store.intern(mask, continues)?)
            }
            None => None,
        };
        let unique_masks = store.masks.len();
        store.masks.push(TokenMask::new(vocabulary.len()));
        store.continues.push(false);

        let index_bytes = store.bytes
            + TokenMask::new(vocabulary.len()).memory_bytes()
            + dfa.memory_bytes()
            + state_mask.len() * 4
            + store.continues.len();
        let limit = options.max_index_bytes();
        if index_bytes > limit {
            return Err(Error::LimitExceeded {
                limit: "max_index_bytes",
                detail: format!("the token index needs {index_bytes} bytes (limit {limit})"),
            });
        }
        let stats = IndexStats {
            regex_bytes,
            dfa_states: dfa.len(),
            index_states,
            unique_masks,
            index_bytes,
            build_ms: started.elapsed().as_secs_f64() * 1000.0,
        };
        let distance = dfa.distances_to_accept();
        let max_distance = distance
            .iter()
            .copied()
            .filter(|&d| d != u32::MAX)
            .max()
            .unwrap_or(0);
        let max_next_distance = (0..dfa.len()).map(|_| OnceLock::new()).collect();
        let narrowing = (0..dfa.len()).map(|_| OnceLock::new()).collect();
        let narrowing_bytes = AtomicUsize::new(0);
        Ok(TokenIndex {
            vocabulary: Arc::clone(vocabulary),
            dfa,
            distance,
            max_distance,
            max_next_distance,
            narrowing,
            narrowing_bytes,
            masks: store.masks,
            continues: store.continues,
            state_mask,
            initial_mask,
            stats,
        })
    }

    /// Sizes and build time.
    pub fn stats(&self) -> IndexStats {
        self.stats.clone()
    }

    /// The vocabulary the index was built over.
    pub fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.vocabulary
    }

    pub(crate) fn start(&self) -> Cursor {
        Cursor {
            state: self.dfa.start(),
            initial: self.initial_mask.is_some(),
        }
    }

    /// The mask id at `cursor`.
    #[inline]
    pub(crate) fn mask_id(&self, cursor: Cursor) -> u32 {
        if cursor.initial {
            self.initial_mask.unwrap_or(self.empty_mask_id())
        } else {
            self.state_mask[cursor.state as usize]
        }
    }

    #[inline]
    pub(crate) fn mask_by_id(&self, id: u32) -> &TokenMask {
        &self.masks[id as usize]
    }

    #[inline]
    pub(crate) fn empty_mask_id(&self) -> u32 {
        self.masks.len() as u32 - 1
    }

    /// Whether the mask allows some non-EOS token.
    #[inline]
    pub(crate) fn continues(&self, id: u32) -> bool {
        self.continues[id as usize]
    }

    #[inline]
    pub(crate) fn is_accepting(&self, cursor: Cursor) -> bool {
        self.dfa.is_accepting(cursor.state)
    }

    /// The fewest bytes of text from `cursor` to a complete text.
    #[inline]
    pub(crate) fn distance(&self, cursor: Cursor) -> u32 {
        self.distance[cursor.state as usize]
    }

    /// The largest distance to a complete text over every state of the index.
    #[inline]
    pub(crate) fn max_distance(&self) -> u32 {
        self.max_distance
    }

    /// The largest distance to a complete text after any allowed non-EOS token at `cursor`; cached per
    /// state (one pass over the state's allowed tokens the first time it is asked).
    pub(crate) fn max_next_distance(&self, cursor: Cursor, mask: u32) -> u32 {
        let compute = || {
            self.mask_by_id(mask)
                .iter_ones()
                .filter(|&t| !self.vocabulary.is_eos(t))
                .map(|t| self.distance(self.step(cursor, t)))
                .max()
                .unwrap_or(0)
        };
        if cursor.initial {
            return compute();
        }
        *self.max_next_distance[cursor.state as usize].get_or_init(compute)
    }

    /// The allowed tokens at `cursor` (whose mask is `mask`) after which a complete text is at most
    /// `after` bytes away, EOS included where allowed. Cached per state: the first call walks each allowed
    /// token once and keeps one mask per distinct distance, later calls are a binary search. `None` at the
    /// first step of a space-stripping vocabulary, where a state's tokens leave more than
    /// [`MAX_NARROWING_MASKS`] distinct distances, or once the index's narrowing masks would pass
    /// [`NARROWING_BYTES_LIMIT`]; the caller then filters token by token. These masks are not part of
    /// [`IndexStats::index_bytes`] (they exist only for states where a budget narrowed a step).
    pub(crate) fn narrowed(&self, cursor: Cursor, mask: u32, after: u32) -> Option<&TokenMask> {
        if cursor.initial {
            return None;
        }
        let narrowing = self.narrowing[cursor.state as usize]
            .get_or_init(|| self.narrowing_of(cursor, mask))
            .as_ref()?;
        let fits = narrowing.within.partition_point(|(d, _)| *d <= after);
        Some(match fits {
            0 => &narrowing.eos_only,
            n => &narrowing.within[n - 1].1,
        })
    }

    fn narrowing_of(&self, cursor: Cursor, mask: u32) -> Option<Narrowing> {
        let allowed = self.mask_by_id(mask);
        let mut eos_only = TokenMask::new(allowed.len());
        let mut by_distance: Vec<(u32, u32)> = Vec::new();
        for token in allowed.iter_ones() {
            if self.vocabulary.is_eos(token) {
                eos_only.insert(token);
            } else {
                by_distance.push((self.distance(self.step(cursor, token)), token));
            }
        }
        by_distance.sort_unstable();
        let distinct = by_distance.chunk_by(|a, b| a.0 == b.0).count();
        if distinct > MAX_NARROWING_MASKS {
            return None;
        }
        let bytes = (distinct + 1) * eos_only.memory_bytes();
        self.narrowing_bytes
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |held| {
                (held + bytes <= NARROWING_BYTES_LIMIT).then_some(held + bytes)
            })
            .ok()?;
        let mut within = Vec::with_capacity(distinct);
        let mut current = eos_only.clone();
        for group in by_distance.chunk_by(|a, b| a.0 == b.0) {
            for &(_, token) in group {
                current.insert(token);
            }
            within.push((group[0].0, current.clone()));
        }
        Some(Narrowing { eos_only, within })
    }

    /// The cursor after the text of an allowed, non-EOS `token`.
    #[inline]
    pub(crate) fn step(&self, cursor: Cursor, token: u32) -> Cursor {
        let bytes = self.vocabulary.token_bytes(token).unwrap_or_default();
        let bytes = match (cursor.initial, bytes.first()) {
            (true, Some(b' ')) => &bytes[1..],
            _ => bytes,
        };
        Cursor {
            state: self.dfa.walk(cursor.state, bytes),
            initial: false,
        }
    }
}

/// Most distinct distances a state's narrowing keeps masks for (each mask is a vocabulary-sized bitset).
pub(crate) const MAX_NARROWING_MASKS: usize = 32;

/// Most bytes one index spends on narrowing masks (states past it filter token by token).
pub(crate) const NARROWING_BYTES_LIMIT: usize = 64 << 20;

/// A state's allowed tokens grouped by the distance to a complete text after them.
#[derive(Debug)]
struct Narrowing {
    /// The allowed EOS tokens alone: what is left when no text token fits.
    eos_only: TokenMask,
    /// Ascending distinct distances `d`, each with the allowed tokens (EOS included) that leave at most `d`.
    within: Vec<(u32, TokenMask)>,
}

/// Distinct masks, in order of first appearance, with the bytes they hold.
struct MaskStore {
    masks: Vec<TokenMask>,
    continues: Vec<bool>,
    /// Mask ids by a fast digest of their words (collisions are resolved by comparing the words).
    ids: HashMap<u64, Vec<u32>>,
    bytes: usize,
    limit: usize,
}

impl MaskStore {
    fn new(limit: usize) -> Self {
        MaskStore {
            masks: Vec::new(),
            continues: Vec::new(),
            ids: HashMap::new(),
            bytes: 0,
            limit,
        }
    }

    fn intern(&mut self, mask: TokenMask, continues: bool) -> Result<u32> {
        let digest = mask
            .as_words()
            .iter()
            .fold(0x9E37_79B9_7F4A_7C15u64, |h, &w| {
                (h ^ w).wrapping_mul(0x0100_0000_01B3).rotate_left(29)
            });
        if let Some(&id) = self
            .ids
            .get(&digest)
            .and_then(|found| found.iter().find(|&&id| self.masks[id as usize] == mask))
        {
            return Ok(id);
        }
        self.bytes += mask.memory_bytes();
        if self.bytes > self.limit {
            return Err(Error::LimitExceeded {
                limit: "max_index_bytes",
                detail: format!(
                    "the token index needs more than {} bytes ({} distinct masks of {} bytes)",
                    self.limit,
                    self.masks.len() + 1,
                    mask.memory_bytes()
                ),
            });
        }
        let id = self.masks.len() as u32;
        self.ids.entry(digest).or_default().push(id);
        self.masks.push(mask);
        self.continues.push(continues);
        Ok(id)
    }
}

/// What one trie walk from a state found.
struct WalkResult {
    mask: TokenMask,
    allowed: usize,
    successors: Vec<u32>,
}

/// Walks the trie over a DFA, one state at a time, and (optionally) queues the states it discovers.
struct Builder<'a> {
    dfa: &'a ByteDfa,
    tries: &'a VocabularyTries,
    len: usize,
    stack: Vec<u32>,
    mark: Vec<u32>,
    epoch: u32,
    discovering: bool,
    /// Per DFA state: 0 not yet known, 1 a string body, 2 not.
    loops: Vec<u8>,
    /// When set, tokens may only end in these states.
    ends_allowed: Option<&'a [bool]>,
    seen: Vec<bool>,
    queue: Vec<u32>,
    queued: usize,
}

impl<'a> Builder<'a> {
    fn new(dfa: &'a ByteDfa, tries: &'a VocabularyTries, len: usize, discovering: bool) -> Self {
        Builder {
            dfa,
            tries,
            len,
            stack: vec![DEAD; tries.full.max_depth + 1],
            mark: vec![0; dfa.len()],
            epoch: 0,
            discovering,
            loops: vec![0; dfa.len()],
            ends_allowed: None,
            seen: vec![false; dfa.len()],
            queue: Vec::new(),
            queued: 0,
        }
    }

    fn discover(&mut self, state: u32) {
        if self.discovering && !self.seen[state as usize] {
            self.seen[state as usize] = true;
            self.queue.push(state);
        }
    }

    fn next_queued(&mut self) -> Option<u32> {
        let state = self.queue.get(self.queued).copied()?;
        self.queued += 1;
        Some(state)
    }

    /// Walks the trie from `state`; with `first`, a token's leading space is read as nothing.
    ///
    /// In a JSON string body (a state every plain character leads back to), the plain tokens are allowed
    /// in bulk and only the trie of the other tokens is walked.
    fn walk(&mut self, state: u32, first: bool) -> WalkResult {
        self.epoch += 1;
        let mut mask = TokenMask::new(self.len);
        let mut allowed = 0;
        let mut successors = Vec::new();
        let tries = self.tries;
        let trie = if !first && tries.plain_count > 0 && self.is_loop(state) {
            let plain_ok = self.ends_allowed.is_none_or(|ok| ok[state as usize]);
            if plain_ok {
                for (word, plain) in mask.words_mut().iter_mut().zip(&tries.plain) {
                    *word |= plain;
                }
                allowed += tries.plain_count;
                self.note_successor(state, &mut successors);
            }
            &tries.rest
        } else {
            &tries.full
        };
        self.walk_trie(
            trie,
            0,
            state,
            first,
            &mut mask,
            &mut allowed,
            &mut successors,
        );
        WalkResult {
            mask,
            allowed,
            successors,
        }
    }

    fn note_successor(&mut self, next: u32, successors: &mut Vec<u32>) {
        if self.mark[next as usize] != self.epoch {
            self.mark[next as usize] = self.epoch;
            successors.push(next);
            if self.discovering && !self.seen[next as usize] {
                self.seen[next as usize] = true;
                self.queue.push(next);
            }
        }
    }

    /// Whether `state` is a string body (cached).
    fn is_loop(&mut self, state: u32) -> bool {
        match self.loops[state as usize] {
            0 => {
                let yes = self.dfa.is_string_loop(state);
                self.loops[state as usize] = if yes { 1 } else { 2 };
                yes
            }
            flag => flag == 1,
        }
    }

    /// Walks `trie` from `state` (all of it when `from == 0`, else the subtree at node `from`, which must
    /// have depth 1). In the full trie, a first byte that enters a string body allows the tokens whose
    /// remaining bytes are plain in bulk and walks only the others.
    #[allow(clippy::too_many_arguments)]
    fn walk_trie(
        &mut self,
        trie: &TokenTrie,
        from: usize,
        state: u32,
        first: bool,
        mask: &mut TokenMask,
        allowed: &mut usize,
        successors: &mut Vec<u32>,
    ) {
        let tries = self.tries;
        let bulk = std::ptr::eq(trie, &tries.full) && !first && tries.plain_count > 0;
        let nodes = &trie.nodes;
        let sorted = &trie.sorted;
        let classes = self.dfa.classes();
        self.stack[0] = state;
        let end = if from == 0 {
            nodes.len() - 1
        } else {
            nodes[from].skip as usize
        };
        let mut i = from;
        while i < end {
            let node = nodes[i];
            let parent = self.stack[node.depth as usize - 1];
            let next = if first && node.depth == 1 && node.byte == b' ' {
                parent
            } else {
                self.dfa.row(parent)[classes[node.byte as usize] as usize]
            };
            if next == DEAD {
                i = node.skip as usize;
                continue;
            }
            if bulk && node.depth == 1 && self.is_loop(next) {
                let (lo, hi) = tries.tail_ranges[node.byte as usize];
                if lo < hi && self.ends_allowed.is_none_or(|ok| ok[next as usize]) {
                    let words = mask.words_mut();
                    for &token in &tries.tail_plain[lo as usize..hi as usize] {
                        words[token as usize / 64] |= 1 << (token % 64);
                    }
                    *allowed += (hi - lo) as usize;
                    self.note_successor(next, successors);
                }
                let child = tries.tail_rest_child[node.byte as usize];
                if child != u32::MAX {
                    self.walk_trie(
                        &tries.tail_rest,
                        child as usize,
                        state,
                        false,
                        mask,
                        allowed,
                        successors,
                    );
                }
                self.stack[0] = state;
                i = node.skip as usize;
                continue;
            }
            self.stack[node.depth as usize] = next;
            let lo = node.tokens as usize;
            let hi = nodes[i + 1].tokens as usize;
            if lo < hi && self.ends_allowed.is_none_or(|ok| ok[next as usize]) {
                let words = mask.words_mut();
                for &token in &sorted[lo..hi] {
                    words[token as usize / 64] |= 1 << (token % 64);
                }
                *allowed += hi - lo;
                self.note_successor(next, successors);
            }
            i += 1;
        }
    }
}

#[cfg(test)]
#[path = "index_tests.rs"]
mod tests;
