//! Hash-consed byte-level regex terms and their derivatives: the source of the derivative automaton.
//!
//! A regex becomes a graph of *terms* over bytes (byte ranges, literals, concatenation, alternation,
//! bounded or unbounded repetition), each built once (hash-consing: equal terms are one id, so the string
//! bodies, numbers and keys a schema repeats are one node). Unicode classes become their UTF-8 byte
//! sequences. Repetition stays symbolic: `r{0,3000}` is one node, not 3,000 copies.
//!
//! The derivative of a term by a byte is the term of what may follow that byte (Brzozowski). It only looks
//! at the front of a concatenation, so the first states of a huge regex cost what its first bytes need.
//! Alternations are kept flat, sorted and without duplicates (associativity, commutativity, idempotence),
//! and a derivative whose head is an alternation is distributed over it (Antimirov's partial derivatives),
//! so the terms reachable by derivatives are finitely many: each automaton state is one term.
//!
//! Every term denotes a non-empty language except [`NOTHING`] (constructors turn every empty case into
//! it), so a term is live exactly when it is not [`NOTHING`], and its fewest bytes to a match (computed
//! when it is built, from its parts) is exact.
//!
//! The regex text comes through a small parser for the syntax the schema compiler writes (literals,
//! escapes, classes, groups, alternation, the repetition operators); anything else (flags, Unicode
//! property classes, nested class operations) goes through `regex-syntax`'s parser and is converted from
//! its `Hir`, so both read the same language. Look-around cannot be a term: such a regex is left to the
//! Thompson NFA (`None` from [`Terms::parse`]).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use regex_syntax::hir::{Class, ClassUnicode, Hir, HirKind};
use regex_syntax::utf8::Utf8Sequences;

use crate::error::{Error, Result};

mod parse;

use parse::Parser;

/// A term's id in its [`Terms`].
pub(crate) type TermId = u32;

/// The empty language (no text matches).
pub(crate) const NOTHING: TermId = 0;
/// The empty text alone.
pub(crate) const EMPTY: TermId = 1;

/// No upper bound (repetition), or no match (distance).
const UNBOUNDED: u32 = u32::MAX;

/// Group nesting the own parser reads (well under `regex-syntax`'s nest limit of 250, which also counts
/// repetitions; deeper text goes to `regex-syntax`, which decides).
const NEST_LIMIT: usize = 100;

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum Term {
    Nothing,
    Empty,
    /// One byte in `lo..=hi`.
    Bytes(u8, u8),
    /// These bytes (at least two).
    Literal(Box<[u8]>),
    /// `head` then `tail`; `head` is never a concatenation (right-nested), neither is empty.
    Concat(TermId, TermId),
    /// Any of at least two terms, sorted, distinct, none of them an alternation or [`NOTHING`].
    Alt(Box<[TermId]>),
    /// `body` between `min` and `max` ([`UNBOUNDED`]) times; `min` is 0 when `body` matches the empty text.
    Repeat(TermId, u32, u32),
}

/// What is known about a term when it is built.
#[derive(Clone, Copy, Debug)]
struct Info {
    nullable: bool,
    /// Fewest bytes to a match (`UNBOUNDED` only for [`NOTHING`]).
    distance: u32,
    /// At least the distance of this term and of every term derivatives reach from it.
    reach: u32,
}

/// A fast multiplicative hasher for term keys (ids and short byte strings; no untrusted collision risk
/// beyond slowness).
#[derive(Default, Clone, Copy)]
struct TermHasher(u64);

impl TermHasher {
    #[inline]
    fn add(&mut self, word: u64) {
        self.0 = (self.0.rotate_left(5) ^ word).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

impl Hasher for TermHasher {
    fn write(&mut self, bytes: &[u8]) {
        let mut chunks = bytes.chunks_exact(8);
        for chunk in &mut chunks {
            self.add(u64::from_le_bytes(chunk.try_into().expect("eight bytes")));
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            let mut word = [0u8; 8];
            word[..rest.len()].copy_from_slice(rest);
            self.add(u64::from_le_bytes(word) ^ ((rest.len() as u64) << 59));
        }
    }
    fn write_u8(&mut self, n: u8) {
        self.add(u64::from(n));
    }
    fn write_u32(&mut self, n: u32) {
        self.add(u64::from(n));
    }
    fn write_u64(&mut self, n: u64) {
        self.add(n);
    }
    fn write_usize(&mut self, n: usize) {
        self.add(n as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type TermMap<K, V> = HashMap<K, V, BuildHasherDefault<TermHasher>>;

/// Bytes a hash table allocates: its buckets (capacity / 7 × 8), each an entry and a control byte. The
/// one estimate for every map whose size counts towards a limit.
pub(crate) fn table_bytes<K, V, S>(map: &HashMap<K, V, S>) -> usize {
    map.capacity() * 8 / 7 * (std::mem::size_of::<(K, V)>() + 1)
}

/// An arena of hash-consed terms.
#[derive(Debug)]
pub(crate) struct Terms {
    terms: Vec<Term>,
    info: Vec<Info>,
    ids: TermMap<Term, TermId>,
    /// Derivatives computed so far: (term, byte) → term.
    derivatives: TermMap<(TermId, u8), TermId>,
    /// Heap bytes of the terms' own payloads (literal bytes, alternation items), both copies (the arena's
    /// and the map key's), with the allocator's per-block overhead.
    payload_bytes: usize,
}

/// What the allocator adds to each heap block (header and rounding), estimated.
const HEAP_BLOCK_OVERHEAD: usize = 16;

impl Terms {
    fn new() -> Terms {
        let mut terms = Terms {
            terms: Vec::new(),
            info: Vec::new(),
            ids: TermMap::default(),
            derivatives: TermMap::default(),
            payload_bytes: 0,
        };
        let nothing = terms.intern(
            Term::Nothing,
            Info {
                nullable: false,
                distance: UNBOUNDED,
                reach: 0,
            },
        );
        let empty = terms.intern(
            Term::Empty,
            Info {
                nullable: true,
                distance: 0,
                reach: 0,
            },
        );
        debug_assert_eq!((nothing, empty), (NOTHING, EMPTY));
        terms
    }

    /// The terms of `pattern` (whole-text match) and its root, or `None` when it has look-around
    /// assertions (anchors, word boundaries), which terms cannot express, or when the terms would need more
    /// than `max_bytes`: the Thompson NFA, under the same limit, then decides (it may fit, and text past
    /// the point where the terms stopped may hold an anchor that only the NFA reads).
    ///
    /// Errors: [`Error::InvalidRegex`] for text `regex-syntax` refuses.
    pub fn parse(pattern: &str, max_bytes: usize) -> Result<Option<(Terms, TermId)>> {
        let mut terms = Terms::new();
        let mut parser = Parser::new(pattern, &mut terms, max_bytes);
        let root = match parser.alternation(0) {
            Ok(root) if parser.pos == pattern.len() => Some(root),
            Ok(_) | Err(Unparsed::Syntax) => None,
            Err(Unparsed::TooBig) => return Ok(None),
        };
        let root = match root {
            Some(root) => root,
            None => {
                // The general parser, on a fresh arena.
                terms = Terms::new();
                let hir = regex_syntax::ParserBuilder::new()
                    .unicode(true)
                    .utf8(true)
                    .build()
                    .parse(pattern)
                    .map_err(|err| Error::InvalidRegex {
                        reason: err.to_string(),
                    })?;
                match terms.hir_term(&hir, max_bytes) {
                    Ok(root) => root,
                    Err(Unparsed::Syntax | Unparsed::TooBig) => return Ok(None),
                }
            }
        };
        Ok(Some((terms, root)))
    }

    /// Terms built so far.
    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.terms.len()
    }

    /// Bytes held: the arena's and the maps' allocations (capacities, not lengths: a vector or table
    /// holds up to twice what it uses) and the terms' payloads.
    pub fn memory_bytes(&self) -> usize {
        self.terms.capacity() * std::mem::size_of::<Term>()
            + self.info.capacity() * std::mem::size_of::<Info>()
            + table_bytes(&self.ids)
            + table_bytes(&self.derivatives)
            + self.payload_bytes
    }

    /// Whether `term` matches the empty text.
    #[inline]
    pub fn nullable(&self, term: TermId) -> bool {
        self.info[term as usize].nullable
    }

    /// Fewest bytes from `term` to a match (`u32::MAX` for [`NOTHING`]).
    #[inline]
    pub fn distance(&self, term: TermId) -> u32 {
        self.info[term as usize].distance
    }

    /// At least the distance of `term` and of every term its derivatives reach.
    pub fn reach(&self, term: TermId) -> u32 {
        self.info[term as usize].reach
    }

    /// Per byte, its class: bytes of one class lead every term reachable from `root` to the same
    /// derivative (the class boundaries are those of every byte range and literal byte in the graph).
    /// Returns the map and the number of classes.
    pub fn byte_classes(&self, root: TermId) -> ([u8; 256], usize) {
        let mut boundary = [false; 257];
        let mut seen = vec![false; self.terms.len()];
        let mut stack = vec![root];
        let mut mark = |lo: u8, hi: u8| {
            boundary[lo as usize] = true;
            boundary[hi as usize + 1] = true;
        };
        while let Some(term) = stack.pop() {
            if std::mem::replace(&mut seen[term as usize], true) {
                continue;
            }
            match &self.terms[term as usize] {
                Term::Nothing | Term::Empty => {}
                &Term::Bytes(lo, hi) => mark(lo, hi),
                Term::Literal(bytes) => bytes.iter().for_each(|&b| mark(b, b)),
                &Term::Concat(head, tail) => stack.extend([head, tail]),
                Term::Alt(items) => stack.extend(items.iter().copied()),
                &Term::Repeat(body, _, _) => stack.push(body),
            }
        }
        let mut classes = [0u8; 256];
        let mut class = 0usize;
        for byte in 0..256 {
            if byte > 0 && boundary[byte] {
                class += 1;
            }
            classes[byte] = class as u8;
        }
        (classes, class + 1)
    }

    /// The derivative of `term` by `byte`: the term of every text `t` such that `byte t` matches `term`.
    /// Each (term, byte) is derived once and remembered, so that the states a walk reaches share the
    /// derivatives of their common parts (the optional members after the one just read, say).
    pub fn derive(&mut self, term: TermId, byte: u8) -> TermId {
        // The byte rules (Nothing, Empty, Bytes, Literal) live here and in `may_start_with`, and what a
        // byte comparison decides is not remembered (a lookup would cost more).
        if !self.may_start_with(term, byte) {
            return NOTHING;
        }
        match &self.terms[term as usize] {
            // `may_start_with` refused these, and checked a range's or a literal's first byte.
            Term::Nothing | Term::Empty => return NOTHING,
            Term::Bytes(..) => return EMPTY,
            Term::Literal(bytes) => {
                let rest = bytes[1..].to_vec();
                return self.literal(&rest);
            }
            Term::Alt(_) | Term::Repeat(..) | Term::Concat(..) => {}
        }
        if let Some(&known) = self.derivatives.get(&(term, byte)) {
            return known;
        }
        let derived = self.derive_new(term, byte);
        self.derivatives.insert((term, byte), derived);
        derived
    }

    /// False when `term` cannot start with `byte` as its own first byte or its head's (a byte range or
    /// literal) shows; true otherwise (it may).
    #[inline]
    fn may_start_with(&self, term: TermId, byte: u8) -> bool {
        let first = match self.terms[term as usize] {
            Term::Concat(head, _) if !self.nullable(head) => head,
            _ => term,
        };
        match &self.terms[first as usize] {
            Term::Nothing | Term::Empty => false,
            &Term::Bytes(lo, hi) => (lo..=hi).contains(&byte),
            Term::Literal(bytes) => bytes[0] == byte,
            _ => true,
        }
    }

    /// [`Terms::derive`] of a composite term (Alt, Repeat, Concat) not derived before by `byte`.
    fn derive_new(&mut self, term: TermId, byte: u8) -> TermId {
        match &self.terms[term as usize] {
            Term::Nothing | Term::Empty | Term::Bytes(..) | Term::Literal(_) => {
                unreachable!("derive decides the byte rules before the memo")
            }
            Term::Alt(items) => {
                let items = items.clone();
                let parts: Vec<TermId> =
                    items.iter().map(|&item| self.derive(item, byte)).collect();
                self.alt(parts)
            }
            &Term::Repeat(body, min, max) => {
                let head = self.derive(body, byte);
                if head == NOTHING {
                    return NOTHING;
                }
                let max = if max == UNBOUNDED { UNBOUNDED } else { max - 1 };
                let rest = self.repeat(body, min.saturating_sub(1), max);
                self.distribute(head, rest)
            }
            Term::Concat(..) => self.derive_chain(term, byte),
        }
    }

    /// The derivative of concatenation `term`: along the chain, the head's derivative then the rest, and
    /// past a nullable head the same for the rest, up to a rest whose derivative is known (iterative, so
    /// that a long chain of optional parts needs no deep stack). The rests passed are remembered too while
    /// their derivative is a term already built (no head on the way matched `byte`), which makes the next
    /// state along the chain find its derivative at once.
    fn derive_chain(&mut self, term: TermId, byte: u8) -> TermId {
        // (rest of the chain, what its head contributes).
        let mut chain: Vec<(TermId, TermId)> = Vec::new();
        let mut at = term;
        let end = loop {
            if at != term
                && let Some(&known) = self.derivatives.get(&(at, byte))
            {
                break known;
            }
            match self.terms[at as usize] {
                Term::Concat(head, tail) => {
                    let derived = self.derive(head, byte);
                    let part = if derived == NOTHING {
                        NOTHING
                    } else {
                        self.distribute(derived, tail)
                    };
                    if !self.nullable(head) {
                        break part;
                    }
                    chain.push((at, part));
                    at = tail;
                }
                _ => break self.derive(at, byte),
            }
        };
        // Back along the chain: each rest's derivative is its part or the derivatives after it.
        let mut parts: Vec<TermId> = Vec::new();
        if end != NOTHING {
            parts.push(end);
        }
        if at != term {
            // The rest that ended the walk (known already, or whose head is not nullable).
            self.derivatives.insert((at, byte), end);
        }
        for (index, &(rest, part)) in chain.iter().enumerate().rev() {
            if part != NOTHING {
                parts.push(part);
            }
            if index > 0 && parts.len() <= 1 {
                let known = parts.first().copied().unwrap_or(NOTHING);
                self.derivatives.insert((rest, byte), known);
            }
        }
        match parts.len() {
            0 => NOTHING,
            1 => parts[0],
            _ => self.alt(parts),
        }
    }

    /// `head` then `tail`, with an alternation `head` distributed: `(a|b)t` is `at|bt`.
    fn distribute(&mut self, head: TermId, tail: TermId) -> TermId {
        if tail == EMPTY {
            return head;
        }
        match &self.terms[head as usize] {
            Term::Alt(items) => {
                let items = items.clone();
                let parts: Vec<TermId> =
                    items.iter().map(|&item| self.concat(item, tail)).collect();
                self.alt(parts)
            }
            _ => self.concat(head, tail),
        }
    }

    fn intern(&mut self, term: Term, info: Info) -> TermId {
        if let Some(&id) = self.ids.get(&term) {
            return id;
        }
        let payload = match &term {
            Term::Literal(bytes) => bytes.len(),
            Term::Alt(items) => items.len() * 4,
            _ => 0,
        };
        if payload > 0 {
            self.payload_bytes += 2 * (payload.next_multiple_of(8) + HEAP_BLOCK_OVERHEAD);
        }
        let id = self.terms.len() as TermId;
        self.ids.insert(term.clone(), id);
        self.terms.push(term);
        self.info.push(info);
        id
    }

    fn bytes_range(&mut self, lo: u8, hi: u8) -> TermId {
        if lo > hi {
            return NOTHING;
        }
        self.intern(
            Term::Bytes(lo, hi),
            Info {
                nullable: false,
                distance: 1,
                reach: 1,
            },
        )
    }

    fn literal(&mut self, bytes: &[u8]) -> TermId {
        match bytes {
            [] => EMPTY,
            &[byte] => self.bytes_range(byte, byte),
            _ => {
                let len = u32::try_from(bytes.len()).unwrap_or(UNBOUNDED - 1);
                self.intern(
                    Term::Literal(bytes.into()),
                    Info {
                        nullable: false,
                        distance: len,
                        reach: len,
                    },
                )
            }
        }
    }

    /// `head` then `tail`.
    fn concat(&mut self, head: TermId, tail: TermId) -> TermId {
        if head == NOTHING || tail == NOTHING {
            return NOTHING;
        }
        if head == EMPTY {
            return tail;
        }
        if tail == EMPTY {
            return head;
        }
        // Keep the chain right-nested: (a b) t is a (b t). Iterative over the head's chain.
        let mut heads = Vec::new();
        let mut at = head;
        while let Term::Concat(first, rest) = self.terms[at as usize] {
            heads.push(first);
            at = rest;
        }
        heads.push(at);
        let mut acc = tail;
        for &part in heads.iter().rev() {
            acc = self.link(part, acc);
        }
        acc
    }

    /// One link of a chain: `head` (not a concatenation, not empty) then `tail` (not empty).
    fn link(&mut self, head: TermId, tail: TermId) -> TermId {
        let (a, b) = (self.info[head as usize], self.info[tail as usize]);
        let distance = a.distance.saturating_add(b.distance).min(UNBOUNDED - 1);
        let reach = a
            .reach
            .saturating_add(b.distance)
            .max(b.reach)
            .min(UNBOUNDED - 1);
        self.intern(
            Term::Concat(head, tail),
            Info {
                nullable: a.nullable && b.nullable,
                distance,
                reach,
            },
        )
    }

    /// Any of `parts` (flattened, sorted, deduplicated).
    fn alt(&mut self, parts: Vec<TermId>) -> TermId {
        let mut items = Vec::with_capacity(parts.len());
        for part in parts {
            match &self.terms[part as usize] {
                Term::Nothing => {}
                Term::Alt(inner) => items.extend_from_slice(inner),
                _ => items.push(part),
            }
        }
        items.sort_unstable();
        items.dedup();
        match items.len() {
            0 => NOTHING,
            1 => items[0],
            _ => {
                let mut info = Info {
                    nullable: false,
                    distance: UNBOUNDED,
                    reach: 0,
                };
                for &item in &items {
                    let i = self.info[item as usize];
                    info.nullable |= i.nullable;
                    info.distance = info.distance.min(i.distance);
                    info.reach = info.reach.max(i.reach);
                }
                self.intern(Term::Alt(items.into()), info)
            }
        }
    }

    /// Any of `terms` and of the literal `words`; many words become a trie (`ab|ac` is `a(?:b|c)`), so
    /// that a derivative of a large `enum` touches only the alternatives that share the byte.
    fn alt_with_words(&mut self, mut terms: Vec<TermId>, mut words: Vec<Vec<u8>>) -> TermId {
        if terms.is_empty() && words.len() == 1 {
            return self.literal(&words[0]);
        }
        if words.len() < TRIE_WORDS {
            for word in &words {
                let term = self.literal(word);
                terms.push(term);
            }
        } else {
            words.sort_unstable();
            words.dedup();
            let trie = self.trie(&words, 0, 0);
            terms.push(trie);
        }
        if terms.len() == 1 {
            return terms[0];
        }
        self.alt(terms)
    }

    /// The trie of `words` (sorted, distinct, sharing their first `common` bytes) past those bytes.
    fn trie(&mut self, words: &[Vec<u8>], common: usize, level: usize) -> TermId {
        let (first, last) = (&words[0][common..], &words[words.len() - 1][common..]);
        if words.len() == 1 {
            return self.literal(first);
        }
        let shared = first.iter().zip(last).take_while(|(a, b)| a == b).count();
        if shared > 0 {
            let head = self.literal(&first[..shared]);
            let rest = self.trie(words, common + shared, level);
            return self.concat(head, rest);
        }
        if level >= TRIE_DEPTH {
            let parts = words.iter().map(|w| self.literal(&w[common..])).collect();
            return self.alt(parts);
        }
        let mut parts = Vec::new();
        let mut at = 0;
        // Sorted: the word that ends here comes first.
        if words[0].len() == common {
            parts.push(EMPTY);
            at = 1;
        }
        while at < words.len() {
            let byte = words[at][common];
            let end = at + words[at..].partition_point(|w| w[common] <= byte);
            parts.push(self.trie(&words[at..end], common, level + 1));
            at = end;
        }
        self.alt(parts)
    }

    /// `body` between `min` and `max` ([`UNBOUNDED`]) times.
    fn repeat(&mut self, body: TermId, min: u32, max: u32) -> TermId {
        if max < min {
            return NOTHING;
        }
        if max == 0 || body == EMPTY {
            return EMPTY;
        }
        if body == NOTHING {
            return if min == 0 { EMPTY } else { NOTHING };
        }
        let b = self.info[body as usize];
        // A body matching the empty text makes every count down to zero possible.
        let min = if b.nullable { 0 } else { min };
        if (min, max) == (1, 1) {
            return body;
        }
        let distance = min.saturating_mul(b.distance).min(UNBOUNDED - 1);
        let reach = if min == 0 {
            b.reach
        } else {
            b.reach
                .saturating_add((min - 1).saturating_mul(b.distance))
                .min(UNBOUNDED - 1)
        };
        self.intern(
            Term::Repeat(body, min, max),
            Info {
                nullable: min == 0,
                distance,
                reach,
            },
        )
    }

    /// The UTF-8 encodings of the characters of `class`.
    fn class(&mut self, class: &ClassUnicode) -> TermId {
        let mut parts = Vec::new();
        for range in class.ranges() {
            for sequence in Utf8Sequences::new(range.start(), range.end()) {
                let mut acc = EMPTY;
                for byte_range in sequence.as_slice().iter().rev() {
                    let head = self.bytes_range(byte_range.start, byte_range.end);
                    acc = self.concat(head, acc);
                }
                parts.push(acc);
            }
        }
        self.alt(parts)
    }

    /// Converts `regex-syntax`'s `Hir` (recursion bounded by its nest limit).
    fn hir_term(&mut self, hir: &Hir, max_bytes: usize) -> std::result::Result<TermId, Unparsed> {
        if self.memory_bytes() > max_bytes {
            return Err(Unparsed::TooBig);
        }
        Ok(match hir.kind() {
            HirKind::Empty => EMPTY,
            HirKind::Literal(literal) => self.literal(&literal.0),
            HirKind::Class(Class::Unicode(class)) => self.class(class),
            HirKind::Class(Class::Bytes(class)) => {
                let parts = class
                    .ranges()
                    .iter()
                    .map(|r| self.bytes_range(r.start(), r.end()))
                    .collect();
                self.alt(parts)
            }
            HirKind::Look(_) => return Err(Unparsed::Syntax),
            HirKind::Repetition(repetition) => {
                let body = self.hir_term(&repetition.sub, max_bytes)?;
                // `UNBOUNDED` means no upper bound here: an exact count of `u32::MAX` is left to
                // the NFA (whose size limit refuses it) rather than read as unbounded.
                let max = match repetition.max {
                    None => UNBOUNDED,
                    Some(UNBOUNDED) => return Err(Unparsed::Syntax),
                    Some(max) => max,
                };
                self.repeat(body, repetition.min, max)
            }
            HirKind::Capture(capture) => self.hir_term(&capture.sub, max_bytes)?,
            HirKind::Concat(items) => {
                let parts = items
                    .iter()
                    .map(|item| self.hir_term(item, max_bytes))
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                let mut acc = EMPTY;
                for &part in parts.iter().rev() {
                    acc = self.concat(part, acc);
                }
                acc
            }
            HirKind::Alternation(items) => {
                let mut terms = Vec::new();
                let mut words = Vec::new();
                for item in items {
                    match item.kind() {
                        HirKind::Literal(literal) => words.push(literal.0.to_vec()),
                        _ => terms.push(self.hir_term(item, max_bytes)?),
                    }
                }
                self.alt_with_words(terms, words)
            }
        })
    }
}

/// Alternatives of literals that become one trie (fewer are kept as they are).
const TRIE_WORDS: usize = 4;

/// Trie levels built by recursion; the words past it stay one flat alternation.
const TRIE_DEPTH: usize = 200;

/// Why the own parser stopped.
#[derive(Debug)]
enum Unparsed {
    /// Syntax it does not read (or invalid text): `regex-syntax` decides.
    Syntax,
    /// The terms outgrew the limit.
    TooBig,
}

type Parsed<T> = std::result::Result<T, Unparsed>;

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(pattern: &str) -> (Terms, TermId) {
        Terms::parse(pattern, 1 << 26).unwrap().unwrap()
    }

    fn matches(terms: &mut Terms, root: TermId, text: &[u8]) -> bool {
        let mut at = root;
        for &byte in text {
            at = terms.derive(at, byte);
            if at == NOTHING {
                return false;
            }
        }
        terms.nullable(at)
    }

    /// Every bracketed class of up to four members from characters with a meaning in classes (`-`,
    /// `]`, `^`, `[`, `&`, `~`, `\\`) that the own parser reads means what `regex-syntax` makes of it
    /// (`[!--]` is a class difference there and `[]-z]` a leading literal `]`: both once read wrongly).
    #[test]
    fn own_class_parser_agrees_with_regex_syntax() {
        const ALPHABET: [char; 10] = ['!', '-', ']', 'a', 'z', '^', '[', '&', '~', '\\'];
        let texts: Vec<Vec<u8>> = b"!\"&-]^[az~\\m0"
            .iter()
            .map(|&b| vec![b])
            .chain([Vec::new(), b"a-".to_vec()])
            .collect();
        let mut bodies = vec![String::new()];
        let mut read = 0;
        for _ in 0..4 {
            bodies = bodies
                .iter()
                .flat_map(|body| ALPHABET.iter().map(move |&c| format!("{body}{c}")))
                .collect();
            for body in &bodies {
                let pattern = format!("[{body}]");
                let Ok(hir) = regex_syntax::parse(&pattern) else {
                    continue;
                };
                let mut own = Terms::new();
                let mut parser = Parser::new(&pattern, &mut own, usize::MAX);
                let own_root = match parser.alternation(0) {
                    Ok(root) if parser.pos == pattern.len() => root,
                    _ => continue,
                };
                read += 1;
                let mut general = Terms::new();
                let general_root = general.hir_term(&hir, usize::MAX).unwrap();
                for text in &texts {
                    assert_eq!(
                        matches(&mut own, own_root, text),
                        matches(&mut general, general_root, text),
                        "{pattern} on {:?}",
                        String::from_utf8_lossy(text)
                    );
                }
            }
        }
        assert!(read > 1000, "the own parser read only {read} classes");
    }

    /// A group or class whose text was read before is not read again, and means what reading it again
    /// would: the own parser (skipping repeats) and the `Hir` conversion (reading everything) agree on
    /// patterns made of repeated groups in different contexts.
    #[test]
    fn repeated_groups_are_read_once_and_mean_the_same() {
        let body = r#"(?:[^"\\\x00-\x1F]|\\["\\/bfnrt])"#;
        let number = "(?:-?(?:0|[1-9][0-9]*)(?:\\.[0-9]+)?)";
        for pattern in [
            format!(r#"\{{"a":"{body}*","b":{number},"c":\[(?:"{body}*"(?:,"{body}*")*)?\]\}}"#),
            format!("(?:{number}|x{number}y|(?:{number}){{2,3}})+"),
            format!("{body}{body}?(?:{body}|[ab])*[^a]"),
        ] {
            let mut own = Terms::new();
            let mut parser = Parser::new(&pattern, &mut own, usize::MAX);
            let own_root = parser.alternation(0).unwrap();
            assert_eq!(parser.pos, pattern.len());
            assert!(
                parser.read.len() >= 2,
                "{pattern}: {} texts read",
                parser.read.len()
            );
            let mut general = Terms::new();
            let hir = regex_syntax::parse(&pattern).unwrap();
            let general_root = general.hir_term(&hir, usize::MAX).unwrap();
            for text in [
                r#"{"a":"x\"y","b":-1.5,"c":[]}"#,
                r#"{"a":"","b":0,"c":["a","\n"]}"#,
                r#"{"a":"","b":01,"c":[]}"#,
                "12x3y-4",
                "x1y",
                "1212",
                "aab",
                "\\\"b",
                "\\q",
            ] {
                assert_eq!(
                    matches(&mut own, own_root, text.as_bytes()),
                    matches(&mut general, general_root, text.as_bytes()),
                    "{pattern} on {text}"
                );
            }
        }
    }

    /// Groups whose texts share their first bytes (the key they are kept by) but differ after them, more
    /// of them than are kept under one key, and a group whose text is a prefix of another one: each is
    /// read as what it is written (the candidates are compared with the text ahead, not taken by key).
    #[test]
    fn groups_with_the_same_first_bytes_are_told_apart() {
        let prefix = "(?:[ \\t\\n\\r]*,[ \\t\\n\\r]*\"common_prefix_";
        let groups: Vec<String> = (0..12)
            .map(|i| format!("{prefix}{}\":[0-9]{{{i}}})", "k".repeat(i + 1)))
            .collect();
        // Each group twice, in reverse the second time, and one nested in a longer group of the same
        // start.
        let mut pattern = format!("x{}", groups.concat());
        for group in groups.iter().rev() {
            pattern.push_str(&format!("{group}?"));
        }
        pattern.push_str(&format!("(?:{}|y)", groups[3]));
        let mut own = Terms::new();
        let mut parser = Parser::new(&pattern, &mut own, usize::MAX);
        let own_root = parser.alternation(0).unwrap();
        assert_eq!(parser.pos, pattern.len());
        let mut general = Terms::new();
        let hir = regex_syntax::parse(&pattern).unwrap();
        let general_root = general.hir_term(&hir, usize::MAX).unwrap();
        let member =
            |i: usize| format!(",\"common_prefix_{}\":{}", "k".repeat(i + 1), "7".repeat(i));
        let all: String = (0..12).map(member).collect();
        let texts = [
            format!("x{all}y"),
            format!("x{all}{}{}", member(3), member(3)),
            format!("x{all}{}{}y", member(11), member(0)),
            format!("x{all}{}{}y", member(0), member(11)),
            format!("x{all}{}", member(4)),
            format!("x{all}{}y", member(5).replace("77777", "7777")),
            format!("x{all}"),
        ];
        let mut accepted = 0;
        for text in &texts {
            let own_says = matches(&mut own, own_root, text.as_bytes());
            assert_eq!(
                own_says,
                matches(&mut general, general_root, text.as_bytes()),
                "{text}"
            );
            accepted += usize::from(own_says);
        }
        assert_eq!(accepted, 3, "accepted: the first three texts");
    }

    /// A group shorter than the longest key is found again wherever it is written: its key holds no
    /// byte past its own text, so what follows a copy does not matter.
    #[test]
    fn a_short_group_is_found_again_in_another_context() {
        let group = "(?:ab|cd|efg)";
        let pattern = format!("{group}x{group}yy{group}[0-9]{group}");
        let mut terms = Terms::new();
        let mut parser = Parser::new(&pattern, &mut terms, usize::MAX);
        let root = parser.alternation(0).unwrap();
        assert_eq!(parser.pos, pattern.len());
        let kept: usize = parser.read.values().map(Vec::len).sum();
        assert_eq!(kept, 1, "the group is read once and found three times");
        assert!(matches(&mut terms, root, b"abxcdyyefg5ab"));
        assert!(!matches(&mut terms, root, b"abxcdyyef5ab"));
    }

    /// A group read at a shallow level is read again where its copy would pass the nesting limit, so
    /// that text deeper than the own parser reads goes to `regex-syntax` as before.
    #[test]
    fn a_repeated_group_past_the_nesting_limit_is_not_taken_as_read() {
        let deep = format!("{}a{}", "(?:".repeat(60), ")".repeat(60));
        let pattern = format!("{deep}{}{deep}{}", "(?:".repeat(60), ")".repeat(60));
        let mut terms = Terms::new();
        let mut parser = Parser::new(&pattern, &mut terms, usize::MAX);
        assert!(matches!(parser.alternation(0), Err(Unparsed::Syntax)));
        // A copy that fits is taken as read.
        let pattern = format!("{deep}(?:{deep})");
        let mut terms = Terms::new();
        let mut parser = Parser::new(&pattern, &mut terms, usize::MAX);
        let root = parser.alternation(0).unwrap();
        assert!(matches(&mut terms, root, b"aa"));
    }

    /// Derivatives are remembered: deriving again builds nothing and gives the same term, and a chain of
    /// optional parts derived by a byte none of them starts with leaves each rest's derivative known.
    #[test]
    fn derivatives_are_remembered_along_chains() {
        let (mut terms, root) = parse("(?:,a)?(?:,b)?(?:,c)?(?:,d)?}");
        let after = terms.derive(root, b'}');
        assert_eq!(after, EMPTY);
        let known = terms.derivatives.len();
        let built = terms.len();
        assert_eq!(terms.derive(root, b'}'), EMPTY);
        assert_eq!((terms.derivatives.len(), terms.len()), (known, built));
        // Each rest of the chain was derived by `}` on the way: the state after `,a` finds it known.
        let comma = terms.derive(root, b',');
        let rest = terms.derive(comma, b'a');
        let known = terms.derivatives.len();
        assert_eq!(terms.derive(rest, b'}'), EMPTY);
        assert_eq!(terms.derivatives.len(), known);
        assert!(terms.memory_bytes() > 0);
        // Every remembered value is the derivative: from each rest, by `,` as well as `}`.
        let (mut terms, root) = parse("(?:,a)?(?:,b)?(?:,c)?}");
        let mut rest = root;
        while let Term::Concat(_, tail) = terms.terms[rest as usize] {
            terms.derive(rest, b',');
            terms.derive(rest, b'}');
            rest = tail;
        }
        assert_remembered_derivatives_are_fresh(&mut terms);
    }

    /// A structural copy of `term` of `from` in `into` (the same ids inside `into`'s own numbering).
    fn copy_term(from: &Terms, term: TermId, into: &mut Terms) -> TermId {
        let info = from.info[term as usize];
        let copied = match &from.terms[term as usize] {
            Term::Nothing => return NOTHING,
            Term::Empty => return EMPTY,
            leaf @ (Term::Bytes(..) | Term::Literal(_)) => leaf.clone(),
            &Term::Concat(head, tail) => {
                Term::Concat(copy_term(from, head, into), copy_term(from, tail, into))
            }
            Term::Alt(items) => {
                Term::Alt(items.iter().map(|&i| copy_term(from, i, into)).collect())
            }
            &Term::Repeat(body, min, max) => Term::Repeat(copy_term(from, body, into), min, max),
        };
        into.intern(copied, info)
    }

    /// Compares every remembered `(term, byte) -> value` of `terms` with the derivative a new `Terms`
    /// (an empty memo) computes: the same nullability and distance after every text of up to three
    /// bytes over the bytes the tests use.
    fn assert_remembered_derivatives_are_fresh(terms: &mut Terms) {
        let alphabet = [b',', b'a', b'b', b'c', b'}', b'x'];
        let mut texts: Vec<Vec<u8>> = vec![Vec::new()];
        for len in 0..3 {
            let longer: Vec<Vec<u8>> = texts
                .iter()
                .filter(|text| text.len() == len)
                .flat_map(|text| {
                    alphabet.iter().map(|&byte| {
                        let mut text = text.clone();
                        text.push(byte);
                        text
                    })
                })
                .collect();
            texts.extend(longer);
        }
        let remembered: Vec<((TermId, u8), TermId)> = terms
            .derivatives
            .iter()
            .map(|(&key, &value)| (key, value))
            .collect();
        assert!(remembered.len() >= 6, "{} remembered", remembered.len());
        for ((term, byte), value) in remembered {
            for text in &texts {
                let mut fresh = Terms::new();
                let copied = copy_term(terms, term, &mut fresh);
                let mut expected = fresh.derive(copied, byte);
                let mut got = value;
                for &next in text {
                    expected = fresh.derive(expected, next);
                    got = terms.derive(got, next);
                }
                assert_eq!(
                    (terms.nullable(got), terms.distance(got)),
                    (fresh.nullable(expected), fresh.distance(expected)),
                    "remembered derivative of term {term} by {:?}, then {:?}",
                    byte as char,
                    String::from_utf8_lossy(text)
                );
            }
        }
    }

    /// A count of `u32::MAX` is a count, not "unbounded": such a repetition is not read as terms.
    #[test]
    fn a_count_of_u32_max_is_not_unbounded() {
        let hir = regex_syntax::parse("a{4294967295}").unwrap();
        assert!(matches!(
            Terms::new().hir_term(&hir, usize::MAX),
            Err(Unparsed::Syntax)
        ));
    }

    /// The own parser and the `Hir` conversion give the same root term (hash-consing makes equal
    /// structure one id) for the syntax the compiler writes.
    #[test]
    fn own_parser_and_hir_conversion_agree() {
        for pattern in [
            r#"\{"a":(?:"(?:[^"\\\x00-\x1F]|\\["\\/bfnrt]){0,3}"|-?(?:0|[1-9][0-9]*))\}"#,
            "(?:ab|a|)c?d+e*",
            r"[\x{E9}-\x{FF}x\-]{2,}",
            r"\d\s\w\.[^a]",
        ] {
            let (mut own, own_root) = parse(pattern);
            let mut general = Terms::new();
            let hir = regex_syntax::parse(pattern).unwrap();
            let general_root = general.hir_term(&hir, usize::MAX).unwrap();
            for text in [
                "{\"a\":\"xy\"}",
                "abcdd",
                "acd",
                "ééx",
                "1 a.b",
                "{\"a\":-0}",
            ] {
                assert_eq!(
                    matches(&mut own, own_root, text.as_bytes()),
                    matches(&mut general, general_root, text.as_bytes()),
                    "{pattern} on {text}"
                );
            }
        }
    }

    #[test]
    fn repetition_stays_symbolic_and_distances_are_exact() {
        let (mut terms, root) = parse("(?:[a-z]|é){2,3000}!");
        assert!(terms.len() < 20, "{}", terms.len());
        assert_eq!(terms.distance(root), 3);
        let after = terms.derive(root, b'q');
        assert_eq!(terms.distance(after), 2);
        let half = terms.derive(after, 0xC3);
        assert_eq!(terms.distance(half), 2);
        assert!(terms.reach(root) >= 3);
        assert!(matches(&mut terms, root, "aé!".as_bytes()));
        assert!(!matches(&mut terms, root, b"a!"));
        assert!(!matches(&mut terms, root, &[b'a', 0xC3, b'!']));
    }

    #[test]
    fn empty_languages_are_nothing() {
        let (_, root) = parse("a[^\\x00-\\x{10FFFF}]|b[^\\x00-\\x{10FFFF}]c");
        assert_eq!(root, NOTHING);
    }

    #[test]
    fn look_around_is_left_to_the_nfa_and_bad_text_is_invalid() {
        assert!(Terms::parse("^a", 1 << 20).unwrap().is_none());
        assert!(Terms::parse(r"a\b", 1 << 20).unwrap().is_none());
        for bad in ["(a", "a{2,1}", "[z-a]", "*", r"\xZZ", "[a"] {
            assert!(
                matches!(Terms::parse(bad, 1 << 20), Err(Error::InvalidRegex { .. })),
                "{bad}"
            );
        }
        // Terms over the limit: the NFA decides.
        assert!(Terms::parse("[a-z]{40}", 64).unwrap().is_none());
    }

    #[test]
    fn byte_classes_split_at_every_boundary() {
        let (terms, root) = parse("[a-c]x|b");
        let (classes, count) = terms.byte_classes(root);
        assert_eq!(classes[b'd' as usize], classes[b'w' as usize]);
        assert_ne!(classes[b'a' as usize], classes[b'b' as usize]);
        assert_ne!(classes[b'b' as usize], classes[b'c' as usize]);
        assert_ne!(classes[b'c' as usize], classes[b'd' as usize]);
        assert_eq!(classes[0], classes[b'0' as usize]);
        assert_eq!(count, 7);
    }
}
