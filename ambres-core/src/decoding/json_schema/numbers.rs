//! Numbers: the JSON number grammar bounded so every number fits an `f64`, and exact regexes for integer
//! ranges.

use super::keywords::unsupported;
use super::literal::integral;
use super::normalize::Bound;
use crate::Result;

/// Most digits of an integer where the schema does not bound it (all of `i64`).
const INT_DIGITS: usize = 19;

/// Any `integer`.
pub(super) const INTEGER: &str = "-?(?:0|[1-9][0-9]{0,18})";

/// Any `number`: at most 16 integer digits and exponents up to 292, so the value is below `f64::MAX`.
pub(super) const NUMBER: &str = r"-?(?:0|[1-9][0-9]{0,15})(?:\.[0-9]+)?(?:[eE][+-]?(?:[0-9]{1,2}|[01][0-9]{2}|2[0-8][0-9]|29[0-2]))?";

/// The fraction of a bounded non-integral number: 1 to 6 digits, the last non-zero, so the value stays at
/// least 10⁻⁶ away from both neighbouring integers (and `f64` rounding cannot reach them).
const FRACTION: &str = r"\.[0-9]{0,5}[1-9]";

/// Largest exclusive bound of a `number` (keeps a 10⁻⁶ step distinguishable in an `f64`).
const EXCLUSIVE_LIMIT: i128 = 1_000_000_000;

/// Largest float bound taken as an integer.
const FLOAT_LIMIT: f64 = 9_007_199_254_740_992.0;

/// The regex of `integer` values within `lower` and `upper`; `None` when the range is empty.
pub(super) fn integer(lower: &[Bound], upper: &[Bound]) -> Result<Option<String>> {
    if lower.is_empty() && upper.is_empty() {
        return Ok(Some(INTEGER.to_string()));
    }
    let mut lo: Option<i128> = None;
    for b in lower {
        let v = match integral(b.value) {
            Some(i) => i + i128::from(b.exclusive),
            None => {
                let f = float_bound(b)?;
                if b.exclusive {
                    f.floor() as i128 + 1
                } else {
                    f.ceil() as i128
                }
            }
        };
        lo = Some(lo.map_or(v, |l| l.max(v)));
    }
    let mut hi: Option<i128> = None;
    for b in upper {
        let v = match integral(b.value) {
            Some(i) => i - i128::from(b.exclusive),
            None => {
                let f = float_bound(b)?;
                if b.exclusive {
                    f.ceil() as i128 - 1
                } else {
                    f.floor() as i128
                }
            }
        };
        hi = Some(hi.map_or(v, |h| h.min(v)));
    }
    Ok(integer_range(lo, hi))
}

fn float_bound(b: &Bound) -> Result<f64> {
    match b.value.as_f64() {
        Some(f) if f.is_finite() && f.abs() <= FLOAT_LIMIT => Ok(f),
        _ => Err(unsupported(b.keyword, &b.pointer)),
    }
}

/// The regex of `number` values within `lower` and `upper`; `None` when the range is empty.
///
/// Bounds must be integral (others are refused); exclusive ones within ±10⁹.
pub(super) fn number(lower: &[Bound], upper: &[Bound]) -> Result<Option<String>> {
    if lower.is_empty() && upper.is_empty() {
        return Ok(Some(NUMBER.to_string()));
    }
    let tightest = |bounds: &[Bound], lower: bool| -> Result<Option<(i128, bool)>> {
        let mut best: Option<(i128, bool)> = None;
        for b in bounds {
            let v = integral(b.value).ok_or_else(|| unsupported(b.keyword, &b.pointer))?;
            if b.exclusive && v.abs() > EXCLUSIVE_LIMIT {
                return Err(unsupported(b.keyword, &b.pointer));
            }
            best = Some(match best {
                None => (v, b.exclusive),
                Some((w, e)) if v == w => (v, e || b.exclusive),
                Some((w, _)) if (v > w) == lower => (v, b.exclusive),
                Some(keep) => keep,
            });
        }
        Ok(best)
    };
    let lo = tightest(lower, true)?;
    let hi = tightest(upper, false)?;
    let mut parts = Vec::new();
    // Integral values.
    let lo_int = lo.map(|(v, e)| v + i128::from(e));
    let hi_int = hi.map(|(v, e)| v - i128::from(e));
    if let Some(r) = integer_range(lo_int, hi_int) {
        parts.push(r);
    }
    let lo_v = lo.map(|(v, _)| v);
    let hi_v = hi.map(|(v, _)| v);
    // Positive non-integral values I.F lie in (I, I+1): need lo <= I and I + 1 <= hi.
    let pos_lo = lo_v.unwrap_or(0).max(0);
    let pos_hi = hi_v.map(|h| h - 1);
    if pos_hi.is_none_or(|h| h >= pos_lo) {
        parts.push(format!(
            "{}{FRACTION}",
            nat_range(pos_lo as u128, pos_hi.map(|h| h as u128))
        ));
    }
    // Negative ones -I.F lie in (-I-1, -I): need lo <= -I-1 and -I <= hi.
    let neg_lo = hi_v.map_or(0, |h| (-h).max(0));
    let neg_hi = lo_v.map(|l| -l - 1);
    if neg_hi.is_none_or(|h| h >= neg_lo) {
        parts.push(format!(
            "-{}{FRACTION}",
            nat_range(neg_lo as u128, neg_hi.map(|h| h as u128))
        ));
    }
    Ok(alternate(parts))
}

/// `(?:a|b|…)`, the single part, or `None` for no parts.
fn alternate(parts: Vec<String>) -> Option<String> {
    match parts.len() {
        0 => None,
        1 => parts.into_iter().next(),
        _ => Some(format!("(?:{})", parts.join("|"))),
    }
}

/// The integers in `[lo, hi]` (a missing side: up to 19 digits), written without leading zeros.
pub(super) fn integer_range(lo: Option<i128>, hi: Option<i128>) -> Option<String> {
    if let (Some(l), Some(h)) = (lo, hi)
        && l > h
    {
        return None;
    }
    let mut parts = Vec::new();
    if lo.is_none_or(|l| l < 0) {
        let m_lo = hi.map_or(1, |h| if h >= 0 { 1 } else { -h });
        let m_hi = lo.map(|l| -l);
        if m_hi.is_none_or(|m| m >= m_lo) {
            parts.push(format!(
                "-{}",
                nat_range(m_lo as u128, m_hi.map(|m| m as u128))
            ));
        }
    }
    if hi.is_none_or(|h| h >= 0) {
        let n_lo = lo.unwrap_or(0).max(0);
        if hi.is_none_or(|h| h >= n_lo) {
            parts.push(nat_range(n_lo as u128, hi.map(|h| h as u128)));
        }
    }
    alternate(parts)
}

/// Naturals in `[lo, hi]` without leading zeros; a missing `hi`: any with at most 19 digits (or `lo`'s).
fn nat_range(lo: u128, hi: Option<u128>) -> String {
    let lo_len = digits(lo).len();
    match hi {
        Some(hi) => bounded(lo, hi),
        None => {
            let same = bounded(lo, 10u128.pow(lo_len as u32) - 1);
            if lo_len >= INT_DIGITS {
                same
            } else {
                format!("(?:{same}|[1-9][0-9]{{{lo_len},{}}})", INT_DIGITS - 1)
            }
        }
    }
}

fn digits(n: u128) -> Vec<u8> {
    n.to_string().into_bytes()
}

/// Naturals in `[lo, hi]` (`lo <= hi`).
fn bounded(lo: u128, hi: u128) -> String {
    let (lo_len, hi_len) = (digits(lo).len(), digits(hi).len());
    let mut parts = Vec::new();
    for len in lo_len..=hi_len {
        let a = if len == lo_len {
            lo
        } else {
            10u128.pow(len as u32 - 1)
        };
        let b = if len == hi_len {
            hi
        } else {
            10u128.pow(len as u32) - 1
        };
        parts.push(same_length(&digits(a), &digits(b)));
    }
    alternate(parts).unwrap_or_default()
}

/// Digit strings of one length between `a` and `b` (inclusive, `a <= b`).
fn same_length(a: &[u8], b: &[u8]) -> String {
    if a.is_empty() {
        return String::new();
    }
    if a[0] == b[0] {
        return format!("{}{}", a[0] as char, same_length(&a[1..], &b[1..]));
    }
    let rest = a.len() - 1;
    let a_rest_zero = a[1..].iter().all(|&d| d == b'0');
    let b_rest_nine = b[1..].iter().all(|&d| d == b'9');
    let mut parts = Vec::new();
    if !a_rest_zero {
        parts.push(format!(
            "{}{}",
            a[0] as char,
            same_length(&a[1..], &vec![b'9'; rest])
        ));
    }
    let first = if a_rest_zero { a[0] } else { a[0] + 1 };
    let last = if b_rest_nine { b[0] } else { b[0] - 1 };
    if first <= last {
        let class = if first == last {
            (first as char).to_string()
        } else {
            format!("[{}-{}]", first as char, last as char)
        };
        let tail = match rest {
            0 => String::new(),
            1 => "[0-9]".to_string(),
            n => format!("[0-9]{{{n}}}"),
        };
        parts.push(format!("{class}{tail}"));
    }
    if !b_rest_nine {
        parts.push(format!(
            "{}{}",
            b[0] as char,
            same_length(&vec![b'0'; rest], &b[1..])
        ));
    }
    alternate(parts).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use regex_automata::meta::Regex;

    fn full(re: &str) -> Regex {
        Regex::new(&format!("^(?:{re})$")).unwrap()
    }

    #[test]
    fn bounded_integer_ranges_are_exact() {
        for (lo, hi) in [
            (0, 0),
            (-7, 7),
            (3, 1234),
            (-1234, -3),
            (99, 101),
            (-100, 100),
            (10, 99),
            (0, 1000),
        ] {
            let re = full(&integer_range(Some(lo), Some(hi)).unwrap());
            for x in -1500i128..=1500 {
                assert_eq!(
                    re.is_match(&x.to_string()),
                    lo <= x && x <= hi,
                    "{x} in [{lo}, {hi}]"
                );
            }
            assert!(!re.is_match("-0") || lo <= 0 && 0 <= hi);
            assert!(!re.is_match("007"));
        }
        assert_eq!(integer_range(Some(2), Some(1)), None);
    }

    #[test]
    fn half_bounded_ranges_are_exact_within_19_digits() {
        let at_least = full(&integer_range(Some(-25), None).unwrap());
        let at_most = full(&integer_range(None, Some(42)).unwrap());
        for x in -300i128..=300 {
            assert_eq!(at_least.is_match(&x.to_string()), x >= -25, "{x}");
            assert_eq!(at_most.is_match(&x.to_string()), x <= 42, "{x}");
        }
        assert!(at_least.is_match("9223372036854775807"));
        assert!(!at_least.is_match("10000000000000000000"));
        assert!(at_most.is_match("-9223372036854775808"));
    }

    #[test]
    fn unbounded_number_grammar_stays_within_f64() {
        let re = full(NUMBER);
        for yes in [
            "0",
            "-0",
            "1.5",
            "-12.25e+10",
            "1E-292",
            "9999999999999999e292",
        ] {
            assert!(re.is_match(yes), "{yes}");
            assert!(
                serde_json::from_str::<serde_json::Value>(yes).is_ok(),
                "{yes}"
            );
        }
        for no in ["01", "1.", ".5", "+1", "1e293", "1e", "12345678901234567"] {
            assert!(!re.is_match(no), "{no}");
        }
    }
}
