//! Regex → a compact, trimmed byte DFA (built with `regex-automata`, never by hand).
//!
//! `regex-automata` determinizes the pattern into an anchored dense DFA with byte classes and
//! [`MatchKind::All`] (the whole language, not leftmost-first: a match never cuts off a longer
//! continuation). We then copy the part of it reachable from the start state into our own table and trim
//! every state from which no accepting state can be reached, so "live" means "can still end in a match".

use regex_automata::dfa::{Automaton, StartKind, dense};
use regex_automata::nfa::thompson;
use regex_automata::util::primitives::StateID;
use regex_automata::util::start;
use regex_automata::{Anchored, MatchKind};

use crate::error::{Error, Result};

/// A state that cannot lead to a match; never stored in the index.
pub(crate) const DEAD: u32 = u32::MAX;

/// Size limits of one DFA construction (a view of [`super::CompileOptions`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct DfaLimits {
    pub nfa_bytes: usize,
    pub determinize_bytes: usize,
    pub dfa_bytes: usize,
    pub dfa_states: usize,
}

/// A trimmed byte DFA: states `0..len` (all reachable from start and co-reachable to a match), byte
/// classes, and a flat transition table of `len × classes` entries ([`DEAD`] for no transition).
#[derive(Clone, Debug)]
pub(crate) struct ByteDfa {
    classes: [u8; 256],
    class_count: usize,
    table: Vec<u32>,
    accepting: Vec<bool>,
    start: u32,
}

impl ByteDfa {
    /// Compiles `pattern` so that a byte string is accepted iff the whole string matches it.
    #[cfg(test)]
    pub fn build(pattern: &str, limits: DfaLimits) -> Result<ByteDfa> {
        Self::from_nfa(&Self::nfa(pattern, limits)?, limits)
    }

    /// The Thompson NFA of `pattern` (UTF-8, no capture states), bounded by `nfa_bytes`.
    pub fn nfa(pattern: &str, limits: DfaLimits) -> Result<thompson::NFA> {
        let syntax = regex_automata::util::syntax::Config::new()
            .unicode(true)
            .utf8(true);
        thompson::Compiler::new()
            .syntax(syntax)
            .configure(
                thompson::Config::new()
                    .nfa_size_limit(Some(limits.nfa_bytes))
                    .shrink(false)
                    .which_captures(thompson::WhichCaptures::None)
                    .utf8(true),
            )
            .build(pattern)
            .map_err(|err| match err.size_limit() {
                Some(limit) => Error::LimitExceeded {
                    limit: "max_nfa_bytes",
                    detail: format!("the regex's NFA needs more than {limit} bytes"),
                },
                None => Error::InvalidRegex {
                    reason: err.to_string(),
                },
            })
    }

    /// Determinizes `nfa` (whole-text semantics), trims it and minimizes it.
    pub fn from_nfa(nfa: &thompson::NFA, limits: DfaLimits) -> Result<ByteDfa> {
        let dfa = dense::Builder::new()
            .configure(
                dense::Config::new()
                    .match_kind(MatchKind::All)
                    .start_kind(StartKind::Anchored)
                    .byte_classes(true)
                    .minimize(false)
                    .determinize_size_limit(Some(limits.determinize_bytes))
                    .dfa_size_limit(Some(limits.dfa_bytes)),
            )
            .build_from_nfa(nfa)
            .map_err(|err| {
                if err.is_size_limit_exceeded() {
                    Error::LimitExceeded {
                        limit: "max_dfa_bytes",
                        detail: format!(
                            "determinizing the regex exceeded the DFA limits ({} bytes for the DFA, {} \
                             bytes while determinizing): {err}",
                            limits.dfa_bytes, limits.determinize_bytes
                        ),
                    }
                } else {
                    Error::InvalidRegex {
                        reason: err.to_string(),
                    }
                }
            })?;
        Self::from_dense(&dfa, limits.dfa_states)
    }

    fn from_dense(dfa: &dense::DFA<Vec<u32>>, max_states: usize) -> Result<ByteDfa> {
        let byte_classes = dfa.byte_classes();
        let mut classes = [0u8; 256];
        let mut representatives: Vec<u8> = Vec::new();
        for byte in 0..=255u8 {
            let class = byte_classes.get(byte);
            classes[byte as usize] = class;
            if class as usize == representatives.len() {
                representatives.push(byte);
            }
        }
        let class_count = representatives.len();
        let start = dfa
            .start_state(&start::Config::new().anchored(Anchored::Yes))
            .map_err(|err| Error::InvalidRegex {
                reason: format!("no anchored start state: {err}"),
            })?;

        // Forward pass: number the states reachable from start (breadth first).
        let mut ids: std::collections::HashMap<StateID, u32> = std::collections::HashMap::new();
        let mut order: Vec<StateID> = Vec::new();
        let is_dead = |s: StateID| dfa.is_dead_state(s) || dfa.is_quit_state(s);
        let mut raw_table: Vec<u32> = Vec::new();
        if !is_dead(start) {
            ids.insert(start, 0);
            order.push(start);
        }
        let mut next = 0;
        while next < order.len() {
            let state = order[next];
            next += 1;
            for &byte in &representatives {
                let target = dfa.next_state(state, byte);
                if is_dead(target) {
                    raw_table.push(DEAD);
                    continue;
                }
                let id = match ids.get(&target) {
                    Some(&id) => id,
                    None => {
                        let id = order.len() as u32;
                        ids.insert(target, id);
                        order.push(target);
                        id
                    }
                };
                raw_table.push(id);
            }
        }
        let raw_accepting: Vec<bool> = order
            .iter()
            .map(|&s| dfa.is_match_state(dfa.next_eoi_state(s)))
            .collect();

        // Backward pass: keep the states from which an accepting state is reachable.
        let n = order.len();
        let mut reverse: Vec<Vec<u32>> = vec![Vec::new(); n];
        for state in 0..n {
            for class in 0..class_count {
                let target = raw_table[state * class_count + class];
                if target != DEAD {
                    reverse[target as usize].push(state as u32);
                }
            }
        }
        let mut live = raw_accepting.clone();
        let mut stack: Vec<u32> = (0..n as u32).filter(|&s| live[s as usize]).collect();
        while let Some(state) = stack.pop() {
            for &source in &reverse[state as usize] {
                if !live[source as usize] {
                    live[source as usize] = true;
                    stack.push(source);
                }
            }
        }

        // Renumber the live states densely (start stays 0 when live) and rewrite the table.
        let mut renumber = vec![DEAD; n];
        let mut count = 0u32;
        for (state, &is_live) in live.iter().enumerate() {
            if is_live {
                renumber[state] = count;
                count += 1;
            }
        }
        let mut table = Vec::with_capacity(count as usize * class_count);
        let mut accepting = Vec::with_capacity(count as usize);
        for state in 0..n {
            if !live[state] {
                continue;
            }
            accepting.push(raw_accepting[state]);
            for class in 0..class_count {
                let target = raw_table[state * class_count + class];
                table.push(if target == DEAD {
                    DEAD
                } else {
                    renumber[target as usize]
                });
            }
        }
        let start = if n > 0 { renumber[0] } else { DEAD };
        let dfa = ByteDfa {
            classes,
            class_count,
            table,
            accepting,
            start,
        }
        .minimized();
        if dfa.len() > max_states {
            return Err(Error::LimitExceeded {
                limit: "max_dfa_states",
                detail: format!(
                    "the minimal DFA has {} states, more than {max_states}",
                    dfa.len()
                ),
            });
        }
        Ok(dfa)
    }

    /// Merges equivalent states (Hopcroft's partition refinement: start from accepting / not accepting,
    /// and split every block by the states whose transition on some class leads into a splitter block,
    /// always queueing the smaller half). Schema regexes determinize into many equivalent states (one per
    /// way of reaching the same remainder), and every state costs a trie walk.
    ///
    /// Cost: O(classes × states × log states) (Moore's round-by-round refinement took a round per byte of
    /// the longest distinguishing suffix: 70 s for the 60,000 states of a `maxLength: 3000` string).
    fn minimized(self) -> ByteDfa {
        let n = self.len();
        if n == 0 {
            return self;
        }
        let k = self.class_count;
        // State `n` is the sink every DEAD transition goes to.
        let total = n + 1;
        let target = |state: usize, class: usize| -> usize {
            if state == n {
                return n;
            }
            match self.table[state * k + class] {
                DEAD => n,
                t => t as usize,
            }
        };
        // Predecessors of each state with the class of the edge (compressed rows).
        let mut offsets = vec![0u32; total + 1];
        for state in 0..total {
            for class in 0..k {
                offsets[target(state, class) + 1] += 1;
            }
        }
        for i in 0..total {
            offsets[i + 1] += offsets[i];
        }
        let mut fill = offsets.clone();
        let mut preds: Vec<(u32, u32)> = vec![(0, 0); total * k];
        for state in 0..total {
            for class in 0..k {
                let t = target(state, class);
                preds[fill[t] as usize] = (state as u32, class as u32);
                fill[t] += 1;
            }
        }
        drop(fill);

        // The refinable partition: `elems` grouped by block, each block a range `first..end` whose
        // marked members sit in `first..mid`.
        let accepting = |state: usize| state < n && self.accepting[state];
        let mut elems: Vec<u32> = (0..total as u32).collect();
        elems.sort_by_key(|&s| !accepting(s as usize));
        let split_at = elems.partition_point(|&s| accepting(s as usize)) as u32;
        let mut loc = vec![0u32; total];
        for (i, &s) in elems.iter().enumerate() {
            loc[s as usize] = i as u32;
        }
        let (mut first, mut end): (Vec<u32>, Vec<u32>) = (Vec::new(), Vec::new());
        let mut block = vec![0u32; total];
        for (lo, hi) in [(0, split_at), (split_at, total as u32)] {
            if lo < hi {
                for &s in &elems[lo as usize..hi as usize] {
                    block[s as usize] = first.len() as u32;
                }
                first.push(lo);
                end.push(hi);
            }
        }
        let mut mid = first.clone();
        let mut queued = vec![true; first.len()];
        let mut work: Vec<u32> = (0..first.len() as u32).collect();
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); k];
        let mut splitter: Vec<u32> = Vec::new();
        let mut touched: Vec<u32> = Vec::new();
        while let Some(a) = work.pop() {
            queued[a as usize] = false;
            splitter.clear();
            splitter
                .extend_from_slice(&elems[first[a as usize] as usize..end[a as usize] as usize]);
            for &q in &splitter {
                let q = q as usize;
                for &(p, class) in &preds[offsets[q] as usize..offsets[q + 1] as usize] {
                    buckets[class as usize].push(p);
                }
            }
            for bucket in buckets.iter_mut() {
                if bucket.is_empty() {
                    continue;
                }
                // Mark the predecessors: move each to the marked front of its block.
                for &p in bucket.iter() {
                    let b = block[p as usize] as usize;
                    let at = loc[p as usize];
                    if at < mid[b] {
                        continue;
                    }
                    if mid[b] == first[b] {
                        touched.push(b as u32);
                    }
                    let other = elems[mid[b] as usize];
                    elems.swap(at as usize, mid[b] as usize);
                    loc[other as usize] = at;
                    loc[p as usize] = mid[b];
                    mid[b] += 1;
                }
                bucket.clear();
                for b in touched.drain(..) {
                    let b = b as usize;
                    if mid[b] == end[b] {
                        mid[b] = first[b];
                        continue;
                    }
                    // Split: the marked part becomes a new block.
                    let z = first.len();
                    first.push(first[b]);
                    end.push(mid[b]);
                    mid.push(first[b]);
                    first[b] = mid[b];
                    for &s in &elems[first[z] as usize..end[z] as usize] {
                        block[s as usize] = z as u32;
                    }
                    let smaller = if end[z] - first[z] <= end[b] - first[b] {
                        z
                    } else {
                        b
                    };
                    let add = if queued[b] { z } else { smaller };
                    queued.push(false);
                    if !queued[add] {
                        queued[add] = true;
                        work.push(add as u32);
                    }
                }
            }
        }
        let blocks = first.len() - 1; // the sink's block is not a state
        if blocks == n {
            return self;
        }
        // Number blocks in order of first appearance so the start state (0) stays 0.
        let mut order = vec![DEAD; first.len()];
        let mut count = 0u32;
        for &b in &block[..n] {
            let b = b as usize;
            if order[b] == DEAD {
                order[b] = count;
                count += 1;
            }
        }
        let count = count as usize;
        let mut table = vec![DEAD; count * k];
        let mut accepting = vec![false; count];
        for state in 0..n {
            let b = order[block[state] as usize] as usize;
            accepting[b] = self.accepting[state];
            for (class, &t) in self.row(state as u32).iter().enumerate() {
                table[b * k + class] = if t == DEAD {
                    DEAD
                } else {
                    order[block[t as usize] as usize]
                };
            }
        }
        ByteDfa {
            classes: self.classes,
            class_count: k,
            table,
            accepting,
            start: order[block[self.start as usize] as usize],
        }
    }

    /// The start state, or [`DEAD`] when the language is empty.
    #[cfg(test)]
    pub fn start(&self) -> u32 {
        self.start
    }

    /// Number of live states.
    pub fn len(&self) -> usize {
        self.accepting.len()
    }

    /// The state after `byte` from `state` ([`DEAD`] when none). `state` must be live.
    #[cfg(test)]
    #[inline]
    pub fn next(&self, state: u32, byte: u8) -> u32 {
        self.table[state as usize * self.class_count + self.classes[byte as usize] as usize]
    }

    /// The state after `bytes` from `state`, or [`DEAD`].
    #[cfg(test)]
    #[inline]
    pub fn walk(&self, mut state: u32, bytes: &[u8]) -> u32 {
        for &byte in bytes {
            if state == DEAD {
                return DEAD;
            }
            state = self.next(state, byte);
        }
        state
    }

    /// Whether the text read so far, ending in `state`, matches the whole pattern.
    #[cfg(test)]
    #[inline]
    pub fn is_accepting(&self, state: u32) -> bool {
        self.accepting[state as usize]
    }

    /// For every live state, the fewest bytes that lead from it to an accepting state (0 when it accepts).
    ///
    /// Cost: one reverse breadth-first search, states × byte classes.
    pub fn distances_to_accept(&self) -> Vec<u32> {
        let n = self.len();
        let mut preds: Vec<Vec<u32>> = vec![Vec::new(); n];
        for state in 0..n as u32 {
            for &next in self.row(state) {
                if next != DEAD {
                    preds[next as usize].push(state);
                }
            }
        }
        let mut distance = vec![u32::MAX; n];
        let mut queue = std::collections::VecDeque::new();
        for (state, slot) in distance.iter_mut().enumerate() {
            if self.accepting[state] {
                *slot = 0;
                queue.push_back(state as u32);
            }
        }
        while let Some(state) = queue.pop_front() {
            let d = distance[state as usize] + 1;
            for &prev in &preds[state as usize] {
                if distance[prev as usize] == u32::MAX {
                    distance[prev as usize] = d;
                    queue.push_back(prev);
                }
            }
        }
        distance
    }

    /// Byte → class map, class count, transition table, accepting flags and start state.
    pub fn into_parts(self) -> ([u8; 256], usize, Vec<u32>, Vec<bool>, u32) {
        (
            self.classes,
            self.class_count,
            self.table,
            self.accepting,
            self.start,
        )
    }

    /// Row of `state` in the table, indexed by byte class.
    #[inline]
    pub(crate) fn row(&self, state: u32) -> &[u32] {
        let at = state as usize * self.class_count;
        &self.table[at..at + self.class_count]
    }
}

/// The limits the automata's unit tests build under (`dfa.rs`, `automaton.rs`).
#[cfg(test)]
pub(crate) fn test_limits() -> DfaLimits {
    DfaLimits {
        nfa_bytes: 1 << 24,
        determinize_bytes: 1 << 26,
        dfa_bytes: 1 << 26,
        dfa_states: 100_000,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::test_limits as limits;

    fn accepts(dfa: &ByteDfa, text: &[u8]) -> bool {
        let state = dfa.walk(dfa.start(), text);
        state != DEAD && dfa.is_accepting(state)
    }

    #[test]
    fn whole_match_semantics() {
        let dfa = ByteDfa::build("a|ab|abc", limits()).unwrap();
        assert!(accepts(&dfa, b"a"));
        assert!(accepts(&dfa, b"ab"));
        assert!(accepts(&dfa, b"abc"));
        assert!(!accepts(&dfa, b""));
        assert!(!accepts(&dfa, b"abcd"));
        assert!(!accepts(&dfa, b"b"));
    }

    #[test]
    fn states_that_cannot_finish_are_dead() {
        // Nothing can follow `x`, so `x` must lead to DEAD.
        let dfa = ByteDfa::build("y|x[a&&b]", limits()).unwrap();
        assert_eq!(dfa.next(dfa.start(), b'x'), DEAD);
        assert!(accepts(&dfa, b"y"));
    }

    #[test]
    fn equivalent_states_are_merged() {
        // Two branches with the same remainder: a minimal DFA needs 4 states (start, after a|b, after x,
        // after y) for `(ax|bx)y`.
        let dfa = ByteDfa::build("(?:ax|bx)y", limits()).unwrap();
        assert_eq!(dfa.len(), 4);
        assert!(accepts(&dfa, b"axy") && accepts(&dfa, b"bxy") && !accepts(&dfa, b"axx"));
        assert_eq!(dfa.next(dfa.start(), b'a'), dfa.next(dfa.start(), b'b'));
    }

    #[test]
    fn empty_language_has_no_start() {
        let dfa = ByteDfa::build("[a&&b]", limits()).unwrap();
        assert_eq!(dfa.start(), DEAD);
        assert_eq!(dfa.len(), 0);
    }

    #[test]
    fn utf8_classes_walk_bytes() {
        let dfa = ByteDfa::build("[^\"]*", limits()).unwrap();
        assert!(accepts(&dfa, "héllo ☃ 😀".as_bytes()));
        // A lone continuation byte is not UTF-8.
        assert!(!accepts(&dfa, &[0x80]));
        // A partial code point is live but not accepting.
        let partial = dfa.walk(dfa.start(), &[0xE2, 0x98]);
        assert_ne!(partial, DEAD);
        assert!(!dfa.is_accepting(partial));
    }

    #[test]
    fn bad_regex_is_invalid_regex() {
        let err = ByteDfa::build("(ab", limits()).unwrap_err();
        assert!(matches!(err, Error::InvalidRegex { .. }), "{err:?}");
    }

    #[test]
    fn size_limits_are_typed() {
        let mut small = limits();
        small.nfa_bytes = 100;
        let err = ByteDfa::build("\\w{50}", small).unwrap_err();
        assert!(
            matches!(
                err,
                Error::LimitExceeded {
                    limit: "max_nfa_bytes",
                    ..
                }
            ),
            "{err:?}"
        );
        let mut small = limits();
        small.dfa_bytes = 1000;
        let err = ByteDfa::build("[a-z]{0,30}x[a-z]{20}", small).unwrap_err();
        assert!(
            matches!(
                err,
                Error::LimitExceeded {
                    limit: "max_dfa_bytes",
                    ..
                }
            ),
            "{err:?}"
        );
        let mut small = limits();
        small.dfa_states = 5;
        let err = ByteDfa::build("[0-9]{10}", small).unwrap_err();
        assert!(
            matches!(
                err,
                Error::LimitExceeded {
                    limit: "max_dfa_states",
                    ..
                }
            ),
            "{err:?}"
        );
    }
}
