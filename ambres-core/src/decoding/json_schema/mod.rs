//! JSON Schema → regular expression, the first stage of schema-guided decoding.
//!
//! [`schema_to_regex`] turns a JSON Schema (a draft 2020-12 subset) into a regex for `regex-automata`
//! (`regex-syntax` syntax, Unicode mode) that must match a model's *whole* output; anchoring it is the
//! index builder's job. Every text the regex matches is JSON that parses with `serde_json` and validates
//! against the schema (*soundness*). The converse holds for the usual instances (written compactly, keys in
//! `properties` order) but not for every one: the regex picks one layout of each value.
//!
//! # Supported keywords
//!
//! | keyword | what the regex does |
//! |---|---|
//! | `type` (string or list) | alternation of the types; `integer` is digits only, `number` the JSON number grammar |
//! | `properties`, `required` | keys in `properties` order; optional ones may be absent; required keys missing from `properties` follow them |
//! | `additionalProperties` | `false`: only listed keys; `true` or a schema: any number of extra keys *after* the listed ones, each a string without escapes that differs from every listed name |
//! | `patternProperties` | a narrowing: a listed or required name that matches a key pattern must also satisfy its schema (a name that is not plain printable ASCII, where ECMA-262 and Unicode readings may differ, is taken to match every pattern); an extra key's value must satisfy every pattern's schema and `additionalProperties`, or, for a key matching a pattern that no listed name matches, every pattern's schema alone; refused when merged (`allOf`, `$ref`) with another schema's `properties` or `additionalProperties`, and for patterns `pattern` refuses |
//! | `not` | where decidable, the complement of its schema's keywords, one alternative per keyword: other types (without `integer`, numbers with a fraction are left out: a narrowing), `enum`/`const` (the values excluded, see below), `minLength`/`maxLength`, `minimum`/`maximum`/`exclusive*` (flipped), `properties` (the key present with a value failing its schema, complemented in turn), `required` (a key absent), `anyOf`/`oneOf`/`allOf` of those; refused with `pattern`, `format`, `multipleOf`, array keywords, `additionalProperties`, `patternProperties`, `min`/`maxProperties`, or a `$ref` cut by the recursion limit |
//! | `if`, `then`, `else` | exact: `then` or not `if` (without `else`); `if` or `else` (without `then`: no complement needed); (`if` and `then`) or (not `if` and `else`); not `if` as for `not`, refused with `if` where that is not decidable |
//! | `contains`, `minContains` | exact: at least `minContains` (default 1, at most 8) elements satisfy `contains` (and `items`); `minContains: 0` is no constraint; refused with `maxContains`, two merged `contains`, or beside `prefixItems`, `uniqueItems`, `maxItems` or a `minItems` above `minContains` |
//! | `items`, `prefixItems`, `minItems`, `maxItems` | exact element counts; draft-07's array `items` with `additionalItems` is `prefixItems` with `items` |
//! | `enum`, `const` | the values, written compactly (integral numbers as integers); values other keywords reject are dropped |
//! | `$ref`, `$defs`, `definitions`, `$anchor`, `$id` (draft-04 `id`) | local references (JSON pointers, anchors, embedded resources by `$id`) and documents registered with [`SchemaOptions::with_resource`]; recursion is expanded [`SchemaOptions::max_recursion_depth`] times; up to draft-07 (by `$schema`), `$ref` hides its siblings |
//! | `pattern` | ECMA-262 subset, unanchored as JSON Schema says (`^`/`$` only at the ends of top-level alternatives); no look-around, back-references, `\b`, `\p{…}` |
//! | `minLength`, `maxLength` | counted in characters; an escape sequence is one character |
//! | `format` | `date`, `time`, `date-time`, `uuid`, `email` enforced (see below); any other format is an annotation (2020-12's default), refused with [`SchemaOptions::strict_formats`] |
//! | `anyOf` | alternation (distributed over sibling keywords) |
//! | `oneOf` | as `anyOf`, only when the branches are provably disjoint, each taken with the rest of the schema object holding the `oneOf` (its `type`, `properties`, `required`, …): no type in common, or only objects in common and a proof about objects; constant values (or values one branch excludes); a required discriminator property with constant (or excluded) values; a key one branch requires and the other does not allow (`additionalProperties: false`) or forbids (`properties: {k: false}`, `not: {required: [k]}`); otherwise refused |
//! | `minProperties`, `maxProperties` | the members counted in the regex (one alternative per count), see below for extra keys |
//! | `multipleOf` | integral divisors over a range of at most 4096 multiples (listed), or unbounded (above: or with a lower bound that admits only the non-negative multiples) when the divisor divides 10⁴ (the last digits decide); `1`; for integers `1/j` (every integer); for numbers `10^-k` (k ≤ 6): fraction digits at most k; others refused (see below) |
//! | `uniqueItems` | over an item domain of `enum`/`const` values (or `boolean`/`null`): every sequence of distinct elements, at most 2,000 of them counting prefixes (6 values, or 8 with `maxItems: 3`); trivially with `maxItems` ≤ 1; otherwise refused |
//! | `allOf` | merged into one schema (properties, items, bounds, …), never concatenated |
//! | `minimum`, `maximum`, `exclusiveMinimum`, `exclusiveMaximum` | exact for integers (bounded or half-bounded); for `number`, bounds with at most 6 fraction digits (see below); draft-04's boolean `exclusiveMinimum`/`exclusiveMaximum` |
//!
//! Annotations that do not change validity are ignored: `title`, `description`, `$schema`, `$comment`,
//! `examples`, `default`, `deprecated`, `readOnly`, `writeOnly`, `contentMediaType`, `contentEncoding`,
//! `contentSchema`, `$vocabulary`, `$dynamicAnchor`, and the no-op forms `uniqueItems: false`,
//! `minContains`/`maxContains` without `contains`, `then`/`else`
//! without `if` and `if` without `then`/`else`, `additionalItems` without an array `items`, and `true`/`{}`
//! values of `unevaluatedItems`, `unevaluatedProperties`, `propertyNames`,
//! `dependentRequired`, `dependentSchemas`, `dependencies`. Keywords of no JSON Schema vocabulary (`x-…`,
//! `markdownDescription`, `self`, `links`, …) are annotations too, as the specification says, unless
//! [`SchemaOptions::strict_keywords`] asks to refuse them. The vocabulary keywords that change validity and
//! are not compiled (`not` and `if` beyond the decidable forms above, `contains` beyond the forms above, `propertyNames`, `dependentRequired`, `dependentSchemas`,
//! `dependencies`, `unevaluated*`, `$dynamicRef`, `$recursiveRef`, and a `$ref` to a document nobody
//! registered) are refused with [`Error::UnsupportedSchemaKeyword`], naming the keyword and the JSON pointer
//! of the schema object holding it.
//!
//! # Approximations (all of them narrow the language, none widens it)
//!
//! - Numbers: the integer part has at most 16 digits (19 for `integer`) and exponents at most 292, so every
//!   number fits an `f64` (`serde_json` refuses larger ones). Bounded `number`s have no exponent and at most 6
//!   fraction digits, and their bounds at most 6 fraction digits (exclusive ones within ±10⁹), so that `f64`
//!   rounding cannot move a value across a bound; other `number` bounds are refused.
//! - Untyped values (`true`, `{}`, absent `items`) nest at most [`SchemaOptions::any_value_depth`] levels.
//! - `date` is RFC 3339 `full-date` with real month lengths and leap years (years 0001–9999); `time` is
//!   `HH:MM:SS[.fraction](Z|±HH:MM)` without leap seconds and in upper case; `date-time` joins them with `T`;
//!   `uuid` is 8-4-4-4-12 hex digits; `email` is `local@domain` with a dot-atom local part of letters,
//!   digits and `_+-` (at most 48 characters) and two to four dot-separated domain labels, the last one
//!   alphabetic.
//! - Extra object keys (`additionalProperties` true or a schema) use no escapes, so that they provably
//!   differ from the listed names. Two extra keys may repeat each other; both values satisfy the schema.
//! - Excluded values (`not` or a failing `if` of `enum`/`const`) are exact for `null`, booleans and
//!   numbers (the ranges between them, so the bounded-number narrowing above applies); strings differing
//!   from excluded ones are written without escapes, and only where no other string keyword applies
//!   (else refused with `not`); excluded arrays and objects are refused.
//! - `minProperties` counts at most one extra key (two of them may repeat each other), so an object that
//!   reaches its minimum only with two or more extra keys is refused; `maxProperties` counts every one.
//! - `multipleOf` values are written as integers for integral divisors (`4.0` is refused), with at most 18
//!   digits where the last digits decide, and for `10^-k` without exponent and with at most `k` fraction
//!   digits where bounded (`1.50` is refused for `0.1`).
//! - Patterns match only unescaped characters (and the short escapes for characters that need one), the
//!   rest of the string may use any escape.
//! - `\d`, `\w`, `\s`, `.` in patterns match what both ECMA-262 and Unicode semantics agree on.
//!
//! # Cost
//!
//! Compilation is a walk of the schema that builds a string; its output is bounded by
//! [`SchemaOptions::max_regex_bytes`] and its work by [`SchemaOptions::max_schema_nodes`].

mod compile;
mod containers;
mod disjoint;
mod formats;
mod keywords;
mod literal;
mod normalize;
mod numbers;
mod pattern;
mod resolve;
mod strings;

use std::sync::Arc;

use super::Whitespace;
use crate::{Error, Result};

/// The most members (listed or required properties) of one object that [`SchemaOptions::any_key_order`]
/// accepts in any order: the regex lists every order (about `n!·n` member copies, 332 KB for six string
/// properties) and the compiler keeps one alternation per subset of the members (`2^n`). An object with
/// more members, where the option would apply, fails with [`Error::LimitExceeded`] `any_key_order`.
pub const ANY_KEY_ORDER_MAX_MEMBERS: usize = 8;

/// How [`schema_to_regex`] compiles a schema. Build it with [`Default`] and the `with_*` setters.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct SchemaOptions {
    /// Whitespace allowed between JSON tokens. Default: [`Whitespace::Compact`] (none).
    pub(crate) whitespace: Whitespace,
    /// How many times one `$ref` target may be expanded inside itself on one path (recursive schemas are
    /// unrolled this deep; deeper branches are cut off). When the cut leaves the schema with no valid value
    /// at all, compilation fails with [`Error::LimitExceeded`] `max_recursion_depth`. Default: 3.
    pub(crate) max_recursion_depth: usize,
    /// Nesting depth of arrays and objects where the schema allows any value (`true`, `{}`, an absent
    /// `items` or `additionalProperties`): 0 allows only scalars there. Default: 2.
    pub(crate) any_value_depth: usize,
    /// The largest regex, in bytes, compilation may produce; beyond it fails with [`Error::LimitExceeded`]
    /// `max_regex_bytes`. Default: 1 MiB.
    pub(crate) max_regex_bytes: usize,
    /// The most subschema expansions (each normalised subschema, `anyOf` combination or compiled value) one
    /// compilation may do, to bound the time spent on adversarial schemas; beyond it fails with
    /// [`Error::LimitExceeded`] `max_schema_nodes`. Default: 100 000.
    pub(crate) max_schema_nodes: usize,
    /// When true, an object schema without `additionalProperties` accepts only its listed properties (as
    /// Outlines does), instead of also accepting extra ones as JSON Schema says. Sound either way; true keeps
    /// models from inventing keys. Default: false.
    pub(crate) forbid_unlisted_properties: bool,
    /// See [`SchemaOptions::strict_keywords`].
    pub(crate) strict_keywords: bool,
    /// See [`SchemaOptions::strict_formats`].
    pub(crate) strict_formats: bool,
    /// See [`SchemaOptions::any_key_order`].
    pub(crate) any_key_order: usize,
    /// Schema documents `$ref`s may point at by URI, beside the root document (see
    /// [`SchemaOptions::with_resource`]).
    pub(crate) resources: Vec<(String, Arc<serde_json::Value>)>,
}

impl Default for SchemaOptions {
    fn default() -> Self {
        SchemaOptions {
            whitespace: Whitespace::Compact,
            max_recursion_depth: 3,
            any_value_depth: 2,
            max_regex_bytes: 1 << 20,
            max_schema_nodes: 100_000,
            forbid_unlisted_properties: false,
            strict_keywords: false,
            strict_formats: false,
            any_key_order: 0,
            resources: Vec::new(),
        }
    }
}

impl SchemaOptions {
    /// When true, an object schema without `additionalProperties` accepts only its listed properties.
    pub fn forbid_unlisted_properties(&self) -> bool {
        self.forbid_unlisted_properties
    }

    /// Whitespace allowed between JSON tokens. Default: [`Whitespace::Compact`] (none).
    pub fn whitespace(&self) -> Whitespace {
        self.whitespace
    }

    /// How many times one `$ref` target may be expanded inside itself on one path (recursive schemas are
    /// unrolled this deep; deeper branches are cut off). When the cut leaves the schema with no valid value
    /// at all, compilation fails with [`Error::LimitExceeded`] `max_recursion_depth`. Default: 3.
    pub fn max_recursion_depth(&self) -> usize {
        self.max_recursion_depth
    }

    /// Nesting depth of arrays and objects where the schema allows any value (`true`, `{}`, an absent
    /// `items` or `additionalProperties`): 0 allows only scalars there. Default: 2.
    pub fn any_value_depth(&self) -> usize {
        self.any_value_depth
    }

    /// The largest regex, in bytes, compilation may produce; beyond it fails with [`Error::LimitExceeded`]
    /// `max_regex_bytes`. Default: 1 MiB.
    pub fn max_regex_bytes(&self) -> usize {
        self.max_regex_bytes
    }

    /// The most subschema expansions (each normalised subschema, `anyOf` combination or compiled value) one
    /// compilation may do, to bound the time spent on adversarial schemas; beyond it fails with
    /// [`Error::LimitExceeded`] `max_schema_nodes`. Default: 100 000.
    pub fn max_schema_nodes(&self) -> usize {
        self.max_schema_nodes
    }

    /// Objects with at least 2 and at most this many listed or required properties accept them in any order
    /// (each at most once; extra keys still come after them), instead of the schema's order only. The regex
    /// lists every order: about `n!·n` copies of the members (720 orders at 6), bounded by
    /// `max_regex_bytes`; six string properties take 332 KB of regex instead of 3.5 KB (five: 55 KB, four:
    /// 11 KB). A `minProperties`/`maxProperties` that binds keeps the schema's order. Default: 0
    /// (schema order, what generation wants; accepting any order is for checking given texts).
    pub fn any_key_order(&self) -> usize {
        self.any_key_order
    }

    /// Sets [`SchemaOptions::any_key_order`]. An object with more than [`ANY_KEY_ORDER_MAX_MEMBERS`]
    /// members that the option would cover fails with [`Error::LimitExceeded`] `any_key_order`.
    pub fn with_any_key_order(mut self, max_properties: usize) -> Self {
        self.any_key_order = max_properties;
        self
    }

    /// Sets [`SchemaOptions::whitespace`].
    pub fn with_whitespace(mut self, whitespace: Whitespace) -> Self {
        self.whitespace = whitespace;
        self
    }

    /// Sets [`SchemaOptions::max_recursion_depth`].
    pub fn with_max_recursion_depth(mut self, depth: usize) -> Self {
        self.max_recursion_depth = depth;
        self
    }

    /// Sets [`SchemaOptions::any_value_depth`].
    pub fn with_any_value_depth(mut self, depth: usize) -> Self {
        self.any_value_depth = depth;
        self
    }

    /// Sets [`SchemaOptions::max_regex_bytes`].
    pub fn with_max_regex_bytes(mut self, bytes: usize) -> Self {
        self.max_regex_bytes = bytes;
        self
    }

    /// Sets [`SchemaOptions::max_schema_nodes`].
    pub fn with_max_schema_nodes(mut self, nodes: usize) -> Self {
        self.max_schema_nodes = nodes;
        self
    }

    /// When true, a keyword of no JSON Schema vocabulary (`x-…`, `markdownDescription`, …) is refused with
    /// [`Error::UnsupportedSchemaKeyword`] instead of being ignored as the annotation JSON Schema says it
    /// is. Default: false.
    pub fn strict_keywords(&self) -> bool {
        self.strict_keywords
    }

    /// When true, a `format` value the compiler does not enforce is refused with
    /// [`Error::UnsupportedSchemaKeyword`] instead of being an annotation (2020-12's default: formats
    /// assert nothing unless asked). Default: false. A schema whose `$schema` is not one of json-schema.org's
    /// meta-schemas is compiled as if true (its meta-schema may turn format assertion on).
    pub fn strict_formats(&self) -> bool {
        self.strict_formats
    }

    /// Sets [`SchemaOptions::strict_keywords`].
    pub fn with_strict_keywords(mut self, strict: bool) -> Self {
        self.strict_keywords = strict;
        self
    }

    /// Sets [`SchemaOptions::strict_formats`].
    pub fn with_strict_formats(mut self, strict: bool) -> Self {
        self.strict_formats = strict;
        self
    }

    /// Registers the schema document `schema` under the absolute URI `uri` (a fragment, if any, is
    /// dropped), so that `$ref`s to it (`"$ref": "URI#/definitions/x"`, or relative ones that resolve to it)
    /// compile instead of being refused as remote. Nothing is ever fetched: a `$ref` to a URI nobody
    /// registered is [`Error::UnsupportedSchemaKeyword`] `$ref`. A later registration of the same URI
    /// replaces the earlier one.
    pub fn with_resource(mut self, uri: impl Into<String>, schema: serde_json::Value) -> Self {
        let uri = uri.into();
        let uri = uri.split('#').next().unwrap_or_default().to_string();
        self.resources.retain(|(u, _)| *u != uri);
        self.resources.push((uri, Arc::new(schema)));
        self
    }

    /// The registered schema documents, as `(uri, schema)`.
    pub fn resources(&self) -> impl Iterator<Item = (&str, &serde_json::Value)> {
        self.resources.iter().map(|(u, v)| (u.as_str(), &**v))
    }

    /// Sets [`SchemaOptions::forbid_unlisted_properties`].
    pub fn with_forbid_unlisted_properties(mut self, forbid: bool) -> Self {
        self.forbid_unlisted_properties = forbid;
        self
    }
}

/// Compiles `schema` into a regex that matches exactly the JSON texts this crate lets a model produce for it
/// (unanchored pattern, meant for a full match).
///
/// # Errors
/// [`Error::UnsupportedSchemaKeyword`] for a keyword that changes validity and is not supported,
/// [`Error::InvalidSchema`] for a malformed schema, an unresolvable `$ref` or a schema no value satisfies,
/// [`Error::LimitExceeded`] when `max_recursion_depth`, `max_regex_bytes` or `max_schema_nodes` is hit.
pub fn schema_to_regex(schema: &serde_json::Value, options: &SchemaOptions) -> Result<String> {
    compile::Compiler::new(schema, options)?.compile_root()
}

/// Like [`schema_to_regex`], from the schema's JSON text.
///
/// # Errors
/// As [`schema_to_regex`]; text that is not JSON is [`Error::InvalidSchema`] at pointer `""`.
pub fn schema_str_to_regex(schema: &str, options: &SchemaOptions) -> Result<String> {
    let value: serde_json::Value =
        serde_json::from_str(schema).map_err(|e| Error::InvalidSchema {
            pointer: String::new(),
            reason: format!("not JSON: {e}"),
        })?;
    schema_to_regex(&value, options)
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::*;
    use regex_automata::meta::Regex;

    /// Compiles `schema` with `options` and returns a full-match checker.
    pub(crate) fn checker_with(
        schema: serde_json::Value,
        options: &SchemaOptions,
    ) -> impl Fn(&str) -> bool + use<> {
        let re = schema_to_regex(&schema, options).expect("schema compiles");
        let full = Regex::new(&format!("^(?:{re})$")).expect("regex compiles");
        move |text: &str| full.is_match(text)
    }

    /// Compiles `schema` with default options and returns a full-match checker.
    pub(crate) fn checker(schema: serde_json::Value) -> impl Fn(&str) -> bool + use<> {
        checker_with(schema, &SchemaOptions::default())
    }

    /// Asserts that each of `yes` matches and each of `no` does not.
    pub(crate) fn assert_language(schema: serde_json::Value, yes: &[&str], no: &[&str]) {
        let check = checker(schema.clone());
        for text in yes {
            assert!(check(text), "{schema} should accept {text}");
        }
        for text in no {
            assert!(!check(text), "{schema} should reject {text}");
        }
    }

    /// The error compiling `schema` with default options.
    pub(crate) fn error_of(schema: serde_json::Value) -> Error {
        schema_to_regex(&schema, &SchemaOptions::default()).expect_err("schema must be refused")
    }
}

#[cfg(test)]
mod tests;
