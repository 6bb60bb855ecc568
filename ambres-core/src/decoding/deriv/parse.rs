//! The own regex parser of [`Terms::parse`](super::Terms::parse): the syntax the schema compiler writes
//! (see the [`deriv`](super) module documentation), with each repeated group and class read once.

use std::hash::Hasher;
use std::sync::OnceLock;

use regex_syntax::hir::{Class, ClassUnicode, ClassUnicodeRange, Hir, HirKind};

use super::{EMPTY, NEST_LIMIT, Parsed, TermHasher, TermId, TermMap, Terms, UNBOUNDED, Unparsed};

/// A parsed alternative.
enum Branch {
    Word(Vec<u8>),
    Term(TermId),
}

/// One thing a class or an escape stands for.
enum Atom {
    Char(char),
    Set(ClassUnicode),
}

/// The own parser (see the [`deriv`](super) module documentation for what it reads).
///
/// A regex the schema compiler writes repeats itself: each use of a `$ref`, each string body, each
/// number is the same text again. The parser reads each distinct group `(…)` and class `[…]` once: a
/// group or class whose text equals one read before is the same term (hash-consing would give the same
/// id again), so its text is skipped. The texts read are kept by a hash of their first 8, 16, 24 or 32
/// bytes (as many as the text has, so the key never holds bytes past its end and a copy is found in any
/// context); at an opening `(` or `[` the few texts read under the keys of the bytes ahead are compared
/// with the text ahead, and one that equals it is the text of this group or class (from an opening
/// bracket read as one, the bytes alone decide where it closes). No pass over the whole text is needed
/// before parsing.
pub(super) struct Parser<'a> {
    text: &'a str,
    pub(super) pos: usize,
    terms: &'a mut Terms,
    max_bytes: usize,
    /// Groups and classes read, by (the hash of their first `8 × n` bytes, `n`), `n` at most
    /// [`KEY_WORDS`] and within the text (at most [`MAX_CANDIDATES`] under one key).
    pub(super) read: TermMap<(u64, u8), Vec<Read>>,
    /// Classes by their text (`.`, `\d`, `[…]`) → their terms.
    sets: TermMap<&'a str, TermId>,
    /// The deepest group level entered so far within the group being read.
    deepest: usize,
}

/// A group or class read: where its text starts and how long it is, its term and its nesting height.
#[derive(Clone, Copy, Debug)]
pub(super) struct Read {
    start: u32,
    len: u32,
    term: TermId,
    height: usize,
}

/// Groups and classes shorter than this are parsed again (a lookup costs about as much); at least one
/// key word (8 bytes), so that every text read has a key.
const MIN_SPAN: usize = 8;

/// The most eight-byte words of a group's or class's text that key it among the texts read.
const KEY_WORDS: usize = 4;

/// The most texts read kept under one key (texts with the same first bytes); a later one is parsed
/// wherever it occurs. Bounds the comparisons at one opening bracket.
const MAX_CANDIDATES: usize = 8;

impl<'a> Parser<'a> {
    pub(super) fn new(text: &'a str, terms: &'a mut Terms, max_bytes: usize) -> Parser<'a> {
        Parser {
            text,
            pos: 0,
            terms,
            max_bytes,
            read: TermMap::default(),
            sets: TermMap::default(),
            deepest: 0,
        }
    }

    /// The keys of the text from `open` up to `len` bytes: the hashes of its first 8, 16, 24 and 32
    /// bytes, as far as they fit (the first `n` of the array).
    fn keys(&self, open: usize, len: usize) -> ([(u64, u8); KEY_WORDS], usize) {
        let words = self.text.as_bytes()[open..open + len.min(self.text.len() - open)]
            .chunks_exact(8)
            .take(KEY_WORDS);
        let mut keys = [(0, 0); KEY_WORDS];
        let mut hasher = TermHasher::default();
        let mut n = 0;
        for word in words {
            hasher.add(u64::from_le_bytes(word.try_into().expect("eight bytes")));
            keys[n] = (hasher.finish(), n as u8 + 1);
            n += 1;
        }
        (keys, n)
    }

    /// The term of the group or class opening at `open`, when the same text was read before (and its
    /// groups fit under the nesting limit from `depth`): the parser then stands past it.
    fn known(&mut self, open: usize, depth: usize) -> Option<TermId> {
        let bytes = self.text.as_bytes();
        let (keys, n) = self.keys(open, usize::MAX);
        // The longest keys first: their texts share the most bytes with the text ahead.
        let read = *keys[..n].iter().rev().find_map(|key| {
            self.read.get(key)?.iter().find(|read| {
                let (start, len) = (read.start as usize, read.len as usize);
                bytes.get(open..open + len) == Some(&bytes[start..start + len])
            })
        })?;
        if depth + read.height >= NEST_LIMIT {
            return None;
        }
        self.pos = open + read.len as usize;
        self.deepest = self.deepest.max(depth + read.height);
        Some(read.term)
    }

    /// Records `term` as the reading of the group or class from `open` to here.
    fn remember(&mut self, open: usize, term: TermId, height: usize) {
        let len = self.pos - open;
        if len < MIN_SPAN {
            return;
        }
        let (keys, n) = self.keys(open, len);
        let candidates = self.read.entry(keys[n - 1]).or_default();
        if candidates.len() < MAX_CANDIDATES {
            candidates.push(Read {
                start: open as u32,
                len: len as u32,
                term,
                height,
            });
        }
    }

    /// The term of the class written `text`, built the first time.
    fn set_once(&mut self, text: &'a str, build: impl FnOnce(&mut Terms) -> TermId) -> TermId {
        if let Some(&term) = self.sets.get(text) {
            return term;
        }
        let term = build(self.terms);
        self.sets.insert(text, term);
        term
    }

    #[inline]
    fn peek(&self) -> Option<char> {
        self.text[self.pos..].chars().next()
    }

    #[inline]
    fn peek_byte(&self, ahead: usize) -> Option<u8> {
        self.text.as_bytes().get(self.pos + ahead).copied()
    }

    #[inline]
    fn bump(&mut self) -> Option<char> {
        let c = self.peek()?;
        self.pos += c.len_utf8();
        Some(c)
    }

    pub(super) fn alternation(&mut self, depth: usize) -> Parsed<TermId> {
        let mut branches = Vec::new();
        let mut words = Vec::new();
        loop {
            match self.sequence(depth)? {
                Branch::Word(word) => words.push(word),
                Branch::Term(term) => branches.push(term),
            }
            if self.peek_byte(0) != Some(b'|') {
                break;
            }
            self.pos += 1;
        }
        let term = self.terms.alt_with_words(branches, words);
        if self.terms.memory_bytes() > self.max_bytes {
            return Err(Unparsed::TooBig);
        }
        Ok(term)
    }

    /// One branch of an alternation: a literal (kept as bytes, so that many of them become one trie)
    /// or a term.
    fn sequence(&mut self, depth: usize) -> Parsed<Branch> {
        let mut run: Vec<u8> = Vec::new();
        let mut utf8 = [0u8; 4];
        // The common case of an `enum` alternative: literal characters only.
        loop {
            let at = self.pos;
            match self.peek_byte(0) {
                None | Some(b'|' | b')') => return Ok(Branch::Word(run)),
                // Not a literal; a group is parsed once, below.
                Some(b'(' | b'[' | b'.') => break,
                _ => {}
            }
            match self.atom(depth)? {
                Ok(c) if !matches!(self.peek_byte(0), Some(b'*' | b'+' | b'?' | b'{')) => {
                    run.extend_from_slice(c.encode_utf8(&mut utf8).as_bytes());
                }
                _ => {
                    self.pos = at;
                    break;
                }
            }
        }
        let mut term = self.terms_sequence(depth)?;
        if !run.is_empty() {
            let head = self.terms.literal(&run);
            term = self.terms.concat(head, term);
        }
        Ok(Branch::Term(term))
    }

    /// The rest of a sequence as a term.
    fn terms_sequence(&mut self, depth: usize) -> Parsed<TermId> {
        if self.terms.memory_bytes() > self.max_bytes {
            return Err(Unparsed::TooBig);
        }
        let mut items: Vec<TermId> = Vec::new();
        let mut run: Vec<u8> = Vec::new();
        let mut utf8 = [0u8; 4];
        while let Some(byte) = self.peek_byte(0) {
            if byte == b'|' || byte == b')' {
                break;
            }
            let atom = self.atom(depth)?;
            let quantifier = self.quantifier()?;
            match (atom, quantifier) {
                (Ok(c), None) => run.extend_from_slice(c.encode_utf8(&mut utf8).as_bytes()),
                (atom, quantifier) => {
                    if !run.is_empty() {
                        items.push(self.terms.literal(&run));
                        run.clear();
                    }
                    let term = match atom {
                        Ok(c) => self.terms.literal(c.encode_utf8(&mut utf8).as_bytes()),
                        Err(term) => term,
                    };
                    items.push(match quantifier {
                        Some((min, max)) => self.terms.repeat(term, min, max),
                        None => term,
                    });
                }
            }
        }
        if !run.is_empty() {
            items.push(self.terms.literal(&run));
        }
        let mut acc = EMPTY;
        for &item in items.iter().rev() {
            acc = self.terms.concat(item, acc);
        }
        Ok(acc)
    }

    /// One atom: a literal character (`Ok`, so that runs become one literal) or a term (`Err`).
    fn atom(&mut self, depth: usize) -> Parsed<std::result::Result<char, TermId>> {
        let c = self.bump().ok_or(Unparsed::Syntax)?;
        Ok(match c {
            '(' => {
                let open = self.pos - 1;
                if let Some(known) = self.known(open, depth) {
                    return Ok(Err(known));
                }
                if self.peek_byte(0) == Some(b'?') {
                    if self.peek_byte(1) != Some(b':') {
                        return Err(Unparsed::Syntax);
                    }
                    self.pos += 2;
                }
                if depth + 1 >= NEST_LIMIT {
                    return Err(Unparsed::Syntax);
                }
                let outer = std::mem::replace(&mut self.deepest, depth + 1);
                let inner = self.alternation(depth + 1)?;
                if self.bump() != Some(')') {
                    return Err(Unparsed::Syntax);
                }
                let height = self.deepest - depth;
                self.deepest = self.deepest.max(outer);
                self.remember(open, inner, height);
                Err(inner)
            }
            '[' => {
                let open = self.pos - 1;
                if let Some(known) = self.known(open, depth) {
                    return Ok(Err(known));
                }
                let class = self.class()?;
                // Built once per class text, however short (the UTF-8 sequences of a negated class
                // are many terms).
                let text = &self.text[open..self.pos];
                let term = self.set_once(text, |terms| terms.class(&class));
                self.remember(open, term, 0);
                Err(term)
            }
            '.' => Err(self.set_once(".", |terms| {
                terms.class(&ClassUnicode::new([
                    ClassUnicodeRange::new('\0', '\x09'),
                    ClassUnicodeRange::new('\x0B', char::MAX),
                ]))
            })),
            '\\' => {
                let start = self.pos - 1;
                match self.escape()? {
                    Atom::Char(c) => Ok(c),
                    Atom::Set(class) => {
                        let text = &self.text[start..self.pos];
                        Err(self.set_once(text, |terms| terms.class(&class)))
                    }
                }
            }
            '^' | '$' | '*' | '+' | '?' | '{' | '}' | ']' | ')' => return Err(Unparsed::Syntax),
            c => Ok(c),
        })
    }

    /// A repetition operator after an atom, if any: `(min, max)`.
    fn quantifier(&mut self) -> Parsed<Option<(u32, u32)>> {
        let bounds = match self.peek_byte(0) {
            Some(b'*') => (0, UNBOUNDED),
            Some(b'+') => (1, UNBOUNDED),
            Some(b'?') => (0, 1),
            Some(b'{') => {
                self.pos += 1;
                let min = self.number()?;
                let max = if self.peek_byte(0) == Some(b',') {
                    self.pos += 1;
                    if self.peek_byte(0) == Some(b'}') {
                        UNBOUNDED
                    } else {
                        self.number()?
                    }
                } else {
                    min
                };
                if self.peek_byte(0) != Some(b'}') || max < min {
                    return Err(Unparsed::Syntax);
                }
                self.pos += 1;
                if self.peek_byte(0) == Some(b'?') {
                    self.pos += 1;
                }
                return self.single((min, max));
            }
            _ => return Ok(None),
        };
        self.pos += 1;
        if self.peek_byte(0) == Some(b'?') {
            self.pos += 1;
        }
        self.single(bounds)
    }

    /// A repetition operator must not follow another one (`regex-syntax` decides what that means).
    fn single(&self, bounds: (u32, u32)) -> Parsed<Option<(u32, u32)>> {
        match self.peek_byte(0) {
            Some(b'*' | b'+' | b'?' | b'{') => Err(Unparsed::Syntax),
            _ => Ok(Some(bounds)),
        }
    }

    fn number(&mut self) -> Parsed<u32> {
        let start = self.pos;
        while self.peek_byte(0).is_some_and(|b| b.is_ascii_digit()) {
            self.pos += 1;
        }
        let digits = &self.text[start..self.pos];
        if digits.is_empty() || digits.len() > 9 {
            return Err(Unparsed::Syntax);
        }
        digits.parse().map_err(|_| Unparsed::Syntax)
    }

    /// After a backslash.
    fn escape(&mut self) -> Parsed<Atom> {
        let c = self.bump().ok_or(Unparsed::Syntax)?;
        Ok(match c {
            'n' => Atom::Char('\n'),
            't' => Atom::Char('\t'),
            'r' => Atom::Char('\r'),
            'f' => Atom::Char('\x0C'),
            'v' => Atom::Char('\x0B'),
            'a' => Atom::Char('\x07'),
            'x' => Atom::Char(self.hex()?),
            'd' | 'D' | 's' | 'S' | 'w' | 'W' => Atom::Set(perl_class(c)),
            c if regex_syntax::is_escapeable_character(c) => Atom::Char(c),
            _ => return Err(Unparsed::Syntax),
        })
    }

    /// `\xHH` or `\x{H…}`, after the `x`.
    fn hex(&mut self) -> Parsed<char> {
        let digits = if self.peek_byte(0) == Some(b'{') {
            let close = self.text[self.pos..].find('}').ok_or(Unparsed::Syntax)?;
            let digits = &self.text[self.pos + 1..self.pos + close];
            self.pos += close + 1;
            if digits.is_empty() || digits.len() > 8 {
                return Err(Unparsed::Syntax);
            }
            digits
        } else {
            let digits = self
                .text
                .get(self.pos..self.pos + 2)
                .ok_or(Unparsed::Syntax)?;
            self.pos += 2;
            digits
        };
        if !digits.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Unparsed::Syntax);
        }
        let value = u32::from_str_radix(digits, 16).map_err(|_| Unparsed::Syntax)?;
        char::from_u32(value).ok_or(Unparsed::Syntax)
    }

    /// A bracketed class, after the `[`.
    fn class(&mut self) -> Parsed<ClassUnicode> {
        let negated = self.peek_byte(0) == Some(b'^');
        if negated {
            self.pos += 1;
        }
        let mut class = ClassUnicode::empty();
        let mut first = true;
        loop {
            let c = self.peek().ok_or(Unparsed::Syntax)?;
            match c {
                // A leading `]` is a literal to `regex-syntax` (and makes a following `-` literal):
                // it decides that form.
                ']' if first => return Err(Unparsed::Syntax),
                ']' => {
                    self.pos += 1;
                    break;
                }
                '[' => return Err(Unparsed::Syntax),
                '&' | '-' | '~' if self.peek_byte(1) == Some(c as u8) => {
                    return Err(Unparsed::Syntax);
                }
                _ => {}
            }
            first = false;
            let start = match self.class_atom()? {
                Atom::Set(set) => {
                    if self.peek_byte(0) == Some(b'-') && self.peek_byte(1) != Some(b']') {
                        return Err(Unparsed::Syntax);
                    }
                    class.union(&set);
                    continue;
                }
                Atom::Char(c) => c,
            };
            if self.peek_byte(0) == Some(b'-') && self.peek_byte(1).is_some_and(|b| b != b']') {
                self.pos += 1;
                // `[!--]` is a class difference to `regex-syntax`, not the range `!`..`-`; a range
                // ending in `[`, `&` or `~` may start a nested class or an operator: it decides those.
                if matches!(self.peek_byte(0), Some(b'-' | b'[' | b'&' | b'~')) {
                    return Err(Unparsed::Syntax);
                }
                let Atom::Char(end) = self.class_atom()? else {
                    return Err(Unparsed::Syntax);
                };
                if end < start {
                    return Err(Unparsed::Syntax);
                }
                class.push(ClassUnicodeRange::new(start, end));
            } else {
                class.push(ClassUnicodeRange::new(start, start));
            }
        }
        if negated {
            class.negate();
        }
        Ok(class)
    }

    fn class_atom(&mut self) -> Parsed<Atom> {
        match self.bump().ok_or(Unparsed::Syntax)? {
            '\\' => self.escape(),
            c => Ok(Atom::Char(c)),
        }
    }
}

/// `\d`, `\s`, `\w` and their negations, as `regex-syntax` reads them with Unicode on (built once).
fn perl_class(letter: char) -> ClassUnicode {
    static CLASSES: [OnceLock<ClassUnicode>; 6] = [const { OnceLock::new() }; 6];
    let at = "dDsSwW".find(letter).expect("a Perl class letter");
    CLASSES[at]
        .get_or_init(|| {
            let text = format!("\\{letter}");
            match regex_syntax::parse(&text).map(Hir::into_kind) {
                Ok(HirKind::Class(Class::Unicode(class))) => class,
                other => unreachable!("`{text}` is a Unicode class: {other:?}"),
            }
        })
        .clone()
}
