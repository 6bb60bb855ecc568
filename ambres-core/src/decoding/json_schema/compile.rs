//! The compiler: normalised schemas to regexes, type by type.

use std::collections::{HashMap, HashSet};
use std::rc::Rc;

use regex_automata::meta::Regex;
use serde_json::Value;

use super::keywords::unsupported;
use super::literal;
use super::literal::json_eq;
use super::normalize::{Bound, Branch, Norm, SRef, TypeSet};
use super::resolve::{Document, Resource};
use super::strings::{self, CHAR};
use super::{SchemaOptions, formats, numbers, pattern};
use crate::decoding::Whitespace;
use crate::{Error, Result};

/// Most nested subschema normalisations or compilations on one path.
const MAX_NESTING: usize = 96;

/// One compilation: the document, the options and the running limits.
pub(super) struct Compiler<'a> {
    pub options: SchemaOptions,
    pub doc: Document<'a>,
    /// Whitespace allowed between tokens.
    pub ws: String,
    /// Some `$ref` was cut off at `max_recursion_depth`.
    pub pruned: bool,
    /// Formats we do not enforce are refused: [`SchemaOptions::strict_formats`], or a root `$schema` that
    /// is not one of json-schema.org's meta-schemas (a custom one may turn format assertion on).
    pub strict_formats: bool,
    nodes: usize,
    /// Nested normalisations and compilations in progress (bounds the native stack).
    nesting: usize,
    any_values: Vec<Option<String>>,
    /// Numeric ranges compiled so far: (fractions allowed, lower bounds, upper bounds) → their regex. A
    /// `$ref`'d number schema used in many places is compiled once.
    numbers: HashMap<NumberKey, Option<String>>,
    /// `patternProperties` patterns translated so far → the regex of the quoted keys and its checker
    /// (`None`: no string matches the pattern).
    pub key_patterns: HashMap<String, Option<(String, Regex)>>,
    /// Conjunctions with a `$ref`-only subschema compiled so far → their regex and what compiling them
    /// counted (see [`Compiler::compile_conj`]): a `$ref` target used in many places is compiled once per
    /// context.
    conjs: HashMap<Vec<ConjPart<'a>>, Compiled>,
    /// The deepest `nesting` reached so far (reset around each cached compilation).
    peak_nesting: usize,
}

/// One subschema of a conjunction, as far as its regex depends on it: for an object holding only a `$ref`
/// (and annotations), its resolved target instead of the object itself (whose pointer appears in errors
/// alone, and errors are not cached); the `$ref` targets expanded on the way, as the normaliser reads them:
/// how many times each (the recursion limit), and which since the structural level started (cycles), so
/// that the same targets expanded in another order are the same context.
#[derive(PartialEq, Eq, Hash)]
struct ConjPart<'a> {
    via_ref: bool,
    value: *const Value,
    pointer: String,
    resource: *const Resource<'a>,
    negated: Option<&'static str>,
    /// The expanded targets, sorted (a multiset).
    expanded: Vec<String>,
    /// Those expanded on the current structural level, sorted, without repeats.
    on_level: Vec<String>,
}

impl ConjPart<'_> {
    /// The expanded-target context of `s`.
    fn context(s: &SRef<'_>) -> (Vec<String>, Vec<String>) {
        let mut expanded = Vec::clone(&s.chain);
        expanded.sort_unstable();
        let mut on_level = s.chain[s.level_start..].to_vec();
        on_level.sort_unstable();
        on_level.dedup();
        (expanded, on_level)
    }
}

/// A cached conjunction's regex, with the work compiling it counted, so that a hit counts the same
/// (`max_schema_nodes`, the recursion-limit flag, the nesting bound) as compiling it again.
struct Compiled {
    regex: Option<String>,
    nodes: usize,
    pruned: bool,
    /// Nesting levels it went below the level it started at.
    depth: usize,
}

/// Keywords beside a `$ref` that leave its object's regex that of the target (annotations only).
const REF_ANNOTATIONS: &[&str] = &[
    "$ref",
    "$comment",
    "title",
    "description",
    "default",
    "examples",
    "deprecated",
    "readOnly",
    "writeOnly",
];

/// A numeric range by its bounds' values: (fractions allowed, (lower, exclusive)…, (upper, exclusive)…).
type NumberKey = (bool, Vec<(String, bool)>, Vec<(String, bool)>);

/// An alternation being built, deduplicated, with the size limit checked as it grows.
pub(super) struct Alternation {
    parts: Vec<String>,
    seen: HashSet<String>,
    bytes: usize,
    limit: usize,
}

impl Alternation {
    pub fn new(limit: usize) -> Self {
        Alternation {
            parts: Vec::new(),
            seen: HashSet::new(),
            bytes: 0,
            limit,
        }
    }

    pub fn push(&mut self, part: String) -> Result<()> {
        if self.seen.contains(&part) {
            return Ok(());
        }
        self.bytes += part.len() + 1;
        if self.bytes > self.limit {
            return Err(size_error(self.bytes, self.limit));
        }
        self.seen.insert(part.clone());
        self.parts.push(part);
        Ok(())
    }

    pub fn finish(mut self) -> Option<String> {
        match self.parts.len() {
            0 => None,
            1 => self.parts.pop(),
            _ => Some(format!("(?:{})", self.parts.join("|"))),
        }
    }
}

fn size_error(bytes: usize, limit: usize) -> Error {
    Error::LimitExceeded {
        limit: "max_regex_bytes",
        detail: format!("the regex grows past {bytes} bytes; the limit is {limit}"),
    }
}

impl<'a> Compiler<'a> {
    pub fn new(schema: &'a Value, options: &'a SchemaOptions) -> Result<Self> {
        let ws = match options.whitespace {
            Whitespace::Bounded { max } if max > 0 => format!("[ \\t\\n\\r]{{0,{max}}}"),
            _ => String::new(),
        };
        Ok(Compiler {
            options: options.clone(),
            doc: Document::new(schema, &options.resources),
            strict_formats: options.strict_formats
                || schema
                    .get("$schema")
                    .and_then(Value::as_str)
                    .is_some_and(|uri| !uri.contains("json-schema.org/")),
            ws,
            pruned: false,
            nodes: 0,
            nesting: 0,
            any_values: Vec::new(),
            numbers: HashMap::new(),
            key_patterns: HashMap::new(),
            conjs: HashMap::new(),
            peak_nesting: 0,
        })
    }

    /// Counts one unit of work against `max_schema_nodes`.
    pub fn tick(&mut self) -> Result<()> {
        self.ticks(1)
    }

    /// Counts `n` units of work against `max_schema_nodes`.
    fn ticks(&mut self, n: usize) -> Result<()> {
        self.nodes += n;
        if self.nodes > self.options.max_schema_nodes {
            return Err(Error::LimitExceeded {
                limit: "max_schema_nodes",
                detail: format!(
                    "compiling needs more than {} subschema expansions",
                    self.options.max_schema_nodes
                ),
            });
        }
        Ok(())
    }

    /// Runs `f` one nesting level deeper, failing with `max_recursion_depth` beyond [`MAX_NESTING`] levels
    /// (long `$ref` chains, deeply nested schemas) instead of overflowing the stack.
    pub fn nested<T>(&mut self, f: impl FnOnce(&mut Self) -> Result<T>) -> Result<T> {
        if self.nesting >= MAX_NESTING {
            return Err(Error::LimitExceeded {
                limit: "max_recursion_depth",
                detail: format!(
                    "the schema nests subschemas or `$ref`s more than {MAX_NESTING} deep"
                ),
            });
        }
        self.nesting += 1;
        self.peak_nesting = self.peak_nesting.max(self.nesting);
        let out = f(self);
        self.nesting -= 1;
        out
    }

    /// Fails with `max_regex_bytes` when `s` is too long.
    pub fn sized(&self, s: String) -> Result<String> {
        if s.len() > self.options.max_regex_bytes {
            return Err(size_error(s.len(), self.options.max_regex_bytes));
        }
        Ok(s)
    }

    pub fn alternation(&self) -> Alternation {
        Alternation::new(self.options.max_regex_bytes)
    }

    pub fn compile_root(mut self) -> Result<String> {
        let root = self.doc.root();
        let sref = SRef {
            value: root.value,
            pointer: String::new(),
            resource: root,
            chain: Rc::new(Vec::new()),
            level_start: 0,
            negated: None,
        };
        match self.compile_conj(&[sref])? {
            Some(re) => self.sized(re),
            None if self.pruned => Err(Error::LimitExceeded {
                limit: "max_recursion_depth",
                detail: format!(
                    "no value fits within {} levels of `$ref` recursion",
                    self.options.max_recursion_depth
                ),
            }),
            None => Err(Error::InvalidSchema {
                pointer: String::new(),
                reason: "no JSON value satisfies this schema".to_string(),
            }),
        }
    }

    /// Any JSON value nesting at most `depth` containers.
    pub fn any_value(&mut self, depth: usize) -> String {
        if let Some(Some(done)) = self.any_values.get(depth) {
            return done.clone();
        }
        let scalars = format!("(?:null|true|false|{}|\"{CHAR}*\")", numbers::NUMBER);
        let out = if depth == 0 {
            scalars
        } else {
            let inner = self.any_value(depth - 1);
            let ws = &self.ws;
            let sep = format!("{ws},{ws}");
            let member = format!("\"{CHAR}*\"{ws}:{ws}{inner}");
            format!(
                r"(?:{scalars}|\[{ws}(?:{inner}(?:{sep}{inner})*)?{ws}\]|\{{{ws}(?:{member}(?:{sep}{member})*)?{ws}\}})"
            )
        };
        if self.any_values.len() <= depth {
            self.any_values.resize(depth + 1, None);
        }
        self.any_values[depth] = Some(out.clone());
        out
    }

    /// The regex of values satisfying every schema of `conj` (empty: any value); `None` when none does.
    /// Conjunctions with a `$ref`-only subschema are compiled once per [`ConjPart`]s.
    pub fn compile_conj(&mut self, conj: &[SRef<'a>]) -> Result<Option<String>> {
        let Some(key) = self.conj_key(conj) else {
            return self.nested(|this| this.compile_conj_here(conj));
        };
        if let Some(hit) = self.conjs.get(&key)
            && self.nesting + hit.depth <= MAX_NESTING
        {
            let (regex, nodes) = (hit.regex.clone(), hit.nodes);
            self.pruned |= hit.pruned;
            self.ticks(nodes)?;
            return Ok(regex);
        }
        let (nodes, pruned, peak, nesting) =
            (self.nodes, self.pruned, self.peak_nesting, self.nesting);
        self.pruned = false;
        self.peak_nesting = nesting;
        let out = self.nested(|this| this.compile_conj_here(conj));
        let compiled = Compiled {
            regex: None,
            nodes: self.nodes - nodes,
            pruned: self.pruned,
            depth: self.peak_nesting - nesting,
        };
        self.pruned |= pruned;
        self.peak_nesting = self.peak_nesting.max(peak);
        let regex = out?;
        self.conjs.insert(
            key,
            Compiled {
                regex: regex.clone(),
                ..compiled
            },
        );
        Ok(regex)
    }

    /// The cache key of `conj`, when one of its subschemas is an object of a `$ref` alone (and
    /// annotations) that resolves; `None` otherwise (compiled without the cache).
    fn conj_key(&self, conj: &[SRef<'a>]) -> Option<Vec<ConjPart<'a>>> {
        let mut via_any_ref = false;
        let mut key = Vec::with_capacity(conj.len());
        for s in conj {
            let target = match s.value {
                Value::Object(map) if s.negated.is_none() => map
                    .get("$ref")
                    .and_then(Value::as_str)
                    .filter(|_| map.keys().all(|k| REF_ANNOTATIONS.contains(&k.as_str())))
                    .and_then(|reference| {
                        self.doc.resolve(reference, &s.resource, &s.pointer).ok()
                    }),
                _ => None,
            };
            let (expanded, on_level) = ConjPart::context(s);
            let part = match target {
                Some(target) => ConjPart {
                    via_ref: true,
                    value: target.value,
                    pointer: target.pointer,
                    resource: Rc::as_ptr(&target.resource),
                    negated: None,
                    expanded,
                    on_level,
                },
                None => ConjPart {
                    via_ref: false,
                    value: s.value,
                    pointer: s.pointer.clone(),
                    resource: Rc::as_ptr(&s.resource),
                    negated: s.negated,
                    expanded,
                    on_level,
                },
            };
            via_any_ref |= part.via_ref;
            key.push(part);
        }
        via_any_ref.then_some(key)
    }

    fn compile_conj_here(&mut self, conj: &[SRef<'a>]) -> Result<Option<String>> {
        if conj.is_empty() {
            return Ok(Some(self.any_value(self.options.any_value_depth)));
        }
        let norm = self.normalize_conj(conj)?;
        self.compile_norm(norm)
    }

    fn compile_norm(&mut self, mut norm: Norm<'a>) -> Result<Option<String>> {
        self.tick()?;
        if let Some(group) = norm.any_of.pop() {
            let mut alts = self.alternation();
            for branch in &group {
                let b = match branch {
                    Branch::Schema(r) => self.normalize(r)?,
                    Branch::Norm(b) => Norm::clone(b),
                };
                let merged = norm.clone().merge(b);
                if self.plainly_empty(&merged)? {
                    continue;
                }
                if let Some(re) = self.compile_norm(merged)? {
                    alts.push(re)?;
                }
            }
            return Ok(alts.finish());
        }
        let forbid = self.options.forbid_unlisted_properties;
        if norm.is_unconstrained(forbid) {
            return Ok(Some(self.any_value(self.options.any_value_depth)));
        }
        let types = norm.effective_types();
        if let Some(values) = norm.values.clone() {
            return self.compile_values(&norm, types, &values);
        }
        let mut alts = self.alternation();
        for t in [
            TypeSet::OBJECT,
            TypeSet::ARRAY,
            TypeSet::STRING,
            TypeSet::NUMBER,
            TypeSet::BOOLEAN,
            TypeSet::NULL,
        ] {
            if types.intersects(t)
                && let Some(re) = self.compile_type(&norm, types, t)?
            {
                alts.push(re)?;
            }
        }
        Ok(alts.finish())
    }

    /// Whether `norm` plainly has no valid value: no type, every listed value excluded, or a required
    /// property with none. Checked before the remaining `anyOf` groups are expanded, so that branches
    /// contradicting each other (`if`s over one discriminator) are cut at once instead of multiplied.
    #[inline(never)]
    fn plainly_empty(&mut self, norm: &Norm<'a>) -> Result<bool> {
        let no_value = |n: &Norm<'a>| {
            n.effective_types().is_empty()
                || n.values
                    .as_ref()
                    .is_some_and(|v| v.iter().all(|x| n.excluded.iter().any(|y| json_eq(x, y))))
        };
        if no_value(norm) {
            return Ok(true);
        }
        if norm.effective_types() != TypeSet::OBJECT || norm.any_of.is_empty() {
            return Ok(false);
        }
        for name in &norm.required {
            if let Some((_, conj)) = norm.props.iter().find(|(n, _)| n == name)
                && conj.len() > 1
                && no_value(&self.normalize_conj(conj)?)
            {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Values of one type `t` (for numbers: `integer` alone when `types` has no fractions).
    fn compile_type(
        &mut self,
        norm: &Norm<'a>,
        types: TypeSet,
        t: TypeSet,
    ) -> Result<Option<String>> {
        if norm.excluded.iter().any(|v| TypeSet::of(v).intersects(t)) {
            return self.compile_excluding(norm, types, t);
        }
        Ok(match t {
            TypeSet::NULL => Some("null".to_string()),
            TypeSet::BOOLEAN => Some("(?:true|false)".to_string()),
            TypeSet::NUMBER if !norm.multiple_of.is_empty() => numbers::multiple_of(
                &norm.multiple_of,
                &norm.lower,
                &norm.upper,
                types.intersects(TypeSet::FRACTION),
            )?,
            TypeSet::NUMBER => self.number(norm, types.intersects(TypeSet::FRACTION))?,
            TypeSet::STRING => self.compile_string(norm)?,
            TypeSet::ARRAY => self.compile_array(norm)?,
            _ => self.compile_object(norm)?,
        })
    }

    /// Values of type `t` other than the excluded ones of that type (complements of `enum`/`const`): exact
    /// for `null`, booleans and numbers (the ranges between the excluded numbers, as exclusive bounds:
    /// the narrowings of bounded numbers apply), strings with no other string keyword (strings without
    /// escapes, a narrowing, so that they provably differ from the excluded ones); refused with the `not`
    /// or `if` that excluded them for arrays, objects and constrained strings.
    #[inline(never)]
    fn compile_excluding(
        &mut self,
        norm: &Norm<'a>,
        types: TypeSet,
        t: TypeSet,
    ) -> Result<Option<String>> {
        let excluded = |v: &Value| norm.excluded.iter().any(|x| json_eq(x, v));
        let forbid = self.options.forbid_unlisted_properties;
        match t {
            TypeSet::NULL => Ok((!excluded(&Value::Null)).then(|| "null".to_string())),
            TypeSet::BOOLEAN => {
                let left: Vec<&str> = [(true, "true"), (false, "false")]
                    .into_iter()
                    .filter(|(b, _)| !excluded(&Value::Bool(*b)))
                    .map(|(_, text)| text)
                    .collect();
                Ok(match left.as_slice() {
                    [] => None,
                    [one] => Some(one.to_string()),
                    _ => Some("(?:true|false)".to_string()),
                })
            }
            TypeSet::STRING if !norm.constrains(TypeSet::STRING, forbid) => {
                let names: Vec<&str> = norm.excluded.iter().filter_map(|v| v.as_str()).collect();
                Ok(Some(strings::key_not_in(&names)))
            }
            TypeSet::NUMBER => {
                let mut cuts: Vec<&'a serde_json::Number> = Vec::new();
                for v in &norm.excluded {
                    if let Value::Number(k) = v
                        && !cuts
                            .iter()
                            .any(|c| json_eq(v, &Value::Number((*c).clone())))
                    {
                        cuts.push(k);
                    }
                }
                let key = |n: &serde_json::Number| n.as_f64().unwrap_or(f64::NAN);
                cuts.sort_by(|a, b| key(a).total_cmp(&key(b)));
                let bound = |value, keyword| Bound {
                    value,
                    exclusive: true,
                    keyword,
                    pointer: norm.excluded_at.clone(),
                };
                // The open ranges between consecutive excluded numbers.
                let mut alts = self.alternation();
                for i in 0..=cuts.len() {
                    let mut part = Norm {
                        excluded: Vec::new(),
                        ..norm.clone()
                    };
                    if i > 0 {
                        part.lower.push(bound(cuts[i - 1], "exclusiveMinimum"));
                    }
                    if let Some(&cut) = cuts.get(i) {
                        part.upper.push(bound(cut, "exclusiveMaximum"));
                    }
                    if let Some(re) = self.compile_type(&part, types, t)? {
                        alts.push(re)?;
                    }
                }
                Ok(alts.finish())
            }
            _ => Err(unsupported(norm.excluded_by, &norm.excluded_at)),
        }
    }

    /// The regex of the numbers (integers only without `fractions`) within `norm`'s bounds, compiled once
    /// per distinct set of bound values (errors, which name a bound's pointer, are not kept).
    fn number(&mut self, norm: &Norm<'a>, fractions: bool) -> Result<Option<String>> {
        let values = |bounds: &[Bound]| -> Vec<(String, bool)> {
            bounds
                .iter()
                .map(|b| (b.value.to_string(), b.exclusive))
                .collect()
        };
        let key = (fractions, values(&norm.lower), values(&norm.upper));
        if let Some(known) = self.numbers.get(&key) {
            return Ok(known.clone());
        }
        let regex = if fractions {
            numbers::number(&norm.lower, &norm.upper)?
        } else {
            numbers::integer(&norm.lower, &norm.upper)?
        };
        self.numbers.insert(key, regex.clone());
        Ok(regex)
    }

    /// `enum`/`const`: the listed values that pass the other keywords.
    fn compile_values(
        &mut self,
        norm: &Norm<'a>,
        types: TypeSet,
        values: &[&'a Value],
    ) -> Result<Option<String>> {
        let forbid = self.options.forbid_unlisted_properties;
        let mut checkers: Vec<(TypeSet, Option<Regex>)> = Vec::new();
        let mut alts = self.alternation();
        // Values with no whitespace to allow are plain texts, factored into one trie-shaped regex.
        let mut texts: Vec<String> = Vec::new();
        let mut done: HashSet<String> = HashSet::new();
        self.tick()?;
        for &value in values {
            let scalar = !matches!(value, Value::Array(_) | Value::Object(_));
            // A scalar's canonical key is its compact text, and repeated texts are dropped by
            // `alternation_of`: only arrays and objects need the set (a large `enum` of strings skips it).
            let key = literal::canonical_key(value);
            if (!scalar && !done.insert(key.clone()))
                || norm.excluded.iter().any(|x| json_eq(x, value))
            {
                continue;
            }
            let own = TypeSet::of(value);
            let t = if own.intersects(TypeSet::NUMBER) {
                TypeSet::NUMBER
            } else {
                own
            };
            let allowed = if own == TypeSet::INTEGER {
                types.intersects(TypeSet::NUMBER)
            } else {
                types.intersects(own)
            };
            if !allowed {
                continue;
            }
            if norm.constrains(t, forbid) {
                let position = match checkers.iter().position(|(c, _)| *c == t) {
                    Some(p) => p,
                    None => {
                        // Excluded values are filtered above, not by the checker.
                        let plain = Norm {
                            excluded: Vec::new(),
                            ..norm.clone()
                        };
                        let checker = match self.compile_type(&plain, types, t)? {
                            Some(re) => Some(Regex::new(&format!("^(?:{re})$")).map_err(|e| {
                                Error::InvalidRegex {
                                    reason: e.to_string(),
                                }
                            })?),
                            None => None,
                        };
                        checkers.push((t, checker));
                        checkers.len() - 1
                    }
                };
                let passes = checkers[position].1.as_ref().is_some_and(|re| {
                    if scalar {
                        re.is_match(&key)
                    } else {
                        re.is_match(&literal::compact(value))
                    }
                });
                if !passes {
                    continue;
                }
            }
            if scalar || self.ws.is_empty() {
                // As long as the schema's own text: the factored regex is checked against the limit.
                texts.push(if scalar { key } else { literal::compact(value) });
            } else {
                alts.push(literal::regex(value, &self.ws))?;
            }
        }
        if let Some(re) = literal::alternation_of(&mut texts) {
            alts.push(re)?;
        }
        Ok(alts.finish())
    }

    fn compile_string(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
        let (min, max) = (norm.min_length, norm.max_length);
        let mut formats: Vec<&(&str, String)> = Vec::new();
        for f in &norm.formats {
            if !formats.iter().any(|g| g.0 == f.0) {
                formats.push(f);
            }
        }
        let mut patterns: Vec<&(&str, String)> = Vec::new();
        for p in &norm.patterns {
            if !patterns.iter().any(|q| q.0 == p.0) {
                patterns.push(p);
            }
        }
        if formats.len() > 1 {
            return Err(unsupported("format", &formats[1].1));
        }
        if patterns.len() > 1 {
            return Err(unsupported("pattern", &patterns[1].1));
        }
        // Length limits a format or an anchored pattern already implies are redundant; others cannot be
        // intersected with it.
        let check_lengths = |lo: u64, hi: Option<u64>, pointer: &str| -> Result<()> {
            if lo < min {
                return Err(unsupported("minLength", pointer));
            }
            if let Some(max) = max
                && hi.is_none_or(|h| h > max)
            {
                return Err(unsupported("maxLength", pointer));
            }
            Ok(())
        };
        if let Some((name, pointer)) = formats.first() {
            let Some(format) = formats::format(name) else {
                return Err(unsupported("format", pointer));
            };
            if let Some((_, p)) = patterns.first() {
                return Err(unsupported("pattern", p));
            }
            check_lengths(format.min_len, Some(format.max_len), pointer)?;
            return Ok(Some(format!("\"{}\"", format.regex)));
        }
        if let Some((source, pointer)) = patterns.first() {
            let translated = pattern::translate(source, pointer)?;
            check_lengths(translated.min_len, translated.max_len, pointer)?;
            return Ok(translated.content.map(|c| format!("\"{c}\"")));
        }
        Ok(strings::string(min, max))
    }
}
