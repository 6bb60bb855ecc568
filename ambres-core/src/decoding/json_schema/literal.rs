//! JSON values as regexes (`enum`/`const`), JSON equality, and integral numbers.

use serde_json::{Number, Value};

/// The integer value of `n` when it is integral and exactly representable (|n| ≤ 2^53 for floats).
pub(super) fn integral(n: &Number) -> Option<i128> {
    if let Some(i) = n.as_i64() {
        return Some(i128::from(i));
    }
    if let Some(u) = n.as_u64() {
        return Some(i128::from(u));
    }
    let f = n.as_f64()?;
    (f.fract() == 0.0 && f.abs() <= 9_007_199_254_740_992.0).then_some(f as i128)
}

/// JSON Schema equality: numbers compare by value (`1 == 1.0`), objects ignore key order.
pub(super) fn json_eq(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => match (integral(x), integral(y)) {
            (Some(i), Some(j)) => i == j,
            _ => x.as_f64() == y.as_f64(),
        },
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| json_eq(a, b))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| json_eq(v, w)))
        }
        _ => a == b,
    }
}

/// The compact text of `value` as the regex emits it (integral numbers without fraction or exponent).
pub(super) fn compact(value: &Value) -> String {
    let mut out = String::new();
    write_compact(value, &mut out);
    out
}

fn write_compact(value: &Value, out: &mut String) {
    match value {
        Value::Number(n) => match integral(n) {
            Some(i) => out.push_str(&i.to_string()),
            None => out.push_str(&n.to_string()),
        },
        Value::Array(items) => {
            out.push('[');
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_compact(item, out);
            }
            out.push(']');
        }
        Value::Object(members) => {
            out.push('{');
            for (i, (key, item)) in members.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(key.clone()).to_string());
                out.push(':');
                write_compact(item, out);
            }
            out.push('}');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// A regex matching `value` written compactly, with whitespace `ws` allowed between tokens.
pub(super) fn regex(value: &Value, ws: &str) -> String {
    let mut out = String::new();
    write_regex(value, ws, &mut out);
    out
}

fn write_regex(value: &Value, ws: &str, out: &mut String) {
    match value {
        Value::Array(items) => {
            out.push_str(r"\[");
            out.push_str(ws);
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push_str(ws);
                    out.push(',');
                    out.push_str(ws);
                }
                write_regex(item, ws, out);
            }
            out.push_str(ws);
            out.push_str(r"\]");
        }
        Value::Object(members) => {
            out.push_str(r"\{");
            out.push_str(ws);
            for (i, (key, item)) in members.iter().enumerate() {
                if i > 0 {
                    out.push_str(ws);
                    out.push(',');
                    out.push_str(ws);
                }
                out.push_str(&regex_syntax::escape(
                    &Value::String(key.clone()).to_string(),
                ));
                out.push_str(ws);
                out.push(':');
                out.push_str(ws);
                write_regex(item, ws, out);
            }
            out.push_str(ws);
            out.push_str(r"\}");
        }
        scalar => out.push_str(&regex_syntax::escape(&compact(scalar))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn equality_follows_json_schema() {
        assert!(json_eq(&json!(1), &json!(1.0)));
        assert!(json_eq(
            &json!({"a": [1, 2], "b": null}),
            &json!({"b": null, "a": [1.0, 2]})
        ));
        assert!(!json_eq(&json!([1, 2]), &json!([2, 1])));
        assert!(!json_eq(&json!(true), &json!(1)));
        assert!(!json_eq(&json!(0.5), &json!(0.25)));
    }

    #[test]
    fn compact_text_writes_integral_floats_as_integers() {
        assert_eq!(
            compact(&json!({"a": [1.0, 2.5, "x\"y"], "b": null})),
            r#"{"a":[1,2.5,"x\"y"],"b":null}"#
        );
        assert_eq!(integral(&Number::from_f64(1e300).unwrap()), None);
    }

    #[test]
    fn literal_regex_allows_bounded_whitespace() {
        let ws = "[ ]{0,1}";
        let re = regex(&json!({"a": [1, "b.c"]}), ws);
        let full = regex_automata::meta::Regex::new(&format!("^(?:{re})$")).unwrap();
        assert!(full.is_match(r#"{"a":[1,"b.c"]}"#));
        assert!(full.is_match(r#"{ "a" : [ 1 , "b.c" ] }"#));
        assert!(!full.is_match(r#"{"a":[1,"bxc"]}"#));
    }
}
