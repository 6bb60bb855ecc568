//! The token index: for every DFA state a token sequence reaches, the bitset of allowed tokens.
//!
//! A state's mask is found by walking the vocabulary's token trie over the DFA from that state: shared
//! prefixes are walked once, and a dead transition skips the whole subtree below it. Masks are computed
//! when a guide first reaches their state and kept (deduplicated: states with the same allowed set share
//! one), so the first mask is ready after one walk and later visits are lookups. With a vocabulary that
//! has a token for every single byte (byte-level BPE, SentencePiece byte fallback, tiktoken), every live
//! DFA state can still finish, which is what makes computing on demand safe; then the DFA itself is
//! determinized on demand too (see [`super::automaton`]): the first mask costs the regex's NFA and the few
//! DFA states its walk reaches, not the whole DFA. Other vocabularies are indexed eagerly at build time
//! over the complete minimal DFA, leaving out the tokens that lead where no token sequence can finish.
//! [`TokenIndex::complete`] computes every remaining mask at once (the compile cache does it in the
//! background for the schemas it keeps, leaving half of the limits to guides).

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use serde::Serialize;

use super::automaton::{self, Automaton, Determinize};
use super::dfa::DEAD;
use super::mask::TokenMask;
use super::states::StateTable;
use super::trie::{TokenTrie, VocabularyTries};
use super::{CompileOptions, Constraint, Vocabulary, constraint_to_regex};
use crate::error::{Error, Result};

/// Sizes and timings of one [`TokenIndex`].
#[derive(Clone, Debug, PartialEq, Serialize)]
#[non_exhaustive]
pub struct IndexStats {
    /// Length of the regex the constraint compiled to.
    pub regex_bytes: usize,
    /// Live DFA states (reachable from start and able to reach a match): all of them for a complete DFA,
    /// those built so far for a lazy one (see `lazy_dfa`).
    pub dfa_states: usize,
    /// States whose mask is known so far (all the states tokens reach, once eager or complete).
    pub index_states: usize,
    /// Distinct masks so far, after deduplication.
    pub unique_masks: usize,
    /// Bytes held by the index so far: masks, DFA (table, and a lazy DFA's NFA and state sets), state
    /// maps (not the shared vocabulary and its trie). Bounded by `max_index_bytes`.
    pub index_bytes: usize,
    /// Wall time of the build (regex, DFA, and the masks computed at build time: the first one, or all of
    /// them for an eager index), in milliseconds.
    pub build_ms: f64,
    /// Of `build_ms`: the constraint to its regex, in milliseconds.
    pub regex_ms: f64,
    /// Of `build_ms`: the regex to the DFA the index walks (its regex terms and start state for a
    /// derivative DFA; its NFA for an NFA-based lazy one; for a complete DFA the NFA and the whole
    /// determinization and minimization), in milliseconds.
    pub automaton_ms: f64,
    /// Whether masks are computed on first visit (false: all computed at build time).
    pub lazy: bool,
    /// Whether DFA states are determinized on first visit (false: the whole minimal DFA was built first).
    pub lazy_dfa: bool,
    /// Whether the lazy DFA's states are regex terms and its transitions their derivatives (false for
    /// a complete DFA, and for a lazy one by subset construction over the Thompson NFA).
    pub derivative_dfa: bool,
}

/// A state's allowed tokens.
#[derive(Clone, Debug)]
pub(crate) struct Allowed {
    pub mask: Arc<TokenMask>,
    /// Whether the mask allows a token that is not EOS.
    pub continues: bool,
}

/// Allowed tokens per reachable DFA state for one (constraint, vocabulary) pair. `Send + Sync`; share it
/// behind `Arc` and give each request a [`super::Guide`].
///
/// Cost: building compiles the regex into an NFA and walks the token trie from the start state (the first
/// mask), determinizing only the DFA states that walk reaches (a vocabulary without every byte as a token,
/// or a regex with look-around, determinizes and minimizes the whole DFA first); each state a guide reaches
/// later costs one trie walk on its first visit (building the DFA states it passes; concurrent guides wait
/// for one another's walks), then a lookup. Walks prune at the first dead byte, so states in fixed text are
/// nearly free; a state inside a JSON string body allows the plain tokens (complete text without `"`, `\`
/// or controls) in bulk and walks only the other tokens. Memory: the DFA (table, and for a lazy one the
/// NFA and each state's set of NFA states) plus one bitset per distinct allowed set (19 KB at 151k tokens),
/// at most `max_index_bytes` in all, and a lazy DFA at most `max_dfa_states` states and `max_dfa_bytes`
/// (a visit past a limit is [`Error::LimitExceeded`] from [`super::Guide::advance`]).
#[derive(Debug)]
pub struct TokenIndex {
    vocabulary: Arc<Vocabulary>,
    /// The DFA, complete or built on demand (walks hold the lock; see [`Automaton`]).
    dfa: Mutex<Automaton>,
    /// Per DFA state, once known: its allowed tokens.
    allowed: StateTable<Allowed>,
    /// The first step's mask when the vocabulary strips a leading space (see
    /// [`Vocabulary::strips_leading_space`]).
    initial: Option<Allowed>,
    /// The empty mask (for a finished guide).
    empty: Allowed,
    /// Masks are computed on first visit (else all were computed at build time).
    lazy: bool,
    /// The distinct masks, with the bytes they hold.
    store: Mutex<MaskStore>,
    /// At least the largest distance to a complete text of any state (exact for a complete DFA).
    max_distance: u32,
    /// Per DFA state, computed on first use: the largest `distance` after any allowed non-EOS token.
    max_next_distance: StateTable<u32>,
    /// Per DFA state, computed the first time a token budget narrows a step there: its allowed tokens
    /// grouped by the distance left after them (`None` when they have too many distinct distances).
    narrowing: StateTable<Option<Narrowing>>,
    /// Bytes the narrowing masks hold, at most [`NARROWING_BYTES_LIMIT`].
    narrowing_bytes: AtomicUsize,
    /// Per byte class of the DFA: its only byte, or [`SEVERAL_BYTES`] (for [`TokenIndex::forced_bytes`]).
    class_byte: Vec<u16>,
    regex_bytes: usize,
    build_ms: f64,
    regex_ms: f64,
    automaton_ms: f64,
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
        // Lazy masks need every live state to be finishable by tokens (every byte a token); then the DFA
        // can be lazy too. Otherwise the eager index needs every state up front.
        Self::build_with(constraint, vocabulary, options, Determinize::Derivatives)
    }

    /// [`TokenIndex::build`] with the DFA built as `how` says where the vocabulary allows a lazy one
    /// (else complete).
    pub(crate) fn build_with(
        constraint: &Constraint,
        vocabulary: &Arc<Vocabulary>,
        options: &CompileOptions,
        how: Determinize,
    ) -> Result<Self> {
        let started = Instant::now();
        let regex = constraint_to_regex(constraint, options)?;
        let regex_ms = started.elapsed().as_secs_f64() * 1000.0;
        let how = if vocabulary.tries().every_byte {
            how
        } else {
            Determinize::Complete
        };
        let dfa = automaton::build(&regex, options.dfa_limits(), how)?;
        let automaton_ms = started.elapsed().as_secs_f64() * 1000.0 - regex_ms;
        let mut index = Self::from_dfa(dfa, regex.len(), vocabulary, options, started)?;
        index.regex_ms = regex_ms;
        index.automaton_ms = automaton_ms;
        Ok(index)
    }

    fn from_dfa(
        dfa: Automaton,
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
        let lazy = tries.every_byte;
        let empty = Allowed {
            mask: Arc::new(TokenMask::new(vocabulary.len())),
            continues: false,
        };
        let fixed_bytes = empty.mask.memory_bytes();
        let mut index = TokenIndex {
            vocabulary: Arc::clone(vocabulary),
            allowed: StateTable::default(),
            initial: None,
            empty,
            lazy,
            store: Mutex::new(MaskStore::new(options.max_index_bytes(), fixed_bytes)),
            max_distance: dfa.max_distance(),
            max_next_distance: StateTable::default(),
            narrowing: StateTable::default(),
            narrowing_bytes: AtomicUsize::new(0),
            class_byte: class_bytes(dfa.classes()),
            regex_bytes,
            build_ms: 0.0,
            regex_ms: 0.0,
            automaton_ms: 0.0,
            dfa: Mutex::new(dfa),
        };
        let structure = index.structure_bytes();
        if fixed_bytes + structure > options.max_index_bytes() {
            return Err(index_limit(
                fixed_bytes + structure,
                options.max_index_bytes(),
            ));
        }
        index.initial = if lazy {
            // Every live state can finish: the first mask now, the others on first visit.
            let start = index.lock_dfa().start();
            if vocabulary.strips_leading_space() {
                let result = index.walk_at(start, true)?;
                Some(index.intern(start, result)?)
            } else {
                index.allowed_at(start)?;
                None
            }
        } else {
            index.build_eagerly()?
        };
        index.build_ms = started.elapsed().as_secs_f64() * 1000.0;
        Ok(index)
    }

    /// The DFA, locked (a poisoned lock is taken over: the automaton is only ever extended).
    fn lock_dfa(&self) -> MutexGuard<'_, Automaton> {
        self.dfa.lock().unwrap_or_else(|poison| poison.into_inner())
    }

    /// Bytes of the DFA and the per-state tables (not the masks).
    fn structure_bytes(&self) -> usize {
        let dfa = self.lock_dfa().memory_bytes();
        dfa + self.allowed.memory_bytes()
            + self.max_next_distance.memory_bytes()
            + self.narrowing.memory_bytes()
    }

    /// One trie walk from `state` (with `first`, a leading space is read as nothing), determinizing the
    /// states it reaches; [`Error::LimitExceeded`] when the DFA hits a limit on the way.
    fn walk_at(&self, state: u32, first: bool) -> Result<WalkResult> {
        let mut dfa = self.lock_dfa();
        let result = Walker::new(&mut dfa, &self.vocabulary, false).walk(state, first);
        match dfa.take_failure() {
            Some(error) => Err(error),
            None => Ok(result),
        }
    }

    /// Walks every state tokens reach, finds the states from which no token sequence finishes, walks again
    /// the states that lead into them leaving those tokens out, and stores every mask. Returns the first
    /// step's mask of a space-stripping vocabulary.
    fn build_eagerly(&self) -> Result<Option<Allowed>> {
        let mut guard = self.lock_dfa();
        let dfa: &mut Automaton = &mut guard;
        let strip = self.vocabulary.strips_leading_space();
        let start = dfa.start();
        let states = dfa.len();

        // First pass: discover the states tokens reach, and their masks.
        let mut walker = Walker::new(dfa, &self.vocabulary, true);
        let initial = strip.then(|| walker.walk(start, true));
        if !strip {
            walker.discover(start);
        }
        let mut walked: Vec<(u32, WalkResult)> = Vec::new();
        while let Some(state) = walker.next_queued() {
            let result = walker.walk(state, false);
            walked.push((state, result));
        }
        drop(walker);

        // Which states can still reach a match through tokens.
        let mut can_finish = vec![false; states];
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
        let stuck = walked.iter().any(|(s, _)| !can_finish[*s as usize]);
        let (walked, initial) = if !stuck {
            (walked, initial)
        } else {
            let mut walker = Walker::new(dfa, &self.vocabulary, false);
            walker.ends_allowed = Some(&can_finish);
            let mut again = |state: u32, first: bool, result: WalkResult| {
                if result.successors.iter().any(|&s| !can_finish[s as usize]) {
                    walker.walk(state, first)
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
        // A complete DFA has no transition left to build, so no walk can have hit a limit.
        debug_assert!(dfa.take_failure().is_none());
        drop(guard);
        for (state, result) in walked {
            let allowed = self.intern(state, result)?;
            let _ = self.allowed.cell(state as usize).set(allowed);
        }
        initial.map(|result| self.intern(start, result)).transpose()
    }

    /// The stored form of a walk's result at `state`: EOS added in accepting states, deduplicated.
    fn intern(&self, state: u32, result: WalkResult) -> Result<Allowed> {
        let mut mask = result.mask;
        if self.lock_dfa().is_accepting(state) {
            for &eos in self.vocabulary.eos_ids() {
                mask.insert(eos);
            }
        }
        let structure = self.structure_bytes();
        let mask = self
            .store
            .lock()
            .unwrap_or_else(|poison| poison.into_inner())
            .intern(mask, structure)?;
        Ok(Allowed {
            mask,
            continues: result.allowed > 0,
        })
    }

    /// The allowed tokens at `state`, computed (one trie walk) on its first visit.
    fn allowed_at(&self, state: u32) -> Result<&Allowed> {
        if let Some(known) = self.allowed.get(state as usize) {
            return Ok(known);
        }
        if !self.lazy {
            // An eager index knows every state tokens reach; any other leads nowhere.
            return Ok(&self.empty);
        }
        let result = self.walk_at(state, false)?;
        let allowed = self.intern(state, result)?;
        Ok(self.allowed.cell(state as usize).get_or_init(|| allowed))
    }

    /// The allowed tokens at `cursor`.
    ///
    /// Errors: [`Error::LimitExceeded`] (`max_index_bytes`) when a new mask would pass the limit.
    pub(crate) fn allowed(&self, cursor: Cursor) -> Result<Allowed> {
        if cursor.initial {
            return Ok(self.initial.clone().unwrap_or_else(|| self.empty.clone()));
        }
        self.allowed_at(cursor.state).cloned()
    }

    /// The empty mask, for a finished guide.
    pub(crate) fn empty(&self) -> Allowed {
        self.empty.clone()
    }

    /// Computes every mask not known yet, so that no later visit walks the trie. Idempotent; safe to call
    /// while guides run (a state being visited meanwhile is walked twice, one result kept). Cost: one trie
    /// walk per DFA state not visited yet.
    ///
    /// Errors: [`Error::LimitExceeded`] (`max_index_bytes`) when all the masks do not fit; the masks
    /// computed so far stay.
    pub fn complete(&self) -> Result<()> {
        self.complete_within(usize::MAX, usize::MAX).map(|_| ())
    }

    /// [`TokenIndex::complete`] while the DFA has at most `max_states` states and the index at most
    /// `max_bytes`; true when every mask is known. A lazy DFA gains the states the walks reach, so this
    /// also determinizes the rest of it (not minimized: it may have more states than the minimal DFA).
    pub(crate) fn complete_within(&self, max_states: usize, max_bytes: usize) -> Result<bool> {
        let mut state = 0usize;
        loop {
            let len = self.lock_dfa().len();
            if state >= len {
                return Ok(true);
            }
            if len > max_states || self.index_bytes() > max_bytes {
                return Ok(false);
            }
            self.allowed_at(state as u32)?;
            state += 1;
        }
    }

    /// [`TokenIndex::complete`] leaving half of `max_dfa_states` and of `max_index_bytes` to the guides
    /// (what the compile cache runs in the background: a lazy DFA completed up to its limits would leave
    /// no room for a guide's next state). True when every mask is known.
    pub(crate) fn complete_leaving_room(&self) -> Result<bool> {
        let max_states = self.lock_dfa().max_len() / 2;
        let max_bytes = self
            .store
            .lock()
            .unwrap_or_else(|poison| poison.into_inner())
            .limit
            / 2;
        self.complete_within(max_states, max_bytes)
    }

    /// Bytes held now (what [`IndexStats::index_bytes`] reports), without counting states.
    fn index_bytes(&self) -> usize {
        let structure = self.structure_bytes();
        structure
            + self
                .store
                .lock()
                .unwrap_or_else(|poison| poison.into_inner())
                .bytes
    }

    /// Sizes and build time (sizes so far, for a lazy index).
    pub fn stats(&self) -> IndexStats {
        let (dfa_states, lazy_dfa, derivative_dfa) = {
            let dfa = self.lock_dfa();
            (dfa.len(), dfa.is_lazy(), dfa.is_derived())
        };
        let structure = self.structure_bytes();
        let store = self
            .store
            .lock()
            .unwrap_or_else(|poison| poison.into_inner());
        IndexStats {
            regex_bytes: self.regex_bytes,
            dfa_states,
            index_states: self.allowed.known() + usize::from(self.initial.is_some()),
            unique_masks: store.len,
            index_bytes: store.bytes + structure,
            build_ms: self.build_ms,
            regex_ms: self.regex_ms,
            automaton_ms: self.automaton_ms,
            lazy: self.lazy,
            lazy_dfa,
            derivative_dfa,
        }
    }

    /// The vocabulary the index was built over.
    pub fn vocabulary(&self) -> &Arc<Vocabulary> {
        &self.vocabulary
    }

    pub(crate) fn start(&self) -> Cursor {
        Cursor {
            state: self.lock_dfa().start(),
            initial: self.initial.is_some(),
        }
    }

    #[inline]
    pub(crate) fn is_accepting(&self, cursor: Cursor) -> bool {
        self.lock_dfa().is_accepting(cursor.state)
    }

    /// The fewest bytes of text from `cursor` to a complete text.
    #[inline]
    pub(crate) fn distance(&self, cursor: Cursor) -> u32 {
        self.lock_dfa().distance(cursor.state)
    }

    /// The largest distance to a complete text over every state of the index.
    #[inline]
    pub(crate) fn max_distance(&self) -> u32 {
        self.max_distance
    }

    /// The largest distance to a complete text after any allowed non-EOS token at `cursor` (whose allowed
    /// tokens are `mask`); cached per state (one pass over the state's allowed tokens the first time).
    ///
    /// Like [`TokenIndex::filter_within`], it clears a limit the walks hit, so that no later step reports
    /// it. None is expected: `mask` is the state's mask, whose walk built every transition these tokens
    /// take (the lazy automaton keeps them), so the tests cannot reach one; should one occur, the answer
    /// is `u32::MAX` (no shortcut: the caller narrows token by token) and is not cached.
    pub(crate) fn max_next_distance(&self, cursor: Cursor, mask: &TokenMask) -> u32 {
        let compute = || {
            let mut dfa = self.lock_dfa();
            let most = mask
                .iter_ones()
                .filter(|&t| !self.vocabulary.is_eos(t))
                .map(|t| self.distance_after(&mut dfa, cursor, t))
                .max()
                .unwrap_or(0);
            dfa.take_failure().is_none().then_some(most)
        };
        if cursor.initial {
            return compute().unwrap_or(u32::MAX);
        }
        let cell = self.max_next_distance.cell(cursor.state as usize);
        if let Some(&known) = cell.get() {
            return known;
        }
        match compute() {
            Some(most) => *cell.get_or_init(|| most),
            None => u32::MAX,
        }
    }

    /// The fewest bytes to a complete text after the allowed, non-EOS `token` at `cursor` (`u32::MAX` if
    /// it leads nowhere).
    pub(crate) fn distance_after(&self, dfa: &mut Automaton, cursor: Cursor, token: u32) -> u32 {
        let state = self.step_in(dfa, cursor, token).state;
        dfa.distance(state)
    }

    /// The allowed tokens at `cursor` (whose mask is `mask`) after which a complete text is at most
    /// `after` bytes away, EOS included where allowed. Cached per state: the first call walks each allowed
    /// token once and keeps one mask per distinct distance, later calls are a binary search. `None` at the
    /// first step of a space-stripping vocabulary, where a state's tokens leave more than
    /// [`MAX_NARROWING_MASKS`] distinct distances, or once the index's narrowing masks would pass
    /// [`NARROWING_BYTES_LIMIT`]; the caller then filters token by token. These masks are not part of
    /// [`IndexStats::index_bytes`] (they exist only for states where a budget narrowed a step).
    pub(crate) fn narrowed(
        &self,
        cursor: Cursor,
        mask: &TokenMask,
        after: u32,
    ) -> Option<&TokenMask> {
        if cursor.initial {
            return None;
        }
        let narrowing = self
            .narrowing
            .cell(cursor.state as usize)
            .get_or_init(|| self.narrowing_of(cursor, mask))
            .as_ref()?;
        let fits = narrowing.within.partition_point(|(d, _)| *d <= after);
        Some(match fits {
            0 => &narrowing.eos_only,
            n => &narrowing.within[n - 1].1,
        })
    }

    /// The narrowing masks of [`TokenIndex::narrowed`]. A limit the walks hit (not expected, see
    /// [`TokenIndex::max_next_distance`]) is cleared and gives `None` (the caller filters token by token).
    fn narrowing_of(&self, cursor: Cursor, allowed: &TokenMask) -> Option<Narrowing> {
        let mut eos_only = TokenMask::new(allowed.len());
        let mut by_distance: Vec<(u32, u32)> = Vec::new();
        let mut dfa = self.lock_dfa();
        for token in allowed.iter_ones() {
            if self.vocabulary.is_eos(token) {
                eos_only.insert(token);
            } else {
                by_distance.push((self.distance_after(&mut dfa, cursor, token), token));
            }
        }
        let failed = dfa.take_failure().is_some();
        drop(dfa);
        if failed {
            return None;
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

    /// Appends to `out` the text the constraint forces from `cursor`: while the state does not accept and
    /// exactly one byte leads on, that byte. Nothing at the first step of a space-stripping vocabulary
    /// (whose first token may carry a space the text does not). Cost: one row scan per byte, stopping at
    /// the second live byte class (so a state with a choice costs a few comparisons).
    pub(crate) fn forced_bytes(&self, cursor: Cursor, out: &mut Vec<u8>) {
        if cursor.initial {
            return;
        }
        let mut state = cursor.state;
        let mut dfa = self.lock_dfa();
        // A forced run visits distinct states (a cycle of forced bytes could never reach a match, and such
        // states are trimmed), so it is shorter than the DFA; the bound only guards that reasoning.
        for _ in 0..dfa.max_len() {
            if dfa.is_accepting(state) {
                return;
            }
            let mut only = None;
            for class in 0..dfa.class_count() {
                let next = dfa.next_class(state, class);
                if dfa.take_failure().is_some() {
                    // A limit hit: stop here (forcing less is always right).
                    return;
                }
                if next != DEAD {
                    if only.is_some() {
                        return;
                    }
                    only = Some((class, next));
                }
            }
            let Some((class, next)) = only else { return };
            let Some(Ok(byte)) = self.class_byte.get(class).map(|&b| u8::try_from(b)) else {
                return;
            };
            out.push(byte);
            state = next;
        }
    }

    /// The cursor after the text of an allowed, non-EOS `token`.
    ///
    /// Errors: [`Error::LimitExceeded`] when building a DFA state on the way hits a limit (an allowed
    /// token's states were built by the walk that allowed it, so this does not happen in practice).
    pub(crate) fn step(&self, cursor: Cursor, token: u32) -> Result<Cursor> {
        let mut dfa = self.lock_dfa();
        let next = self.step_in(&mut dfa, cursor, token);
        match dfa.take_failure() {
            Some(error) => Err(error),
            None => Ok(next),
        }
    }

    /// [`TokenIndex::step`] in a locked DFA; a limit hit reads as [`DEAD`] (and stays recorded in it).
    #[inline]
    fn step_in(&self, dfa: &mut Automaton, cursor: Cursor, token: u32) -> Cursor {
        let bytes = self.vocabulary.token_bytes(token).unwrap_or_default();
        let bytes = match (cursor.initial, bytes.first()) {
            (true, Some(b' ')) => &bytes[1..],
            _ => bytes,
        };
        Cursor {
            state: dfa.walk(cursor.state, bytes),
            initial: false,
        }
    }

    /// Per allowed token at `cursor`, whether a complete text is at most `after` bytes away after it (EOS
    /// always kept): the token-by-token filter of [`super::Guide::mask_within`], under one lock.
    pub(crate) fn filter_within(
        &self,
        cursor: Cursor,
        mask: &TokenMask,
        after: usize,
        out: &mut TokenMask,
    ) {
        let mut dfa = self.lock_dfa();
        for token in mask.iter_ones() {
            let keep = self.vocabulary.is_eos(token)
                || self.distance_after(&mut dfa, cursor, token) as usize <= after;
            if keep {
                out.insert(token);
            }
        }
        let _ = dfa.take_failure();
    }
}

/// [`TokenIndex::class_byte`] of a byte class that holds more than one byte.
const SEVERAL_BYTES: u16 = u16::MAX;

/// Per byte class of a DFA (`classes`: its byte → class map): the class's only byte, or
/// [`SEVERAL_BYTES`].
fn class_bytes(classes: &[u8; 256]) -> Vec<u16> {
    const NONE: u16 = u16::MAX - 1;
    let count = classes
        .iter()
        .map(|&c| usize::from(c) + 1)
        .max()
        .unwrap_or(0);
    let mut out = vec![NONE; count];
    for (byte, &class) in classes.iter().enumerate() {
        let slot = &mut out[usize::from(class)];
        *slot = if *slot == NONE {
            byte as u16
        } else {
            SEVERAL_BYTES
        };
    }
    out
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

/// The distinct masks, by a fast digest of their words (collisions are resolved by comparing the words),
/// with the bytes the index holds.
#[derive(Debug)]
struct MaskStore {
    ids: HashMap<u64, Vec<Arc<TokenMask>>>,
    len: usize,
    bytes: usize,
    limit: usize,
}

impl MaskStore {
    fn new(limit: usize, fixed_bytes: usize) -> Self {
        MaskStore {
            ids: HashMap::new(),
            len: 0,
            bytes: fixed_bytes,
            limit,
        }
    }

    /// The stored copy of `mask` (added if new, when the masks and `structure` bytes of the rest of the
    /// index fit the limit).
    fn intern(&mut self, mask: TokenMask, structure: usize) -> Result<Arc<TokenMask>> {
        let digest = mask
            .as_words()
            .iter()
            .fold(0x9E37_79B9_7F4A_7C15u64, |h, &w| {
                (h ^ w).wrapping_mul(0x0100_0000_01B3).rotate_left(29)
            });
        if let Some(found) = self
            .ids
            .get(&digest)
            .and_then(|found| found.iter().find(|m| ***m == mask))
        {
            return Ok(Arc::clone(found));
        }
        let bytes = self.bytes + mask.memory_bytes();
        if bytes + structure > self.limit {
            return Err(index_limit(bytes + structure, self.limit));
        }
        self.bytes = bytes;
        self.len += 1;
        let mask = Arc::new(mask);
        self.ids.entry(digest).or_default().push(Arc::clone(&mask));
        Ok(mask)
    }
}

fn index_limit(bytes: usize, limit: usize) -> Error {
    Error::LimitExceeded {
        limit: "max_index_bytes",
        detail: format!(
            "the token index needs more than {limit} bytes ({bytes} with the next mask); raise \
             `max_index_bytes` or simplify the constraint"
        ),
    }
}

/// What one trie walk from a state found.
struct WalkResult {
    mask: TokenMask,
    allowed: usize,
    successors: Vec<u32>,
}

/// Walks the trie over a DFA, one state at a time, and (when discovering) queues the states it reaches.
struct Walker<'a> {
    dfa: &'a mut Automaton,
    tries: &'a VocabularyTries,
    len: usize,
    stack: Vec<u32>,
    mark: Vec<u32>,
    epoch: u32,
    discovering: bool,
    /// When set, tokens may only end in these states.
    ends_allowed: Option<&'a [bool]>,
    seen: Vec<bool>,
    queue: Vec<u32>,
    queued: usize,
}

impl<'a> Walker<'a> {
    /// A walker over `dfa` and `vocabulary`'s tries; with `discovering`, it records each walk's successor
    /// states and queues the new ones (two per-state tables: eager builds only, over a complete DFA).
    fn new(dfa: &'a mut Automaton, vocabulary: &'a Vocabulary, discovering: bool) -> Self {
        let tries = vocabulary.tries();
        let states = if discovering { dfa.len() } else { 0 };
        Walker {
            dfa,
            tries,
            len: vocabulary.len(),
            stack: vec![DEAD; tries.full.max_depth + 1],
            mark: vec![0; states],
            epoch: 0,
            discovering,
            ends_allowed: None,
            seen: vec![false; states],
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
        if self.discovering && self.mark[next as usize] != self.epoch {
            self.mark[next as usize] = self.epoch;
            successors.push(next);
            if !self.seen[next as usize] {
                self.seen[next as usize] = true;
                self.queue.push(next);
            }
        }
    }

    /// Whether `state` is a string body (cached in the DFA).
    fn is_loop(&mut self, state: u32) -> bool {
        self.dfa.is_string_loop(state)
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
                self.dfa.next(parent, node.byte)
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
