//! The DFA a token index walks, complete or determinized on demand.
//!
//! A *complete* automaton is a minimal [`ByteDfa`] copied in (every transition known): the eager index of a
//! vocabulary without a token for every byte, and regexes with look-around assertions. A *lazy* one builds
//! each state and each transition the first time a walk asks for it, from one of two sources:
//!
//! - **derivatives** (the default, [`Determinize::Derivatives`]): each state is a hash-consed regex term
//!   ([`super::deriv`]) and a transition is the term's derivative by the byte. Building the start state
//!   costs parsing the regex into terms (linear in its text, with repetition kept symbolic), never an NFA;
//! - **the Thompson NFA** ([`Determinize::Nfa`]): each state is a set of NFA states (subset construction on
//!   demand), so the first mask costs the NFA and a few states, never the whole DFA.
//!
//! For the NFA source:  NFA states that cannot reach a match are dropped from every set, so a lazy DFA
//! state is live exactly when its set is not empty: the same "can still end in a match" as the trimmed
//! complete DFA. Its distances to a match are exact too (the fewest bytes from any member of the set);
//! only minimality is given up (equivalent states are not merged: masks are deduplicated anyway).
//!
//! A derivative state is live exactly when its term is not the empty language, and its distance is the
//! term's (exact, computed from its parts).
//!
//! Bounds: a lazy automaton holds at most `max_dfa_states` states and `max_dfa_bytes` of table and sets
//! (for derivatives: the terms built after the start, which `max_nfa_bytes` bounds). The table is checked
//! by the capacity its growth allocates; the per-state vectors and the state map are checked as they are
//! before the new state is pushed, so they may pass the limit by one growth step (a few bytes per state);
//! a transition past them is [`DEAD`] with the limit recorded ([`Automaton::take_failure`]), so that the
//! caller reports [`Error::LimitExceeded`] instead of using a partial result.

use std::collections::HashMap;
use std::sync::Arc;

use regex_automata::nfa::thompson::{NFA, State};

use super::deriv::{NOTHING, TermId, Terms, table_bytes};
use super::dfa::{ByteDfa, DEAD, DfaLimits};
use crate::error::{Error, Result};

/// A transition not determinized yet (lazy automata only).
const UNKNOWN: u32 = u32::MAX - 1;

/// How an automaton is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Determinize {
    /// Lazily, from regex terms and their derivatives (a regex with look-around gets the complete DFA).
    Derivatives,
    /// Lazily, by subset construction over the Thompson NFA (look-around: the complete DFA). The
    /// reference the derivative automaton is tested against.
    #[cfg_attr(not(test), allow(dead_code))]
    Nfa,
    /// The whole minimal DFA up front.
    Complete,
}

/// A byte DFA over byte classes, with the fewest bytes to a match per state.
#[derive(Debug)]
pub(crate) struct Automaton {
    classes: [u8; 256],
    class_count: usize,
    /// `len × class_count` transitions: a state, [`DEAD`], or [`UNKNOWN`].
    table: Vec<u32>,
    accepting: Vec<bool>,
    distance: Vec<u32>,
    /// Per state: 0 not yet known, 1 a JSON string body, 2 not.
    loops: Vec<u8>,
    start: u32,
    /// At least the largest distance of any state (exact for a complete automaton).
    max_distance: u32,
    lazy: Option<Lazy>,
    derived: Option<Derived>,
    /// The limit the last determinization step hit, if any.
    failed: Option<Error>,
}

/// What a derivative automaton needs to build its next states.
#[derive(Debug)]
struct Derived {
    terms: Terms,
    /// Each state's term.
    states: Vec<TermId>,
    ids: HashMap<TermId, u32>,
    /// One byte of each class.
    representatives: Vec<u8>,
    /// Bytes of the terms when the automaton was built (bounded by `max_nfa_bytes`); the terms built
    /// after count towards `max_dfa_bytes`.
    base_bytes: usize,
    limits: DfaLimits,
}

/// What a lazy automaton needs to build its next states.
#[derive(Debug)]
struct Lazy {
    nfa: NFA,
    /// Per NFA state: the fewest bytes to a match, `u32::MAX` when it cannot reach one.
    nfa_distance: Vec<u32>,
    /// Each DFA state's set of NFA states (sorted; only byte-consuming and match states).
    sets: Vec<Arc<[u32]>>,
    ids: HashMap<Arc<[u32]>, u32>,
    /// One byte of each class.
    representatives: Vec<u8>,
    /// Bytes of the sets' own allocations (their members and reference counts).
    set_bytes: usize,
    limits: DfaLimits,
    // Scratch for closures.
    mark: Vec<u32>,
    epoch: u32,
    stack: Vec<u32>,
    members: Vec<u32>,
}

impl Automaton {
    /// A complete automaton from a trimmed, minimal DFA (distances exact, no later growth).
    pub fn complete(dfa: ByteDfa) -> Automaton {
        let distance = dfa.distances_to_accept();
        let max_distance = distance
            .iter()
            .copied()
            .filter(|&d| d != u32::MAX)
            .max()
            .unwrap_or(0);
        let len = dfa.len();
        let (classes, class_count, table, accepting, start) = dfa.into_parts();
        Automaton {
            classes,
            class_count,
            table,
            accepting,
            distance,
            loops: vec![0; len],
            start,
            max_distance,
            lazy: None,
            derived: None,
            failed: None,
        }
    }

    /// A lazy automaton over the derivatives of `root`: only the start state is built. Cost: one pass
    /// over the terms (the byte classes).
    ///
    /// Errors: [`Error::LimitExceeded`] when not even the start state fits the limits.
    fn derived(terms: Terms, root: TermId, limits: DfaLimits) -> Result<Automaton> {
        let (classes, class_count) = terms.byte_classes(root);
        let mut representatives: Vec<u8> = Vec::with_capacity(class_count);
        for byte in 0..=255u8 {
            if classes[byte as usize] as usize == representatives.len() {
                representatives.push(byte);
            }
        }
        let mut automaton = Automaton {
            classes,
            class_count,
            table: Vec::new(),
            accepting: Vec::new(),
            distance: Vec::new(),
            loops: Vec::new(),
            start: DEAD,
            max_distance: terms.reach(root),
            lazy: None,
            derived: Some(Derived {
                base_bytes: terms.memory_bytes(),
                terms,
                states: Vec::new(),
                ids: HashMap::new(),
                representatives,
                limits,
            }),
            failed: None,
        };
        let start = automaton.intern_term(root);
        automaton.started(start)
    }

    /// Whether `nfa` can be determinized lazily here: no look-around assertions (anchors, word
    /// boundaries), which a lazy closure would have to evaluate per position.
    pub fn supports_lazy(nfa: &NFA) -> bool {
        !nfa.states()
            .iter()
            .any(|state| matches!(state, State::Look { .. }))
    }

    /// A lazy automaton over `nfa` (see [`Automaton::supports_lazy`]): only the start state is built.
    /// Cost: two linear passes over the NFA (which states reach a match, and in how many bytes).
    ///
    /// Errors: [`Error::LimitExceeded`] when not even the start state fits the limits.
    pub fn lazy(nfa: NFA, limits: DfaLimits) -> Result<Automaton> {
        let byte_classes = nfa.byte_classes();
        let mut classes = [0u8; 256];
        let mut representatives: Vec<u8> = Vec::new();
        for byte in 0..=255u8 {
            let class = byte_classes.get(byte);
            classes[byte as usize] = class;
            if class as usize == representatives.len() {
                representatives.push(byte);
            }
        }
        let nfa_distance = nfa_distances(&nfa);
        let count = nfa.states().len();
        let start_id = nfa.start_anchored().as_u32();
        let mut automaton = Automaton {
            classes,
            class_count: representatives.len(),
            table: Vec::new(),
            accepting: Vec::new(),
            distance: Vec::new(),
            loops: Vec::new(),
            start: DEAD,
            max_distance: 0,
            derived: None,
            lazy: Some(Lazy {
                nfa,
                nfa_distance,
                sets: Vec::new(),
                ids: HashMap::new(),
                representatives,
                set_bytes: 0,
                limits,
                mark: vec![0; count],
                epoch: 0,
                stack: Vec::new(),
                members: Vec::new(),
            }),
            failed: None,
        };
        let lazy = automaton.lazy.as_mut().expect("just set");
        // Every state's distance is the smallest of its members', so the largest member distance bounds
        // them all.
        automaton.max_distance = lazy
            .nfa_distance
            .iter()
            .copied()
            .filter(|&d| d != u32::MAX)
            .max()
            .unwrap_or(0);
        lazy.begin();
        lazy.close(start_id);
        let start = automaton.intern();
        automaton.started(start)
    }

    /// This automaton with its start state, or the limit that interning the start state hit.
    fn started(mut self, start: Option<u32>) -> Result<Automaton> {
        match start {
            Some(start) => {
                self.start = start;
                Ok(self)
            }
            None => Err(self.failed.take().expect("a failed intern records why")),
        }
    }

    /// Records the transition of `state` on `class` to the interned `next`, or nothing when interning hit
    /// a limit (then [`DEAD`], the limit recorded in `failed`).
    fn record(&mut self, state: u32, class: usize, next: Option<u32>) -> u32 {
        match next {
            Some(next) => {
                self.table[state as usize * self.class_count + class] = next;
                next
            }
            None => DEAD,
        }
    }

    /// Whether states are still determinized on demand.
    pub fn is_lazy(&self) -> bool {
        self.lazy.is_some() || self.derived.is_some()
    }

    /// Whether states are regex terms, transitions their derivatives.
    pub fn is_derived(&self) -> bool {
        self.derived.is_some()
    }

    /// The start state, or [`DEAD`] when the language is empty.
    pub fn start(&self) -> u32 {
        self.start
    }

    /// States built so far (all of them for a complete automaton).
    pub fn len(&self) -> usize {
        self.accepting.len()
    }

    /// Most states this automaton may hold (its length, for a complete one).
    pub fn max_len(&self) -> usize {
        match (&self.lazy, &self.derived) {
            (Some(lazy), _) => lazy.limits.dfa_states,
            (_, Some(derived)) => derived.limits.dfa_states,
            _ => self.len(),
        }
    }

    /// Number of byte classes.
    pub fn class_count(&self) -> usize {
        self.class_count
    }

    /// Byte → class map.
    #[inline]
    pub fn classes(&self) -> &[u8; 256] {
        &self.classes
    }

    /// Whether `state` (live) accepts the text read so far. False for [`DEAD`].
    #[inline]
    pub fn is_accepting(&self, state: u32) -> bool {
        state != DEAD && self.accepting[state as usize]
    }

    /// The fewest bytes from `state` to a match (`u32::MAX` for [`DEAD`]).
    #[inline]
    pub fn distance(&self, state: u32) -> u32 {
        if state == DEAD {
            u32::MAX
        } else {
            self.distance[state as usize]
        }
    }

    /// At least the largest distance of any state (exact when complete).
    pub fn max_distance(&self) -> u32 {
        self.max_distance
    }

    /// The state after byte class `class` from live `state`, determinized if needed.
    #[inline]
    pub fn next_class(&mut self, state: u32, class: usize) -> u32 {
        let at = state as usize * self.class_count + class;
        let next = self.table[at];
        if next != UNKNOWN {
            return next;
        }
        self.determinize(state, class)
    }

    /// The state after `byte` from live `state`.
    #[inline]
    pub fn next(&mut self, state: u32, byte: u8) -> u32 {
        self.next_class(state, self.classes[byte as usize] as usize)
    }

    /// The state after `bytes` from `state`, or [`DEAD`].
    pub fn walk(&mut self, mut state: u32, bytes: &[u8]) -> u32 {
        for &byte in bytes {
            if state == DEAD {
                return DEAD;
            }
            state = self.next(state, byte);
        }
        state
    }

    /// The limit a determinization hit since the last call, if any (a [`DEAD`] answer then does not mean
    /// "no match").
    pub fn take_failure(&mut self) -> Option<Error> {
        self.failed.take()
    }

    /// Bytes held: the transition table, per-state data, and a lazy automaton's sets and NFA, or terms
    /// (allocations: vector capacities, not lengths).
    pub fn memory_bytes(&self) -> usize {
        let lazy = self.lazy.as_ref().map_or(0, |lazy| {
            lazy.memory_bytes() + lazy.nfa.memory_usage() + lazy.nfa_distance.capacity() * 4
        });
        let derived = self.derived.as_ref().map_or(0, Derived::memory_bytes);
        self.table.capacity() * 4
            + self.accepting.capacity()
            + self.distance.capacity() * 4
            + self.loops.capacity()
            + 256
            + lazy
            + derived
    }

    /// Builds the transition of `state` on `class` (lazy automata; a complete one has no unknown entry).
    #[cold]
    fn determinize(&mut self, state: u32, class: usize) -> u32 {
        if let Some(derived) = self.derived.as_mut() {
            let byte = derived.representatives[class];
            let term = derived.states[state as usize];
            let next = derived.terms.derive(term, byte);
            let next = self.intern_term(next);
            return self.record(state, class, next);
        }
        let Some(lazy) = self.lazy.as_mut() else {
            return DEAD;
        };
        let byte = lazy.representatives[class];
        lazy.begin();
        let set = Arc::clone(&lazy.sets[state as usize]);
        for &member in set.iter() {
            let target = match lazy.nfa.state(member.into_state_id()) {
                State::ByteRange { trans } => trans.matches_byte(byte).then_some(trans.next),
                State::Sparse(sparse) => sparse.matches_byte(byte),
                State::Dense(dense) => dense.matches_byte(byte),
                _ => None,
            };
            if let Some(target) = target {
                lazy.close(target.as_u32());
            }
        }
        let next = self.intern();
        self.record(state, class, next)
    }

    /// The state of `term` (built now if new; [`DEAD`] for the empty language), or `None` when a limit
    /// is hit (recorded in `failed`).
    fn intern_term(&mut self, term: TermId) -> Option<u32> {
        let derived = self
            .derived
            .as_mut()
            .expect("intern_term is derivative-only");
        if term == NOTHING {
            return Some(DEAD);
        }
        if let Some(&id) = derived.ids.get(&term) {
            return Some(id);
        }
        let id = derived.states.len();
        if id >= derived.limits.dfa_states {
            self.failed = Some(states_limit(id));
            return None;
        }
        let grown = derived.memory_bytes().saturating_sub(derived.base_bytes) + STATE_BYTES;
        let capacity = grown_capacity(&self.table, self.class_count);
        if grown + capacity * 4 > derived.limits.dfa_bytes {
            self.failed = Some(bytes_limit(derived.limits.dfa_bytes, id));
            return None;
        }
        derived.ids.insert(term, id as u32);
        derived.states.push(term);
        push_row(&mut self.table, capacity, self.class_count);
        self.accepting.push(derived.terms.nullable(term));
        self.distance.push(derived.terms.distance(term));
        self.loops.push(0);
        Some(id as u32)
    }

    /// The state of the set in the scratch `members` (built now if new; [`DEAD`] when it is empty), or
    /// `None` when a limit is hit (recorded in `failed`).
    fn intern(&mut self) -> Option<u32> {
        let lazy = self.lazy.as_mut().expect("intern is lazy-only");
        if lazy.members.is_empty() {
            return Some(DEAD);
        }
        lazy.members.sort_unstable();
        if let Some(&id) = lazy.ids.get(lazy.members.as_slice()) {
            return Some(id);
        }
        let id = lazy.sets.len();
        let set_bytes = std::mem::size_of_val(lazy.members.as_slice()) + SET_HEADER_BYTES;
        let capacity = grown_capacity(&self.table, self.class_count);
        if id >= lazy.limits.dfa_states {
            self.failed = Some(states_limit(id));
            return None;
        }
        let grown = lazy.memory_bytes() + set_bytes + SET_STATE_BYTES;
        if grown + capacity * 4 > lazy.limits.dfa_bytes {
            self.failed = Some(bytes_limit(lazy.limits.dfa_bytes, id));
            return None;
        }
        let set: Arc<[u32]> = Arc::from(lazy.members.as_slice());
        let mut accepting = false;
        let mut distance = u32::MAX;
        for &member in set.iter() {
            accepting |= matches!(lazy.nfa.state(member.into_state_id()), State::Match { .. });
            distance = distance.min(lazy.nfa_distance[member as usize]);
        }
        lazy.set_bytes += set_bytes;
        lazy.ids.insert(Arc::clone(&set), id as u32);
        lazy.sets.push(set);
        push_row(&mut self.table, capacity, self.class_count);
        self.accepting.push(accepting);
        self.distance.push(distance);
        self.loops.push(0);
        Some(id as u32)
    }

    /// Whether every plain character (a Unicode scalar value of U+0020 or above other than `"` and `\`, in
    /// UTF-8) leads from `state` back to `state`, so that any text of plain characters does too. Cached
    /// per state.
    ///
    /// Cost: about 100 transitions for ASCII and a few hundred for the multi-byte lead/continuation ranges
    /// (determinized first in a lazy automaton).
    pub fn is_string_loop(&mut self, state: u32) -> bool {
        match self.loops[state as usize] {
            0 => {
                let yes = self.compute_string_loop(state);
                // A limit hit while checking means "not known to loop": the plain path is then walked.
                self.loops[state as usize] = if yes { 1 } else { 2 };
                yes
            }
            flag => flag == 1,
        }
    }

    fn compute_string_loop(&mut self, state: u32) -> bool {
        let ascii = (0x20..0x80u8).filter(|&b| b != b'"' && b != b'\\');
        for byte in ascii {
            if self.next(state, byte) != state {
                return false;
            }
        }
        // Each UTF-8 shape: the lead byte range, then the range of each continuation byte.
        const TAIL: (u8, u8) = (0x80, 0xBF);
        type Shape = (u8, u8, &'static [(u8, u8)]);
        let shapes: [Shape; 7] = [
            (0xC2, 0xDF, &[TAIL]),
            (0xE0, 0xE0, &[(0xA0, 0xBF), TAIL]),
            (0xE1, 0xEC, &[TAIL, TAIL]),
            (0xED, 0xED, &[(0x80, 0x9F), TAIL]),
            (0xEE, 0xEF, &[TAIL, TAIL]),
            (0xF0, 0xF0, &[(0x90, 0xBF), TAIL, TAIL]),
            (0xF1, 0xF4, &[TAIL, TAIL, TAIL]),
        ];
        let mut current: Vec<u32> = Vec::new();
        let mut next: Vec<u32> = Vec::new();
        for (lead_lo, lead_hi, tails) in shapes {
            // F4 allows only 80–8F next; handle it as its own shape below.
            let lead_hi = if lead_lo == 0xF1 { 0xF3 } else { lead_hi };
            current.clear();
            for lead in lead_lo..=lead_hi {
                current.push(self.next(state, lead));
            }
            if !self.follow(&mut current, &mut next, tails, state) {
                return false;
            }
        }
        current.clear();
        current.push(self.next(state, 0xF4));
        self.follow(&mut current, &mut next, &[(0x80, 0x8F), TAIL, TAIL], state)
    }

    /// Follows `tails` from the states in `current`; true when nothing dies and all end in `home`.
    fn follow(
        &mut self,
        current: &mut Vec<u32>,
        next: &mut Vec<u32>,
        tails: &[(u8, u8)],
        home: u32,
    ) -> bool {
        current.sort_unstable();
        current.dedup();
        for &(lo, hi) in tails {
            next.clear();
            for &state in current.iter() {
                if state == DEAD {
                    return false;
                }
                for byte in lo..=hi {
                    next.push(self.next(state, byte));
                }
            }
            next.sort_unstable();
            next.dedup();
            std::mem::swap(current, next);
        }
        current.iter().all(|&s| s == home)
    }
}

/// The table's capacity (entries) once one more row of `class_count` entries is pushed: unchanged when
/// it fits, otherwise doubled (or just enough, when more). The byte limits are checked against it, since
/// it is what is allocated and what [`Automaton::memory_bytes`] reports.
fn grown_capacity(table: &Vec<u32>, class_count: usize) -> usize {
    let need = table.len() + class_count;
    if need <= table.capacity() {
        table.capacity()
    } else {
        need.max(2 * table.capacity())
    }
}

/// Pushes a row of unknown transitions, growing the table to exactly `capacity` (from [`grown_capacity`])
/// when it must grow, so that the checked capacity is the allocated one.
fn push_row(table: &mut Vec<u32>, capacity: usize, class_count: usize) {
    if capacity > table.capacity() {
        table.reserve_exact(capacity - table.len());
    }
    table.extend(std::iter::repeat_n(UNKNOWN, class_count));
}

/// Bytes a derivative state holds besides its table row: its term id and its map entry.
const STATE_BYTES: usize = 16;

impl Derived {
    /// The terms, each state's term and the term → state map (its capacity, a control byte per bucket).
    fn memory_bytes(&self) -> usize {
        self.terms.memory_bytes() + self.states.capacity() * 4 + table_bytes(&self.ids)
    }
}

/// Bytes a set's allocation holds besides its members: the two reference counts.
const SET_HEADER_BYTES: usize = 16;

/// Bytes a lazy state holds besides its table row and its set: its entry in `sets` and in `ids`.
const SET_STATE_BYTES: usize =
    std::mem::size_of::<Arc<[u32]>>() + std::mem::size_of::<(Arc<[u32]>, u32)>() + 1;

fn states_limit(states: usize) -> Error {
    Error::LimitExceeded {
        limit: "max_dfa_states",
        detail: format!(
            "the lazily built DFA reached {states} states, the limit; raise `max_dfa_states` or simplify \
             the constraint"
        ),
    }
}

fn bytes_limit(limit: usize, states: usize) -> Error {
    Error::LimitExceeded {
        limit: "max_dfa_bytes",
        detail: format!(
            "the lazily built DFA needs more than {limit} bytes ({states} states); raise `max_dfa_bytes` \
             or simplify the constraint"
        ),
    }
}

impl Lazy {
    /// The sets (their allocations and the list of them) and the set → state map (its capacity, a
    /// control byte per bucket); the NFA and the scratch are not counted.
    fn memory_bytes(&self) -> usize {
        self.set_bytes
            + self.sets.capacity() * std::mem::size_of::<Arc<[u32]>>()
            + table_bytes(&self.ids)
    }

    /// Starts a new scratch set.
    fn begin(&mut self) {
        self.members.clear();
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.mark.fill(0);
            self.epoch = 1;
        }
    }

    /// Adds the epsilon closure of NFA state `from` to the scratch set: the byte-consuming and match
    /// states reached through unions and captures, leaving out those that cannot reach a match.
    fn close(&mut self, from: u32) {
        self.stack.push(from);
        while let Some(id) = self.stack.pop() {
            if self.mark[id as usize] == self.epoch {
                continue;
            }
            self.mark[id as usize] = self.epoch;
            if self.nfa_distance[id as usize] == u32::MAX {
                continue;
            }
            match self.nfa.state(id.into_state_id()) {
                State::ByteRange { .. }
                | State::Sparse(_)
                | State::Dense(_)
                | State::Match { .. } => self.members.push(id),
                State::Union { alternates } => {
                    self.stack
                        .extend(alternates.iter().rev().map(|s| s.as_u32()));
                }
                State::BinaryUnion { alt1, alt2 } => {
                    self.stack.push(alt2.as_u32());
                    self.stack.push(alt1.as_u32());
                }
                State::Capture { next, .. } => self.stack.push(next.as_u32()),
                // Refused by `supports_lazy`; Fail reaches no match (and has no distance).
                State::Look { .. } | State::Fail => {}
            }
        }
    }
}

/// Converts a stored NFA state id back.
trait IntoStateId {
    fn into_state_id(self) -> regex_automata::util::primitives::StateID;
}

impl IntoStateId for u32 {
    #[inline]
    fn into_state_id(self) -> regex_automata::util::primitives::StateID {
        regex_automata::util::primitives::StateID::new_unchecked(self as usize)
    }
}

/// Per NFA state, the fewest bytes to a match state (`u32::MAX`: none): a 0-1 breadth-first search
/// backwards from the match states, epsilon edges costing nothing and byte edges one.
fn nfa_distances(nfa: &NFA) -> Vec<u32> {
    let count = nfa.states().len();
    // Reverse edges in compressed rows: (source, cost).
    let mut edges: Vec<(u32, u32, u32)> = Vec::new(); // (target, source, cost)
    for (source, state) in nfa.states().iter().enumerate() {
        let source = source as u32;
        let mut push = |target: regex_automata::util::primitives::StateID, cost: u32| {
            edges.push((target.as_u32(), source, cost));
        };
        match state {
            State::ByteRange { trans } => push(trans.next, 1),
            State::Sparse(sparse) => {
                for t in sparse.transitions.iter() {
                    push(t.next, 1);
                }
            }
            State::Dense(dense) => {
                for &t in dense.transitions.iter() {
                    if t != regex_automata::util::primitives::StateID::ZERO {
                        push(t, 1);
                    }
                }
            }
            State::Union { alternates } => {
                for &t in alternates.iter() {
                    push(t, 0);
                }
            }
            State::BinaryUnion { alt1, alt2 } => {
                push(*alt1, 0);
                push(*alt2, 0);
            }
            State::Capture { next, .. } | State::Look { next, .. } => push(*next, 0),
            State::Fail | State::Match { .. } => {}
        }
    }
    let mut offsets = vec![0u32; count + 1];
    for &(target, _, _) in &edges {
        offsets[target as usize + 1] += 1;
    }
    for i in 0..count {
        offsets[i + 1] += offsets[i];
    }
    let mut fill = offsets.clone();
    let mut reverse = vec![(0u32, 0u32); edges.len()];
    for &(target, source, cost) in &edges {
        reverse[fill[target as usize] as usize] = (source, cost);
        fill[target as usize] += 1;
    }
    drop(edges);
    let mut distance = vec![u32::MAX; count];
    let mut queue = std::collections::VecDeque::new();
    for (id, state) in nfa.states().iter().enumerate() {
        if matches!(state, State::Match { .. }) {
            distance[id] = 0;
            queue.push_back(id as u32);
        }
    }
    while let Some(id) = queue.pop_front() {
        let d = distance[id as usize];
        let (lo, hi) = (offsets[id as usize], offsets[id as usize + 1]);
        for &(source, cost) in &reverse[lo as usize..hi as usize] {
            let through = d + cost;
            if through < distance[source as usize] {
                distance[source as usize] = through;
                if cost == 0 {
                    queue.push_front(source);
                } else {
                    queue.push_back(source);
                }
            }
        }
    }
    distance
}

/// Compiles `pattern` into the DFA the index walks: lazy as `how` asks when the regex has no look-around,
/// else the trimmed minimal DFA.
pub(crate) fn build(pattern: &str, limits: DfaLimits, how: Determinize) -> Result<Automaton> {
    if how == Determinize::Derivatives
        && let Some((terms, root)) = Terms::parse(pattern, limits.nfa_bytes)?
    {
        return Automaton::derived(terms, root, limits);
    }
    let nfa = ByteDfa::nfa(pattern, limits)?;
    if how != Determinize::Complete && Automaton::supports_lazy(&nfa) {
        return Automaton::lazy(nfa, limits);
    }
    Ok(Automaton::complete(ByteDfa::from_nfa(&nfa, limits)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::decoding::dfa::test_limits as limits;

    /// Derivative, lazy NFA and complete automata of `pattern`.
    fn all(pattern: &str) -> [Automaton; 3] {
        [
            build(pattern, limits(), Determinize::Derivatives).unwrap(),
            build(pattern, limits(), Determinize::Nfa).unwrap(),
            build(pattern, limits(), Determinize::Complete).unwrap(),
        ]
    }

    fn accepts(dfa: &mut Automaton, text: &[u8]) -> bool {
        let start = dfa.start();
        let state = dfa.walk(start, text);
        dfa.is_accepting(state)
    }

    #[test]
    fn lazy_and_complete_agree_on_membership_and_distance() {
        let pattern = r#"\{"k":(?:"[a-c]{0,3}"|[0-9]+)(?:,"z":(?:true|false))?\}"#;
        let [derived, nfa, complete] = all(pattern);
        assert!(derived.is_derived() && nfa.is_lazy() && !nfa.is_derived() && !complete.is_lazy());
        for mut lazy in [derived, nfa] {
            let mut complete = build(pattern, limits(), Determinize::Complete).unwrap();
            assert_eq!(lazy.len(), 1, "only the start state is built");
            let texts: [&[u8]; 8] = [
                br#"{"k":"ab"}"#,
                br#"{"k":12,"z":true}"#,
                br#"{"k":"abcd"}"#,
                br#"{"k":"#,
                br#"{"k":"a","z":"#,
                b"",
                br#"{"k":1}x"#,
                br#"{"q":1}"#,
            ];
            for text in texts {
                assert_eq!(accepts(&mut lazy, text), accepts(&mut complete, text));
                for cut in 0..=text.len() {
                    let (a, b) = (lazy.start(), complete.start());
                    let (a, b) = (lazy.walk(a, &text[..cut]), complete.walk(b, &text[..cut]));
                    assert_eq!(a == DEAD, b == DEAD, "{:?}", &text[..cut]);
                    assert_eq!(lazy.distance(a), complete.distance(b));
                }
            }
            assert!(lazy.max_distance() >= complete.max_distance());
            assert!(lazy.take_failure().is_none());
        }
    }

    #[test]
    fn literal_alternations_become_tries_with_the_same_language() {
        let words = [
            "", "a", "ab", "abc", "abd", "b", "ba", "é", "éa", "\\\\x", "x\\-y",
        ];
        let pattern = words.join("|");
        let [mut derived, _, mut complete] = all(&pattern);
        let texts = [
            "", "a", "ab", "abc", "abd", "abe", "b", "ba", "bb", "é", "éa", "\\x", "x-y", "x", "c",
        ];
        for text in texts {
            assert_eq!(
                accepts(&mut derived, text.as_bytes()),
                accepts(&mut complete, text.as_bytes()),
                "{text}"
            );
            for cut in 0..=text.len() {
                let a = derived.start();
                let a = derived.walk(a, &text.as_bytes()[..cut]);
                let b = complete.start();
                let b = complete.walk(b, &text.as_bytes()[..cut]);
                assert_eq!(derived.distance(a), complete.distance(b), "{text} {cut}");
            }
        }
        // A large enum: its start and first bytes are cheap, not one step per alternative.
        let many: Vec<String> = (0..20_000).map(|i| format!("\"value-{i}\"")).collect();
        let mut dfa = build(&many.join("|"), limits(), Determinize::Derivatives).unwrap();
        assert!(accepts(&mut dfa, b"\"value-19999\""));
        assert!(!accepts(&mut dfa, b"\"value-20000\""));
        assert!(!accepts(&mut dfa, b"\"value-\""));
    }

    #[test]
    fn states_that_cannot_finish_are_dead_in_both() {
        // After `x`, and after `xz`, nothing can match: both are dead, not live states with no way on.
        for mut dfa in all("y|x[a&&b]|xz[a&&b]") {
            let start = dfa.start();
            assert_eq!(dfa.next(start, b'x'), DEAD);
            assert!(accepts(&mut dfa, b"y"));
        }
        let lazy = build("[a&&b]", limits(), Determinize::Derivatives).unwrap();
        assert_eq!(lazy.start(), DEAD);
    }

    /// Terms over their limit leave the regex to the NFA under the same limit: the terms of `\w` (the
    /// UTF-8 sequences of every Unicode word character, about 290 kB) outgrow 100 kB where its NFA (about
    /// 36 kB) does not, and an anchor after the point where the terms stopped is read by the NFA.
    #[test]
    fn terms_over_their_limit_leave_the_regex_to_the_nfa() {
        let mut small = limits();
        small.nfa_bytes = 100_000;
        let mut anchored = build(r"\w{2}$", small, Determinize::Derivatives).unwrap();
        assert!(!anchored.is_lazy());
        assert!(accepts(&mut anchored, "aé".as_bytes()));
        assert!(!accepts(&mut anchored, b"a-"));
        let mut plain = build(r"\w{2}", small, Determinize::Derivatives).unwrap();
        assert!(plain.is_lazy() && !plain.is_derived());
        assert!(accepts(&mut plain, "é1".as_bytes()));
        // Over the NFA's limit too: its typed error.
        small.nfa_bytes = 1_000;
        assert!(matches!(
            build(r"\w{2}$", small, Determinize::Derivatives),
            Err(Error::LimitExceeded {
                limit: "max_nfa_bytes",
                ..
            })
        ));
    }

    #[test]
    fn look_around_falls_back_to_the_complete_dfa() {
        let dfa = build(r"a(?-u:\b)", limits(), Determinize::Derivatives).unwrap();
        assert!(!dfa.is_lazy());
    }

    #[test]
    fn lazy_limits_are_typed_and_leave_the_automaton_usable() {
        let mut small = limits();
        small.dfa_states = 3;
        for how in [Determinize::Derivatives, Determinize::Nfa] {
            let mut dfa = build("[0-9]{10}", small, how).unwrap();
            let start = dfa.start();
            let one = dfa.next(start, b'1');
            let two = dfa.next(one, b'2');
            assert!(one != DEAD && two != DEAD && dfa.take_failure().is_none());
            assert_eq!(dfa.next(two, b'3'), DEAD);
            assert!(matches!(
                dfa.take_failure(),
                Some(Error::LimitExceeded {
                    limit: "max_dfa_states",
                    ..
                })
            ));
            // Known transitions still work, and the failed one is not cached as dead.
            assert_eq!(dfa.next(start, b'1'), one);
            assert_eq!(dfa.next(two, b'3'), DEAD);
            assert!(dfa.take_failure().is_some());
            let mut small = limits();
            small.dfa_bytes = 400;
            let mut dfa = build("[0-9]{10}", small, how).unwrap();
            let mut state = dfa.start();
            let mut steps = 0;
            while state != DEAD && steps < 10 {
                state = dfa.next(state, b'1');
                steps += 1;
            }
            assert!(state == DEAD && steps < 10);
            assert!(matches!(
                dfa.take_failure(),
                Some(Error::LimitExceeded {
                    limit: "max_dfa_bytes",
                    ..
                })
            ));
            assert!(dfa.memory_bytes() > 0);
        }
    }

    #[test]
    fn the_byte_limit_holds_for_the_allocated_table() {
        // Many byte classes, so that rows outweigh the rest. Every limit, from a few rows up: the table's capacity (what growth allocated, what
        // memory_bytes reports) stays within max_dfa_bytes, not only its length.
        for how in [Determinize::Derivatives, Determinize::Nfa] {
            let mut hit = 0;
            for dfa_bytes in (64..20_000).step_by(61) {
                let mut small = limits();
                small.dfa_bytes = dfa_bytes;
                // Under a few rows not even the start state fits: a typed error.
                let Ok(mut dfa) = build("[13579bdfhjlnprtvxz]{400}", small, how) else {
                    continue;
                };
                let mut state = dfa.start();
                while state != DEAD {
                    state = dfa.next(state, b'1');
                }
                if dfa.take_failure().is_some() {
                    hit += 1;
                }
                assert!(
                    dfa.table.capacity() * 4 <= dfa_bytes,
                    "{how:?}: {} table bytes allocated under a {dfa_bytes}-byte limit",
                    dfa.table.capacity() * 4
                );
            }
            assert!(hit > 200, "{how:?}: the limit was hit only {hit} times");
        }
    }

    #[test]
    fn string_body_loops_are_recognised() {
        let body = r#""(?:[^"\\\x00-\x1F]|\\["\\/bfnrt])*""#;
        for mut dfa in all(body) {
            let start = dfa.start();
            let inside = dfa.next(start, b'"');
            assert!(dfa.is_string_loop(inside));
            assert!(!dfa.is_string_loop(start));
            let escape = dfa.next(inside, b'\\');
            assert!(!dfa.is_string_loop(escape));
        }
        // A class missing one character is not a loop, nor is a body without 4-byte characters.
        for pattern in [
            r#""[^"\\\x00-\x1Fé]*""#,
            r#""[^"\\\x00-\x1F\x{10000}-\x{10FFFF}]*""#,
        ] {
            for mut dfa in all(pattern) {
                let start = dfa.start();
                let inside = dfa.next(start, b'"');
                assert!(!dfa.is_string_loop(inside));
            }
        }
    }

    #[test]
    fn utf8_classes_walk_bytes_lazily() {
        for how in [Determinize::Derivatives, Determinize::Nfa] {
            let mut dfa = build("[^\"]*", limits(), how).unwrap();
            assert!(dfa.is_lazy());
            assert!(accepts(&mut dfa, "héllo ☃ 😀".as_bytes()));
            assert!(!accepts(&mut dfa, &[0x80]));
            let start = dfa.start();
            let partial = dfa.walk(start, &[0xE2, 0x98]);
            assert_ne!(partial, DEAD);
            assert!(!dfa.is_accepting(partial));
            assert_eq!(dfa.distance(partial), 1);
        }
    }
}
