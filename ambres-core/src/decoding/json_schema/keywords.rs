//! Which keywords exist, which are ignored, and typed access to keyword values.

use serde_json::Value;

use crate::{Error, Result};

/// Keywords that never change which instances are valid (annotations, containers of definitions).
const ANNOTATIONS: &[&str] = &[
    "$schema",
    "$id",
    // Draft-04's `$id` (the resolver reads it in draft-04 documents).
    "id",
    "$comment",
    "$anchor",
    "$dynamicAnchor",
    "$recursiveAnchor",
    "$vocabulary",
    "$defs",
    "definitions",
    "title",
    "description",
    "default",
    "examples",
    "deprecated",
    "readOnly",
    "writeOnly",
    "contentMediaType",
    "contentEncoding",
    "contentSchema",
    // Read with `contains` (nothing without it).
    "minContains",
    "maxContains",
];

/// Keywords of the JSON Schema vocabularies (2020-12 and the drafts down to 04) that change validity and
/// that the compiler does not enforce (except in the no-op forms [`classify`] lets through): refused even
/// when unknown keywords are ignored.
const UNSUPPORTED: &[&str] = &[
    "propertyNames",
    "dependentRequired",
    "dependentSchemas",
    "dependencies",
    "unevaluatedItems",
    "unevaluatedProperties",
    "$dynamicRef",
    "$recursiveRef",
    "divisibleBy",
    "disallow",
    "extends",
];

/// How the compiler treats one keyword of a schema object.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum KeywordKind {
    /// Does not change validity here.
    Ignored,
    /// Compiled.
    Supported,
    /// Changes validity and is not supported: refuse.
    Unsupported,
}

/// Classifies `keyword` with value `value` inside `schema`. A keyword of no vocabulary is an annotation
/// ([`KeywordKind::Ignored`]), as JSON Schema says, unless `strict` ([`super::SchemaOptions::strict_keywords`]).
pub(super) fn classify(
    schema: &serde_json::Map<String, Value>,
    keyword: &str,
    value: &Value,
    strict: bool,
) -> KeywordKind {
    use KeywordKind::*;
    if ANNOTATIONS.contains(&keyword) {
        return Ignored;
    }
    match keyword {
        "type"
        | "enum"
        | "const"
        | "properties"
        | "required"
        | "additionalProperties"
        | "patternProperties"
        | "not"
        | "contains"
        | "items"
        | "prefixItems"
        | "minItems"
        | "maxItems"
        | "minProperties"
        | "maxProperties"
        | "multipleOf"
        | "uniqueItems"
        | "minLength"
        | "maxLength"
        | "pattern"
        | "format"
        | "minimum"
        | "maximum"
        | "exclusiveMinimum"
        | "exclusiveMaximum"
        | "$ref"
        | "allOf"
        | "anyOf"
        | "oneOf" => Supported,
        // Draft-04 to 07: the elements after an array `items`; without one it does nothing.
        "additionalItems" if schema.get("items").is_some_and(Value::is_array) => Supported,
        "additionalItems" => Ignored,
        "then" | "else" if !schema.contains_key("if") => Ignored,
        "if" if !schema.contains_key("then") && !schema.contains_key("else") => Ignored,
        // Compiled where the complement of `if` is decidable (the normalizer refuses the others).
        "if" | "then" | "else" => Supported,
        "unevaluatedItems" | "unevaluatedProperties" | "propertyNames"
            if is_trivially_true(value) =>
        {
            Ignored
        }
        "dependentRequired" | "dependentSchemas" | "dependencies"
            if value.as_object().is_some_and(|m| m.is_empty()) =>
        {
            Ignored
        }
        _ if UNSUPPORTED.contains(&keyword) || strict => Unsupported,
        _ => Ignored,
    }
}

/// `true` or `{}`.
fn is_trivially_true(value: &Value) -> bool {
    value == &Value::Bool(true) || value.as_object().is_some_and(|m| m.is_empty())
}

/// Appends one reference token to a JSON pointer, escaping `~` and `/`.
pub(super) fn push_pointer(pointer: &str, token: &str) -> String {
    let mut out = String::with_capacity(pointer.len() + token.len() + 1);
    out.push_str(pointer);
    out.push('/');
    for c in token.chars() {
        match c {
            '~' => out.push_str("~0"),
            '/' => out.push_str("~1"),
            c => out.push(c),
        }
    }
    out
}

/// An [`Error::InvalidSchema`] at `pointer`.
pub(super) fn invalid(pointer: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::InvalidSchema {
        pointer: pointer.into(),
        reason: reason.into(),
    }
}

/// An [`Error::UnsupportedSchemaKeyword`] for `keyword` in the schema object at `pointer`.
pub(super) fn unsupported(keyword: &str, pointer: &str) -> Error {
    Error::UnsupportedSchemaKeyword {
        keyword: keyword.to_string(),
        pointer: pointer.to_string(),
    }
}

/// A non-negative integer keyword value (`2` or `2.0`), else [`Error::InvalidSchema`] at `pointer`.
pub(super) fn count(value: &Value, pointer: &str) -> Result<u64> {
    if let Some(n) = value.as_u64() {
        return Ok(n);
    }
    match value.as_f64() {
        Some(f) if f >= 0.0 && f.fract() == 0.0 && f < 1.8e19 => Ok(f as u64),
        _ => Err(invalid(pointer, "expected a non-negative integer")),
    }
}

/// A non-empty array of subschemas, else [`Error::InvalidSchema`].
pub(super) fn schema_array<'a>(value: &'a Value, pointer: &str) -> Result<&'a [Value]> {
    match value.as_array() {
        Some(items) if !items.is_empty() => Ok(items),
        _ => Err(invalid(pointer, "expected a non-empty array of schemas")),
    }
}

/// Keywords whose value is one subschema, an array of subschemas, or an object of subschemas: the places
/// where `$id` and `$anchor` may be found.
pub(super) fn subschemas(schema: &Value) -> Vec<(String, &Value)> {
    let mut out = Vec::new();
    let Some(map) = schema.as_object() else {
        return out;
    };
    for (key, value) in map {
        match key.as_str() {
            "items" if value.is_array() => {
                for (i, item) in value.as_array().into_iter().flatten().enumerate() {
                    out.push((push_pointer(&push_pointer("", key), &i.to_string()), item));
                }
            }
            "items"
            | "additionalItems"
            | "additionalProperties"
            | "not"
            | "if"
            | "then"
            | "else"
            | "contains"
            | "propertyNames"
            | "unevaluatedItems"
            | "unevaluatedProperties"
            | "contentSchema" => {
                out.push((push_pointer("", key), value));
            }
            "prefixItems" | "allOf" | "anyOf" | "oneOf" => {
                if let Some(items) = value.as_array() {
                    for (i, item) in items.iter().enumerate() {
                        out.push((push_pointer(&push_pointer("", key), &i.to_string()), item));
                    }
                }
            }
            "properties" | "patternProperties" | "$defs" | "definitions" | "dependentSchemas"
            | "dependencies" => {
                if let Some(members) = value.as_object() {
                    for (name, item) in members {
                        out.push((push_pointer(&push_pointer("", key), name), item));
                    }
                }
            }
            _ => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn pointers_escape_tilde_and_slash() {
        assert_eq!(push_pointer("/properties", "a/b~c"), "/properties/a~1b~0c");
    }

    #[test]
    fn no_op_forms_are_ignored_and_real_ones_refused() {
        let schema = json!({}).as_object().unwrap().clone();
        fn classify(
            schema: &serde_json::Map<String, Value>,
            keyword: &str,
            value: &Value,
        ) -> KeywordKind {
            super::classify(schema, keyword, value, false)
        }
        assert_eq!(
            classify(&schema, "uniqueItems", &json!(true)),
            KeywordKind::Supported
        );
        assert_eq!(
            classify(&schema, "contains", &json!({})),
            KeywordKind::Supported
        );
        assert_eq!(classify(&schema, "then", &json!({})), KeywordKind::Ignored);
        assert_eq!(
            classify(&schema, "propertyNames", &json!({"maxLength": 3})),
            KeywordKind::Unsupported
        );
        assert_eq!(
            classify(&schema, "x-custom", &json!(1)),
            KeywordKind::Ignored
        );
        assert_eq!(
            super::classify(&schema, "x-custom", &json!(1), true),
            KeywordKind::Unsupported
        );
        // `not` is compiled where decidable (refused by the normalizer otherwise).
        assert_eq!(classify(&schema, "not", &json!({})), KeywordKind::Supported);
        assert_eq!(
            classify(&schema, "title", &json!("t")),
            KeywordKind::Ignored
        );
        let with_if = json!({"if": {}, "then": {}}).as_object().unwrap().clone();
        assert_eq!(
            classify(&with_if, "then", &json!({})),
            KeywordKind::Supported
        );
        assert_eq!(classify(&with_if, "if", &json!({})), KeywordKind::Supported);
    }

    #[test]
    fn counts_accept_integral_floats_only() {
        assert_eq!(count(&json!(2), "/x").unwrap(), 2);
        assert_eq!(count(&json!(2.0), "/x").unwrap(), 2);
        assert!(matches!(
            count(&json!(-1), "/x"),
            Err(Error::InvalidSchema { .. })
        ));
        assert!(matches!(
            count(&json!(1.5), "/x"),
            Err(Error::InvalidSchema { .. })
        ));
        assert!(matches!(
            count(&json!("2"), "/x"),
            Err(Error::InvalidSchema { .. })
        ));
    }
}
