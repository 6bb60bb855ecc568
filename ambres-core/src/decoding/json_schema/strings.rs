//! JSON strings: one encoded character, length limits, object keys, and sets of characters as their JSON
//! encodings.

use std::collections::BTreeMap;
use std::fmt::Write;

use regex_syntax::hir::{ClassUnicode, ClassUnicodeRange};
use serde_json::Value;

/// One character of a JSON string as written: an unescaped character other than `"`, `\` and controls, a
/// short escape, a `\uXXXX` escape of a non-surrogate, or a surrogate pair (lone surrogates are refused by
/// `serde_json`).
pub(super) const CHAR: &str = concat!(
    r#"(?:[^"\\\x00-\x1F]|\\["\\/bfnrt]"#,
    r"|\\u(?:[0-9a-cA-Ce-fE-F][0-9a-fA-F]{3}|[dD][0-7][0-9a-fA-F]{2})",
    r"|\\u[dD][89abAB][0-9a-fA-F]{2}\\u[dD][c-fC-F][0-9a-fA-F]{2})"
);

/// One unescaped character of a JSON string.
const RAW_CHAR: &str = r#"[^"\\\x00-\x1F]"#;

/// `atom` repeated between `min` and `max` (unbounded: `None`) times.
pub(super) fn repeat(atom: &str, min: u64, max: Option<u64>) -> String {
    match (min, max) {
        (0, None) => format!("{atom}*"),
        (1, None) => format!("{atom}+"),
        (min, None) => format!("{atom}{{{min},}}"),
        (0, Some(1)) => format!("{atom}?"),
        (min, Some(max)) if min == max => format!("{atom}{{{min}}}"),
        (min, Some(max)) => format!("{atom}{{{min},{max}}}"),
    }
}

/// A string of `min..=max` characters; `None` when `min > max`.
pub(super) fn string(min: u64, max: Option<u64>) -> Option<String> {
    if max.is_some_and(|m| m < min) {
        return None;
    }
    if max == Some(0) {
        return Some("\"\"".to_string());
    }
    Some(format!("\"{}\"", repeat(CHAR, min, max)))
}

/// The key `name`, quoted and escaped as `serde_json` writes it.
pub(super) fn key(name: &str) -> String {
    regex_syntax::escape(&Value::String(name.to_string()).to_string())
}

/// A quoted key without escapes that differs from every one of `names`.
pub(super) fn key_not_in(names: &[&str]) -> String {
    #[derive(Default)]
    struct Node {
        terminal: bool,
        children: BTreeMap<char, Node>,
    }
    fn emit(node: &Node, out: &mut String) {
        let mut parts = Vec::new();
        if !node.terminal {
            parts.push("\"".to_string());
        }
        for (c, child) in &node.children {
            let mut part = regex_syntax::escape(&c.to_string());
            emit(child, &mut part);
            parts.push(part);
        }
        let mut other = String::from(r#"[^"\\\x00-\x1F"#);
        for c in node.children.keys() {
            let _ = write!(other, "\\x{{{:X}}}", *c as u32);
        }
        other.push(']');
        parts.push(format!("{other}{RAW_CHAR}*\""));
        out.push_str("(?:");
        out.push_str(&parts.join("|"));
        out.push(')');
    }
    let mut root = Node::default();
    for name in names {
        // A name with a character that must be escaped can never equal an unescaped key.
        if name
            .chars()
            .any(|c| c == '"' || c == '\\' || (c as u32) < 0x20)
        {
            continue;
        }
        let mut node = &mut root;
        for c in name.chars() {
            node = node.children.entry(c).or_default();
        }
        node.terminal = true;
    }
    let mut out = String::from("\"");
    emit(&root, &mut out);
    out
}

/// The JSON encodings of the characters in `class`: unescaped, or with the short escape (`\"`, `\\`, `\/`,
/// `\b`, `\f`, `\n`, `\r`, `\t`), or `\u00XX` for the other controls. `None` for an empty class.
pub(super) fn encoded_class(class: &ClassUnicode) -> Option<String> {
    let mut must_escape = ClassUnicode::new([
        ClassUnicodeRange::new('\0', '\u{1F}'),
        ClassUnicodeRange::new('"', '"'),
        ClassUnicodeRange::new('\\', '\\'),
    ]);
    let mut raw = class.clone();
    raw.difference(&must_escape);
    let mut parts = Vec::new();
    if !raw.ranges().is_empty() {
        let mut set = String::from("[");
        for r in raw.ranges() {
            if r.start() == r.end() {
                let _ = write!(set, "\\x{{{:X}}}", r.start() as u32);
            } else {
                let _ = write!(
                    set,
                    "\\x{{{:X}}}-\\x{{{:X}}}",
                    r.start() as u32,
                    r.end() as u32
                );
            }
        }
        set.push(']');
        parts.push(set);
    }
    must_escape.intersect(class);
    let contains = |c: char| {
        class
            .ranges()
            .iter()
            .any(|r| r.start() <= c && c <= r.end())
    };
    if contains('/') {
        parts.push(r"\\/".to_string());
    }
    for r in must_escape.ranges() {
        for c in r.start()..=r.end() {
            parts.push(match c {
                '"' => r#"\\""#.to_string(),
                '\\' => r"\\\\".to_string(),
                '\u{8}' => r"\\b".to_string(),
                '\u{c}' => r"\\f".to_string(),
                '\n' => r"\\n".to_string(),
                '\r' => r"\\r".to_string(),
                '\t' => r"\\t".to_string(),
                c => {
                    let hex = |d: u32| {
                        let d = char::from_digit(d, 16).unwrap_or('0');
                        if d.is_ascii_alphabetic() {
                            format!("[{}{}]", d, d.to_ascii_uppercase())
                        } else {
                            d.to_string()
                        }
                    };
                    format!(r"\\u00{}{}", hex(c as u32 >> 4), hex(c as u32 & 15))
                }
            });
        }
    }
    match parts.len() {
        0 => None,
        1 => parts.pop(),
        _ => Some(format!("(?:{})", parts.join("|"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use regex_automata::meta::Regex;

    fn full(re: &str) -> Regex {
        Regex::new(&format!("^(?:{re})$")).unwrap()
    }

    #[test]
    fn strings_accept_every_escape_and_count_characters() {
        let any = full(&string(0, None).unwrap());
        for yes in [
            r#""""#,
            r#""a\"b\\c\/\b\f\n\r\t""#,
            r#""\u00e9\uD83D\uDE00é😀""#,
            "\"\u{7f}\"",
        ] {
            assert!(any.is_match(yes), "{yes}");
            assert!(serde_json::from_str::<String>(yes).is_ok(), "{yes}");
        }
        for no in [
            "\"\n\"",
            r#""\x""#,
            r#""\ud800""#,
            r#""\uDE00\uD83D""#,
            r#""a"b""#,
            r#""\""#,
        ] {
            assert!(!any.is_match(no), "{no}");
        }
        let two = full(&string(2, Some(2)).unwrap());
        for yes in [r#""ab""#, r#""\n\u0041""#, r#""😀é""#, r#""\uD83D\uDE00x""#] {
            assert!(two.is_match(yes), "{yes}");
        }
        for no in [r#""a""#, r#""abc""#, r#""\uD83D\uDE00""#] {
            assert!(!two.is_match(no), "{no}");
        }
        assert_eq!(string(3, Some(2)), None);
    }

    #[test]
    fn extra_keys_differ_from_listed_names() {
        let re = full(&key_not_in(&["a", "ab", "b\"c", "é"]));
        for yes in [
            r#""""#,
            r#""b""#,
            r#""abc""#,
            r#""aa""#,
            r#""x""#,
            r#""éé""#,
            r#""bc""#,
        ] {
            assert!(re.is_match(yes), "{yes}");
        }
        for no in [r#""a""#, r#""ab""#, r#""é""#, r#""\u0061""#] {
            assert!(!re.is_match(no), "{no}");
        }
    }

    #[test]
    fn classes_are_encoded_as_json_text() {
        let class = ClassUnicode::new([
            ClassUnicodeRange::new('\n', '\n'),
            ClassUnicodeRange::new('\u{1}', '\u{1}'),
            ClassUnicodeRange::new('"', '"'),
            ClassUnicodeRange::new('/', '9'),
        ]);
        let re = full(&encoded_class(&class).unwrap());
        for yes in [r"\n", r"\u0001", r#"\""#, "/", r"\/", "5"] {
            assert!(re.is_match(yes), "{yes}");
        }
        for no in ["\n", "a", "\"", r"\u000a"] {
            assert!(!re.is_match(no), "{no}");
        }
        assert_eq!(encoded_class(&ClassUnicode::empty()), None);
    }
}
