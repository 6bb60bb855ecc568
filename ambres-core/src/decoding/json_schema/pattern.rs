//! `pattern`: an ECMA-262 regex, translated to a regex over the JSON text of a string's content.
//!
//! JSON Schema patterns are unanchored: the string must *contain* a match. The translation matches each
//! pattern character by its JSON encoding and pads unanchored ends with any string characters. Character
//! classes whose meaning differs between ECMA-262 and Unicode regex engines (`\d`, `\w`, `\s`, `.`) match
//! only what both agree on, so the result is sound under either reading. Look-around, back-references,
//! word boundaries, `\p{…}` and anchors other than at the ends of top-level alternatives are refused.

use regex_syntax::hir::{Class, ClassUnicode, ClassUnicodeRange, HirKind};

use super::keywords::{invalid, push_pointer, unsupported};
use super::strings::{CHAR, encoded_class};
use crate::{Error, Result};

/// Largest repetition count accepted in a pattern.
const MAX_REPEAT: u32 = 1000;

/// A translated pattern.
pub(super) struct Pattern {
    /// Regex over the string content; `None` when no string matches.
    pub content: Option<String>,
    /// Fewest characters a matching string has.
    pub min_len: u64,
    /// Most characters a matching string has (`None`: unbounded).
    pub max_len: Option<u64>,
}

#[derive(Clone, Debug)]
enum Node {
    Set(ClassUnicode),
    Concat(Vec<Node>),
    Alt(Vec<Node>),
    Repeat(Box<Node>, u32, Option<u32>),
    Start,
    End,
}

/// A character set under both readings; the emitted set is their intersection.
#[derive(Clone)]
struct Pair {
    ecma: ClassUnicode,
    unicode: ClassUnicode,
}

impl Pair {
    fn same(class: ClassUnicode) -> Pair {
        Pair {
            ecma: class.clone(),
            unicode: class,
        }
    }

    fn union(&mut self, other: &Pair) {
        self.ecma.union(&other.ecma);
        self.unicode.union(&other.unicode);
    }

    fn negate(&mut self) {
        self.ecma.negate();
        self.unicode.negate();
    }

    fn resolve(mut self) -> ClassUnicode {
        self.ecma.intersect(&self.unicode);
        self.ecma
    }
}

fn class(ranges: &[(char, char)]) -> ClassUnicode {
    ClassUnicode::new(ranges.iter().map(|&(a, b)| ClassUnicodeRange::new(a, b)))
}

/// The class a `regex-syntax` pattern such as `\d` denotes (Unicode reading).
fn unicode_class(pattern: &str) -> ClassUnicode {
    match regex_syntax::parse(pattern).map(|h| h.into_kind()) {
        Ok(HirKind::Class(Class::Unicode(c))) => c,
        _ => ClassUnicode::empty(),
    }
}

/// `\d`, `\w`, `\s`, `.` (and negations) under both readings.
fn escape_set(letter: char) -> Option<Pair> {
    let (ecma, unicode) = match letter.to_ascii_lowercase() {
        'd' => (class(&[('0', '9')]), unicode_class(r"\d")),
        'w' => (
            class(&[('0', '9'), ('A', 'Z'), ('_', '_'), ('a', 'z')]),
            unicode_class(r"\w"),
        ),
        's' => (
            class(&[
                ('\t', '\r'),
                (' ', ' '),
                ('\u{a0}', '\u{a0}'),
                ('\u{1680}', '\u{1680}'),
                ('\u{2000}', '\u{200a}'),
                ('\u{2028}', '\u{2029}'),
                ('\u{202f}', '\u{202f}'),
                ('\u{205f}', '\u{205f}'),
                ('\u{3000}', '\u{3000}'),
                ('\u{feff}', '\u{feff}'),
            ]),
            unicode_class(r"\s"),
        ),
        _ => return None,
    };
    let mut pair = Pair { ecma, unicode };
    if letter.is_ascii_uppercase() {
        pair.negate();
    }
    Some(pair)
}

fn dot() -> Pair {
    let mut ecma = class(&[('\n', '\n'), ('\r', '\r'), ('\u{2028}', '\u{2029}')]);
    ecma.negate();
    let mut unicode = class(&[('\n', '\n')]);
    unicode.negate();
    Pair { ecma, unicode }
}

/// An atom of a character class: one character or a set.
enum ClassAtom {
    Char(char),
    Set(Pair),
}

struct Parser<'p> {
    chars: Vec<char>,
    pos: usize,
    /// Pointer of the `pattern` keyword (for invalid patterns).
    keyword: String,
    /// Pointer of the schema object (for unsupported features).
    schema: &'p str,
}

impl Parser<'_> {
    fn peek(&self) -> Option<char> {
        self.chars.get(self.pos).copied()
    }

    fn eat(&mut self, c: char) -> bool {
        if self.peek() == Some(c) {
            self.pos += 1;
            true
        } else {
            false
        }
    }

    fn bad(&self, reason: &str) -> Error {
        invalid(&self.keyword, format!("{reason} at offset {}", self.pos))
    }

    fn refuse(&self) -> Error {
        unsupported("pattern", self.schema)
    }

    fn alternation(&mut self, depth: usize) -> Result<Node> {
        if depth > 64 {
            return Err(self.refuse());
        }
        let mut branches = vec![self.sequence(depth)?];
        while self.eat('|') {
            branches.push(self.sequence(depth)?);
        }
        Ok(if branches.len() == 1 {
            branches.pop().unwrap_or(Node::Concat(Vec::new()))
        } else {
            Node::Alt(branches)
        })
    }

    fn sequence(&mut self, depth: usize) -> Result<Node> {
        let mut items = Vec::new();
        while let Some(c) = self.peek() {
            if c == '|' || c == ')' {
                break;
            }
            let atom = self.atom(depth)?;
            let atom = self.quantified(atom)?;
            items.push(atom);
        }
        Ok(Node::Concat(items))
    }

    /// Parses `{n}`, `{n,}`, `{n,m}` at the current position; `None` (position kept) when it is not one.
    fn braces(&mut self) -> Result<Option<(u32, Option<u32>)>> {
        let start = self.pos;
        if !self.eat('{') {
            return Ok(None);
        }
        let number = |p: &mut Self| {
            let from = p.pos;
            while p.peek().is_some_and(|c| c.is_ascii_digit()) {
                p.pos += 1;
            }
            let text: String = p.chars[from..p.pos].iter().collect();
            (!text.is_empty()).then(|| text.parse::<u64>().unwrap_or(u64::MAX))
        };
        let Some(min) = number(self) else {
            self.pos = start;
            return Ok(None);
        };
        let max = if self.eat(',') {
            number(self)
        } else {
            Some(min)
        };
        if !self.eat('}') {
            self.pos = start;
            return Ok(None);
        }
        if min > u64::from(MAX_REPEAT) || max.is_some_and(|m| m > u64::from(MAX_REPEAT)) {
            return Err(self.refuse());
        }
        if max.is_some_and(|m| m < min) {
            return Err(self.bad("repetition bounds out of order"));
        }
        Ok(Some((min as u32, max.map(|m| m as u32))))
    }

    fn quantified(&mut self, atom: Node) -> Result<Node> {
        let (min, max) = match self.peek() {
            Some('*') => {
                self.pos += 1;
                (0, None)
            }
            Some('+') => {
                self.pos += 1;
                (1, None)
            }
            Some('?') => {
                self.pos += 1;
                (0, Some(1))
            }
            Some('{') => match self.braces()? {
                Some(bounds) => bounds,
                None => return Ok(atom),
            },
            _ => return Ok(atom),
        };
        // Lazy quantifiers match the same language.
        self.eat('?');
        if matches!(atom, Node::Start | Node::End) {
            return Err(self.refuse());
        }
        if matches!(self.peek(), Some('*' | '+' | '?')) {
            return Err(self.bad("nothing to repeat"));
        }
        Ok(Node::Repeat(Box::new(atom), min, max))
    }

    fn atom(&mut self, depth: usize) -> Result<Node> {
        let Some(c) = self.peek() else {
            return Err(self.bad("unexpected end"));
        };
        self.pos += 1;
        Ok(match c {
            '(' => {
                if self.eat('?') {
                    if self.eat(':') {
                    } else if self.peek() == Some('<')
                        && !matches!(self.chars.get(self.pos + 1), Some('=' | '!'))
                    {
                        // Named group.
                        while let Some(n) = self.peek() {
                            self.pos += 1;
                            if n == '>' {
                                break;
                            }
                        }
                    } else {
                        // Look-ahead, look-behind, modifiers.
                        return Err(self.refuse());
                    }
                }
                let inner = self.alternation(depth + 1)?;
                if !self.eat(')') {
                    return Err(self.bad("unclosed group"));
                }
                inner
            }
            '[' => Node::Set(self.class()?),
            '.' => Node::Set(dot().resolve()),
            '^' => Node::Start,
            '$' => Node::End,
            '\\' => match self.escape(false)? {
                ClassAtom::Char(c) => Node::Set(class(&[(c, c)])),
                ClassAtom::Set(pair) => Node::Set(pair.resolve()),
            },
            '*' | '+' | '?' => return Err(self.bad("nothing to repeat")),
            '{' => {
                self.pos -= 1;
                if self.braces()?.is_some() {
                    return Err(self.bad("nothing to repeat"));
                }
                self.pos += 1;
                Node::Set(class(&[('{', '{')]))
            }
            c => Node::Set(class(&[(c, c)])),
        })
    }

    fn hex(&mut self, digits: usize) -> Option<u32> {
        let text: String = self
            .chars
            .get(self.pos..self.pos + digits)?
            .iter()
            .collect();
        let value = u32::from_str_radix(&text, 16).ok()?;
        text.chars().all(|c| c.is_ascii_hexdigit()).then(|| {
            self.pos += digits;
            value
        })
    }

    /// After a backslash.
    fn escape(&mut self, in_class: bool) -> Result<ClassAtom> {
        let Some(c) = self.peek() else {
            return Err(self.bad("trailing backslash"));
        };
        self.pos += 1;
        let ch = |u: u32| char::from_u32(u);
        let out = match c {
            'd' | 'D' | 'w' | 'W' | 's' | 'S' => {
                ClassAtom::Set(escape_set(c).ok_or_else(|| self.refuse())?)
            }
            'b' if in_class => ClassAtom::Char('\u{8}'),
            't' => ClassAtom::Char('\t'),
            'n' => ClassAtom::Char('\n'),
            'r' => ClassAtom::Char('\r'),
            'f' => ClassAtom::Char('\u{c}'),
            'v' => ClassAtom::Char('\u{b}'),
            '0' if !self.peek().is_some_and(|d| d.is_ascii_digit()) => ClassAtom::Char('\0'),
            'c' => match self.peek() {
                Some(l) if l.is_ascii_alphabetic() => {
                    self.pos += 1;
                    ClassAtom::Char(ch(l as u32 % 32).ok_or_else(|| self.refuse())?)
                }
                _ => return Err(self.refuse()),
            },
            'x' => {
                let v = self.hex(2).ok_or_else(|| self.bad("bad \\x escape"))?;
                ClassAtom::Char(ch(v).ok_or_else(|| self.refuse())?)
            }
            'u' => {
                if self.eat('{') {
                    let from = self.pos;
                    while self.peek().is_some_and(|d| d.is_ascii_hexdigit()) {
                        self.pos += 1;
                    }
                    let text: String = self.chars[from..self.pos].iter().collect();
                    if !self.eat('}') || text.is_empty() || text.len() > 6 {
                        return Err(self.bad("bad \\u{…} escape"));
                    }
                    let v = u32::from_str_radix(&text, 16)
                        .map_err(|_| self.bad("bad \\u{…} escape"))?;
                    ClassAtom::Char(ch(v).ok_or_else(|| self.refuse())?)
                } else {
                    let v = self.hex(4).ok_or_else(|| self.bad("bad \\u escape"))?;
                    if (0xD800..0xDC00).contains(&v)
                        && self.chars.get(self.pos..self.pos + 2) == Some(&['\\', 'u'])
                    {
                        let save = self.pos;
                        self.pos += 2;
                        match self.hex(4) {
                            Some(low) if (0xDC00..0xE000).contains(&low) => {
                                let combined = 0x10000 + ((v - 0xD800) << 10) + (low - 0xDC00);
                                return Ok(ClassAtom::Char(
                                    ch(combined).ok_or_else(|| self.refuse())?,
                                ));
                            }
                            _ => self.pos = save,
                        }
                    }
                    // A lone surrogate cannot occur in a JSON string that serde_json accepts.
                    ClassAtom::Char(ch(v).ok_or_else(|| self.refuse())?)
                }
            }
            '-' if in_class => ClassAtom::Char('-'),
            c if c.is_ascii_alphanumeric() => return Err(self.refuse()),
            c => ClassAtom::Char(c),
        };
        Ok(out)
    }

    /// After `[`.
    fn class(&mut self) -> Result<ClassUnicode> {
        let negated = self.eat('^');
        let mut set = Pair::same(ClassUnicode::empty());
        loop {
            let Some(c) = self.peek() else {
                return Err(self.bad("unclosed character class"));
            };
            if c == ']' {
                self.pos += 1;
                break;
            }
            let first = self.class_atom()?;
            if self.peek() == Some('-') && self.chars.get(self.pos + 1).is_some_and(|&n| n != ']') {
                self.pos += 1;
                let last = self.class_atom()?;
                match (first, last) {
                    (ClassAtom::Char(a), ClassAtom::Char(b)) => {
                        if a > b {
                            return Err(self.bad("character range out of order"));
                        }
                        set.union(&Pair::same(class(&[(a, b)])));
                    }
                    _ => return Err(self.refuse()),
                }
            } else {
                match first {
                    ClassAtom::Char(a) => set.union(&Pair::same(class(&[(a, a)]))),
                    ClassAtom::Set(pair) => set.union(&pair),
                }
            }
        }
        if negated {
            set.negate();
        }
        Ok(set.resolve())
    }

    fn class_atom(&mut self) -> Result<ClassAtom> {
        let Some(c) = self.peek() else {
            return Err(self.bad("unclosed character class"));
        };
        self.pos += 1;
        if c == '\\' {
            self.escape(true)
        } else {
            Ok(ClassAtom::Char(c))
        }
    }
}

fn has_anchor(node: &Node) -> bool {
    match node {
        Node::Start | Node::End => true,
        Node::Set(_) => false,
        Node::Concat(items) | Node::Alt(items) => items.iter().any(has_anchor),
        Node::Repeat(inner, _, _) => has_anchor(inner),
    }
}

/// Splits `node` into alternatives anchored at the start and/or end of the string.
fn branches(
    node: Node,
    start: bool,
    end: bool,
    out: &mut Vec<(bool, bool, Node)>,
) -> std::result::Result<(), ()> {
    match node {
        Node::Alt(items) => {
            for item in items {
                branches(item, start, end, out)?;
            }
            Ok(())
        }
        Node::Concat(mut items) => {
            let mut start = start;
            let mut end = end;
            while matches!(items.first(), Some(Node::Start)) {
                items.remove(0);
                start = true;
            }
            while matches!(items.last(), Some(Node::End)) {
                items.pop();
                end = true;
            }
            if items.len() == 1 && has_anchor(&items[0]) {
                return branches(items.pop().ok_or(())?, start, end, out);
            }
            if items.iter().any(has_anchor) {
                return Err(());
            }
            out.push((start, end, Node::Concat(items)));
            Ok(())
        }
        Node::Start => {
            out.push((true, end, Node::Concat(Vec::new())));
            Ok(())
        }
        Node::End => {
            out.push((start, true, Node::Concat(Vec::new())));
            Ok(())
        }
        other if has_anchor(&other) => Err(()),
        other => {
            out.push((start, end, other));
            Ok(())
        }
    }
}

/// The JSON-text regex of `node`; `None` when it matches nothing.
fn emit(node: &Node) -> Option<String> {
    match node {
        Node::Set(c) => encoded_class(c),
        Node::Concat(items) => {
            let mut out = String::new();
            for item in items {
                out.push_str(&emit(item)?);
            }
            Some(out)
        }
        Node::Alt(items) => {
            let parts: Vec<String> = items.iter().filter_map(emit).collect();
            (!parts.is_empty()).then(|| format!("(?:{})", parts.join("|")))
        }
        Node::Repeat(inner, min, max) => match emit(inner) {
            None if *min == 0 => Some(String::new()),
            None => None,
            Some(inner) => Some(match max {
                None => format!("(?:{inner}){{{min},}}"),
                Some(max) => format!("(?:{inner}){{{min},{max}}}"),
            }),
        },
        Node::Start | Node::End => None,
    }
}

/// Fewest and most characters `node` matches.
fn lengths(node: &Node) -> (u64, Option<u64>) {
    match node {
        Node::Set(_) => (1, Some(1)),
        Node::Start | Node::End => (0, Some(0)),
        Node::Concat(items) => items
            .iter()
            .map(lengths)
            .fold((0, Some(0)), |(a, b), (c, d)| {
                (
                    a.saturating_add(c),
                    b.zip(d).map(|(b, d)| b.saturating_add(d)),
                )
            }),
        Node::Alt(items) => {
            let all: Vec<_> = items.iter().map(lengths).collect();
            let min = all.iter().map(|l| l.0).min().unwrap_or(0);
            let max = all.iter().try_fold(0u64, |m, l| l.1.map(|x| m.max(x)));
            (min, max)
        }
        Node::Repeat(inner, min, max) => {
            let (a, b) = lengths(inner);
            (
                a.saturating_mul(u64::from(*min)),
                b.zip(*max).map(|(b, m)| b.saturating_mul(u64::from(m))),
            )
        }
    }
}

/// Translates `source`, the `pattern` of the schema object at `schema_pointer`.
pub(super) fn translate(source: &str, schema_pointer: &str) -> Result<Pattern> {
    let mut parser = Parser {
        chars: source.chars().collect(),
        pos: 0,
        keyword: push_pointer(schema_pointer, "pattern"),
        schema: schema_pointer,
    };
    let node = parser.alternation(0)?;
    if parser.pos != parser.chars.len() {
        return Err(parser.bad("unmatched `)`"));
    }
    let mut split = Vec::new();
    branches(node, false, false, &mut split)
        .map_err(|()| unsupported("pattern", schema_pointer))?;
    let any = format!("{CHAR}*");
    let mut parts = Vec::new();
    let mut min_len = u64::MAX;
    let mut max_len = Some(0u64);
    for (start, end, node) in &split {
        let Some(body) = emit(node) else { continue };
        let (lo, hi) = lengths(node);
        min_len = min_len.min(lo);
        max_len = if *start && *end {
            max_len.zip(hi).map(|(a, b)| a.max(b))
        } else {
            None
        };
        let part = match (start, end, body.is_empty()) {
            (false, false, true) | (true, false, true) | (false, true, true) => any.clone(),
            (false, false, false) => format!("{any}{body}{any}"),
            (true, false, false) => format!("{body}{any}"),
            (false, true, false) => format!("{any}{body}"),
            (true, true, _) => body,
        };
        parts.push(part);
    }
    let content = match parts.len() {
        0 => None,
        1 => parts.pop(),
        _ => Some(format!("(?:{})", parts.join("|"))),
    };
    if content.is_none() {
        min_len = 0;
    }
    Ok(Pattern {
        content,
        min_len,
        max_len,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use regex_automata::meta::Regex;

    /// Whether the JSON string `text` (with quotes) matches `pattern`.
    fn matcher(pattern: &str) -> impl Fn(&str) -> bool {
        let content = translate(pattern, "").unwrap().content.unwrap();
        let re = Regex::new(&format!("^\"(?:{content})\"$")).unwrap();
        move |text| re.is_match(text)
    }

    #[test]
    fn patterns_are_unanchored_unless_anchored() {
        let m = matcher("a+b");
        assert!(m(r#""xxaab""#) && m(r#""ab\n""#) && !m(r#""ba""#));
        let m = matcher("^ab$");
        assert!(m(r#""ab""#) && !m(r#""xab""#) && !m(r#""abx""#));
        let m = matcher("^a|b$");
        assert!(m(r#""ax""#) && m(r#""xb""#) && !m(r#""xa""#));
        let m = matcher("^(?:foo|bar)$");
        assert!(m(r#""bar""#) && !m(r#""foobar""#));
        let m = matcher("(^x|y$)");
        assert!(m(r#""x1""#) && m(r#""1y""#) && !m(r#""1x""#));
    }

    #[test]
    fn characters_match_their_json_encoding() {
        let m = matcher(r#"^a"\\\n/\u00e9$"#);
        assert!(m(r#""a\"\\\n/é""#));
        assert!(m(r#""a\"\\\n\/é""#));
        assert!(!m("\"a\"\\\n/é\""));
        let m = matcher(r"^[^a]$");
        assert!(m(r#""\"""#) && m(r#""\t""#) && m(r#""😀""#) && !m(r#""a""#));
        let m = matcher(r"^.$");
        assert!(m(r#""x""#) && !m(r#""\n""#) && !m(r#""\r""#));
    }

    #[test]
    fn classes_take_what_both_readings_agree_on() {
        let m = matcher(r"^\d+$");
        assert!(m(r#""0129""#) && !m("\"\u{661}\""));
        let m = matcher(r"^\w$");
        assert!(m(r#""_""#) && !m(r#""é""#));
        let m = matcher(r"^\D$");
        assert!(m(r#""x""#) && !m("\"\u{661}\"") && !m(r#""5""#));
        let m = matcher(r"^\s$");
        assert!(m(r#"" ""#) && m(r#""\t""#) && !m("\"\u{feff}\""));
        let m = matcher(r"^[\d\-x]{2}$");
        assert!(m(r#""-x""#) && m(r#""9-""#) && !m(r#""ab""#));
    }

    #[test]
    fn quantifiers_and_literal_braces() {
        let m = matcher(r"^a{2,3}?b{2}c{1,}$");
        assert!(m(r#""aabbc""#) && m(r#""aaabbcc""#) && !m(r#""abbc""#));
        let m = matcher(r"^x{$");
        assert!(m(r#""x{""#));
        assert!(translate(r"^[]$", "").unwrap().content.is_none());
        let m = matcher(r"[]|^a$");
        assert!(m(r#""a""#) && !m(r#""""#));
    }

    #[test]
    fn lengths_of_anchored_patterns() {
        let p = translate(r"^[a-z]{2,4}(x|yy)$", "").unwrap();
        assert_eq!((p.min_len, p.max_len), (3, Some(6)));
        let p = translate(r"ab", "").unwrap();
        assert_eq!((p.min_len, p.max_len), (2, None));
    }

    #[test]
    fn unsupported_features_are_refused_and_bad_syntax_is_invalid() {
        for p in [
            r"(?=a)", r"(?!a)", r"(?<=a)b", r"(a)\1", r"\bword", r"\p{L}", r"a^b", r"(^a)*",
            r"a{2000}", r"\a",
        ] {
            assert!(
                matches!(translate(p, "/s"), Err(Error::UnsupportedSchemaKeyword { ref keyword, ref pointer }) if keyword == "pattern" && pointer == "/s"),
                "{p}"
            );
        }
        for p in [
            r"(a", r"a)", r"[a", r"*a", r"a**", r"[z-a]", r"\", r"\x4", r"a{3,2}",
        ] {
            assert!(
                matches!(translate(p, "/s"), Err(Error::InvalidSchema { ref pointer, .. }) if pointer == "/s/pattern"),
                "{p}"
            );
        }
    }
}
