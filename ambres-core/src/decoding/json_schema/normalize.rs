//! Normal form of a schema: every keyword of a schema object, its `$ref` targets and its `allOf` branches
//! merged into one [`Norm`], with subschemas of properties, items and `anyOf` branches kept as references to
//! be compiled later (so recursion is expanded lazily, one structural level at a time).

use std::rc::Rc;

use serde_json::{Number, Value};

use super::compile::Compiler;
use super::formats;
use super::keywords::{
    KeywordKind, classify, count, invalid, push_pointer, schema_array, unsupported,
};
use super::literal::json_eq;
use super::resolve::{Dialect, Resource};
use crate::Result;

/// A set of JSON types; `integer` and non-integral numbers are separate members.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct TypeSet(u8);

impl TypeSet {
    pub const NULL: TypeSet = TypeSet(1);
    pub const BOOLEAN: TypeSet = TypeSet(2);
    pub const OBJECT: TypeSet = TypeSet(4);
    pub const ARRAY: TypeSet = TypeSet(8);
    pub const STRING: TypeSet = TypeSet(16);
    pub const INTEGER: TypeSet = TypeSet(32);
    /// Numbers with a non-zero fraction.
    pub const FRACTION: TypeSet = TypeSet(64);
    pub const NUMBER: TypeSet = TypeSet(32 | 64);
    pub const ALL: TypeSet = TypeSet(127);
    pub const EMPTY: TypeSet = TypeSet(0);

    /// The type named `name` in a `type` keyword.
    pub fn named(name: &str) -> Option<TypeSet> {
        Some(match name {
            "null" => Self::NULL,
            "boolean" => Self::BOOLEAN,
            "object" => Self::OBJECT,
            "array" => Self::ARRAY,
            "string" => Self::STRING,
            "integer" => Self::INTEGER,
            "number" => Self::NUMBER,
            _ => return None,
        })
    }

    /// The type of `value`.
    pub fn of(value: &Value) -> TypeSet {
        match value {
            Value::Null => Self::NULL,
            Value::Bool(_) => Self::BOOLEAN,
            Value::Object(_) => Self::OBJECT,
            Value::Array(_) => Self::ARRAY,
            Value::String(_) => Self::STRING,
            Value::Number(n) if super::literal::integral(n).is_some() => Self::INTEGER,
            Value::Number(_) => Self::FRACTION,
        }
    }

    pub fn and(self, other: TypeSet) -> TypeSet {
        TypeSet(self.0 & other.0)
    }

    pub fn or(self, other: TypeSet) -> TypeSet {
        TypeSet(self.0 | other.0)
    }

    pub fn intersects(self, other: TypeSet) -> bool {
        self.0 & other.0 != 0
    }

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// The types not in `self`.
    pub fn complement(self) -> TypeSet {
        TypeSet(Self::ALL.0 & !self.0)
    }
}

/// The schema `false`, for properties a `not` forbids.
static FALSE: Value = Value::Bool(false);

/// A subschema to normalise later, with the `$ref` targets expanded on the way to it.
#[derive(Clone, Debug)]
pub(super) struct SRef<'a> {
    /// The schema.
    pub value: &'a Value,
    /// Its JSON pointer in the document.
    pub pointer: String,
    /// The resource its relative references resolve in.
    pub resource: Rc<Resource<'a>>,
    /// Pointers of the `$ref` targets expanded from the root to here.
    pub chain: Rc<Vec<String>>,
    /// Where in `chain` the current structural level starts: a target found again after this index is a
    /// cycle that produces no JSON, before it a recursion.
    pub level_start: usize,
    /// `Some(keyword)`: the values this subschema rejects (its complement, see [`Compiler::complement`]),
    /// not those it accepts, for the `not` or `if` (`keyword`, named in refusals) that complemented it: a
    /// property value a complement requires to fail the property's schema.
    pub negated: Option<&'static str>,
}

impl<'a> SRef<'a> {
    /// A subschema on the same structural level (`allOf`, `anyOf`, … branches).
    pub fn same_level(&self, value: &'a Value, pointer: String) -> SRef<'a> {
        SRef {
            value,
            pointer,
            resource: Rc::clone(&self.resource),
            chain: Rc::clone(&self.chain),
            level_start: self.level_start,
            negated: None,
        }
    }

    /// A subschema one structural level down (a property value, an array element).
    pub fn child(&self, value: &'a Value, pointer: String) -> SRef<'a> {
        SRef {
            value,
            pointer,
            resource: Rc::clone(&self.resource),
            chain: Rc::clone(&self.chain),
            level_start: self.chain.len(),
            negated: None,
        }
    }

    /// The complement of this subschema (the values it rejects), as `keyword` (`not` or `if`) asks for it;
    /// of a negated one, the subschema itself.
    pub fn negate(&self, keyword: &'static str) -> SRef<'a> {
        SRef {
            negated: match self.negated {
                Some(_) => None,
                None => Some(keyword),
            },
            ..self.clone()
        }
    }
}

/// One branch of an `anyOf`/`oneOf` group: a subschema normalised when the group is compiled, or a
/// schema built by the normaliser (the branches of a complement, of `if`/`then`/`else`).
#[derive(Clone, Debug)]
pub(super) enum Branch<'a> {
    Schema(SRef<'a>),
    Norm(Box<Norm<'a>>),
}

/// A numeric bound keyword.
#[derive(Clone, Debug)]
pub(super) struct Bound<'a> {
    pub value: &'a Number,
    pub exclusive: bool,
    pub keyword: &'static str,
    pub pointer: String,
}

/// The `contains` of a schema with its `minContains` and `maxContains`.
#[derive(Clone, Debug)]
pub(super) struct Contains<'a> {
    pub schema: SRef<'a>,
    /// `minContains` (default 1).
    pub min: u64,
    /// `maxContains`.
    pub max: Option<u64>,
    /// The pointer of the schema object holding `contains`.
    pub at: String,
    /// Two `contains` met in an `allOf`/`$ref` merge: refused when compiled.
    pub conflict: bool,
}

/// The `patternProperties` of a schema (merged ones concatenated).
#[derive(Clone, Debug)]
pub(super) struct PatternProps<'a> {
    /// Each ECMA-262 key pattern with its value schema.
    pub list: Vec<(&'a str, SRef<'a>)>,
    /// The pointer of the (first) `patternProperties` keyword.
    pub at: String,
    /// Set when `patternProperties` of one schema met `properties` or `additionalProperties` of another
    /// in an `allOf`/`$ref` merge (which keys each `additionalProperties` covers is then lost): the
    /// pointer of that `patternProperties`, refused when the object is compiled.
    pub conflict: Option<String>,
}

/// A conjunction of subschemas (empty: anything).
pub(super) type Conj<'a> = Vec<SRef<'a>>;

/// One schema, all its applicators merged.
#[derive(Clone, Debug)]
pub(super) struct Norm<'a> {
    pub types: TypeSet,
    /// From `enum`/`const`: the only values allowed (still subject to the other keywords).
    pub values: Option<Vec<&'a Value>>,
    /// From the complement of `enum`/`const` (`not`, `if`): values not allowed.
    pub excluded: Vec<&'a Value>,
    /// The pointer of the schema whose `not` or `if` excluded them, and that keyword (for refusals).
    pub excluded_at: String,
    pub excluded_by: &'static str,
    pub min_length: u64,
    pub max_length: Option<u64>,
    /// `(pattern, pointer of its schema)`.
    pub patterns: Vec<(&'a str, String)>,
    /// `(format, pointer of its schema)`.
    pub formats: Vec<(&'a str, String)>,
    pub lower: Vec<Bound<'a>>,
    pub upper: Vec<Bound<'a>>,
    /// `multipleOf` values, with the pointer of their schema.
    pub multiple_of: Vec<(&'a Number, String)>,
    pub prefix: Vec<Conj<'a>>,
    /// `None`: no `items` keyword.
    pub items: Option<Conj<'a>>,
    pub min_items: u64,
    pub max_items: Option<u64>,
    /// `uniqueItems: true`: the pointer of its schema.
    pub unique_items: Option<String>,
    /// `contains` (with `minContains`/`maxContains`), when present (boxed, like `pattern_props`).
    pub contains: Option<Box<Contains<'a>>>,
    pub props: Vec<(&'a str, Conj<'a>)>,
    pub required: Vec<&'a str>,
    /// `minProperties`, and the pointer of the schema that set it.
    pub min_properties: u64,
    pub min_properties_at: String,
    /// `maxProperties`.
    pub max_properties: Option<u64>,
    /// `None`: no `additionalProperties` keyword.
    pub additional: Option<Conj<'a>>,
    /// `patternProperties`, when present (boxed: a `Norm` sits on the stack at every nesting level).
    pub pattern_props: Option<Box<PatternProps<'a>>>,
    /// Groups of `anyOf`/`oneOf` branches (and of complements and `if`/`then`/`else`); one branch of each
    /// must hold.
    pub any_of: Vec<Vec<Branch<'a>>>,
    /// A `$ref` was cut off at the recursion limit.
    pub pruned: bool,
    /// Types a narrowing left out of `types` although the schema allows values of them (`not` of a type
    /// set with `integer` and without `number` drops numbers with a fraction): `types` is then an
    /// under-approximation, and proofs about every valid value (`oneOf` disjointness) add these back
    /// through [`Norm::over_types`].
    pub widened: TypeSet,
}

impl<'a> Norm<'a> {
    /// The schema `true`.
    pub fn any() -> Self {
        Norm {
            types: TypeSet::ALL,
            values: None,
            excluded: Vec::new(),
            excluded_at: String::new(),
            excluded_by: "not",
            min_length: 0,
            max_length: None,
            patterns: Vec::new(),
            formats: Vec::new(),
            lower: Vec::new(),
            upper: Vec::new(),
            multiple_of: Vec::new(),
            prefix: Vec::new(),
            items: None,
            min_items: 0,
            max_items: None,
            unique_items: None,
            contains: None,
            props: Vec::new(),
            required: Vec::new(),
            min_properties: 0,
            min_properties_at: String::new(),
            max_properties: None,
            additional: None,
            pattern_props: None,
            any_of: Vec::new(),
            pruned: false,
            widened: TypeSet::EMPTY,
        }
    }

    /// The schema `false`.
    pub fn none() -> Self {
        Norm {
            types: TypeSet::EMPTY,
            ..Norm::any()
        }
    }

    /// The types a valid value can have, narrowed by `enum`/`const`.
    pub fn effective_types(&self) -> TypeSet {
        match &self.values {
            None => self.types,
            Some(values) => {
                let mut of_values = TypeSet::EMPTY;
                for v in values {
                    let t = TypeSet::of(v);
                    // An integral value is also a valid `number`.
                    of_values = of_values.or(t);
                }
                let mut t = self.types.and(of_values);
                if of_values.intersects(TypeSet::INTEGER)
                    && self.types.intersects(TypeSet::FRACTION)
                {
                    t = t.or(TypeSet::INTEGER);
                }
                t
            }
        }
    }

    /// At least the types every value valid for the schema can have: [`Norm::effective_types`] with the
    /// types a narrowing left out added back (for proofs that must over-approximate).
    pub fn over_types(&self) -> TypeSet {
        self.effective_types().or(self.widened)
    }

    /// Whether keywords restrict values of type `t` (one member of [`TypeSet`]).
    pub fn constrains(&self, t: TypeSet, forbid_unlisted: bool) -> bool {
        if t == TypeSet::STRING {
            self.min_length > 0
                || self.max_length.is_some()
                || !self.patterns.is_empty()
                || !self.formats.is_empty()
        } else if t.intersects(TypeSet::NUMBER) {
            !self.lower.is_empty() || !self.upper.is_empty() || !self.multiple_of.is_empty()
        } else if t == TypeSet::ARRAY {
            !self.prefix.is_empty()
                || self.items.is_some()
                || self.min_items > 0
                || self.max_items.is_some()
                || self.unique_items.is_some()
                || self.contains.is_some()
        } else if t == TypeSet::OBJECT {
            !self.props.is_empty()
                || !self.required.is_empty()
                || self.additional.is_some()
                || self.pattern_props.is_some()
                || self.min_properties > 0
                || self.max_properties.is_some()
                || forbid_unlisted
        } else {
            false
        }
    }

    /// No keyword restricts anything: any value.
    pub fn is_unconstrained(&self, forbid_unlisted: bool) -> bool {
        self.types == TypeSet::ALL
            && self.values.is_none()
            && self.excluded.is_empty()
            && self.any_of.is_empty()
            && ![
                TypeSet::STRING,
                TypeSet::NUMBER,
                TypeSet::ARRAY,
                TypeSet::OBJECT,
            ]
            .iter()
            .any(|&t| self.constrains(t, forbid_unlisted))
    }

    /// The conjunction a property `name` must satisfy here.
    fn property(&self, name: &str) -> Conj<'a> {
        match self.props.iter().find(|(n, _)| *n == name) {
            Some((_, conj)) => conj.clone(),
            None => self.additional.clone().unwrap_or_default(),
        }
    }

    /// The conjunction element `index` must satisfy here.
    fn element(&self, index: usize) -> Conj<'a> {
        match self.prefix.get(index) {
            Some(conj) => conj.clone(),
            None => self.items.clone().unwrap_or_default(),
        }
    }

    /// The `patternProperties` of `self` and `other` merged: a conflict where one's patterns meet the
    /// other's `properties` or `additionalProperties`.
    fn merged_pattern_props(&self, other: &Norm<'a>) -> Option<Box<PatternProps<'a>>> {
        let (a, b) = (
            self.pattern_props.as_deref(),
            other.pattern_props.as_deref(),
        );
        let first = a.or(b)?;
        let meets = |p: Option<&PatternProps<'a>>, n: &Norm<'a>| {
            p.filter(|_| !n.props.is_empty() || n.additional.is_some())
                .map(|p| p.at.clone())
        };
        let conflict = a
            .and_then(|p| p.conflict.clone())
            .or_else(|| b.and_then(|p| p.conflict.clone()))
            .or_else(|| meets(a, other))
            .or_else(|| meets(b, self));
        let list = a
            .into_iter()
            .chain(b)
            .flat_map(|p| p.list.iter().cloned())
            .collect();
        Some(Box::new(PatternProps {
            list,
            at: first.at.clone(),
            conflict,
        }))
    }

    /// Both `self` and `other` (allOf).
    pub fn merge(self, other: Norm<'a>) -> Norm<'a> {
        let pattern_props = self.merged_pattern_props(&other);
        let contains = match (&self.contains, &other.contains) {
            (Some(a), Some(_)) => Some(Box::new(Contains {
                conflict: true,
                ..Contains::clone(a)
            })),
            (a, b) => a.clone().or_else(|| b.clone()),
        };
        let values = match (self.values.clone(), other.values.clone()) {
            (None, v) | (v, None) => v,
            (Some(a), Some(b)) => Some(
                a.into_iter()
                    .filter(|x| b.iter().any(|y| json_eq(x, y)))
                    .collect(),
            ),
        };
        let prefix_len = self.prefix.len().max(other.prefix.len());
        let prefix = (0..prefix_len)
            .map(|i| {
                let mut conj = self.element(i);
                conj.extend(other.element(i));
                conj
            })
            .collect();
        let items = match (&self.items, &other.items) {
            (None, None) => None,
            (a, b) => Some(a.iter().chain(b.iter()).flatten().cloned().collect()),
        };
        let mut props: Vec<(&'a str, Conj<'a>)> =
            Vec::with_capacity(self.props.len() + other.props.len());
        for (name, conj) in &self.props {
            let mut conj = conj.clone();
            conj.extend(other.property(name));
            props.push((name, conj));
        }
        for (name, conj) in &other.props {
            if !self.props.iter().any(|(n, _)| n == name) {
                let mut merged = self.additional.clone().unwrap_or_default();
                merged.extend(conj.iter().cloned());
                props.push((name, merged));
            }
        }
        let additional = match (&self.additional, &other.additional) {
            (None, None) => None,
            (a, b) => Some(a.iter().chain(b.iter()).flatten().cloned().collect()),
        };
        let mut required = self.required;
        for name in other.required {
            if !required.contains(&name) {
                required.push(name);
            }
        }
        let mut patterns = self.patterns;
        patterns.extend(other.patterns);
        let mut formats = self.formats;
        formats.extend(other.formats);
        let mut lower = self.lower;
        lower.extend(other.lower);
        let mut upper = self.upper;
        upper.extend(other.upper);
        let mut multiple_of = self.multiple_of;
        multiple_of.extend(other.multiple_of);
        let mut any_of = self.any_of;
        any_of.extend(other.any_of);
        let (excluded_at, excluded_by) = if self.excluded.is_empty() {
            (other.excluded_at, other.excluded_by)
        } else {
            (self.excluded_at, self.excluded_by)
        };
        let mut excluded = self.excluded;
        excluded.extend(other.excluded);
        Norm {
            types: self.types.and(other.types),
            values,
            excluded,
            excluded_at,
            excluded_by,
            min_length: self.min_length.max(other.min_length),
            max_length: min_option(self.max_length, other.max_length),
            patterns,
            formats,
            lower,
            upper,
            multiple_of,
            prefix,
            items,
            min_items: self.min_items.max(other.min_items),
            max_items: min_option(self.max_items, other.max_items),
            unique_items: self.unique_items.or(other.unique_items),
            contains,
            props,
            required,
            min_properties_at: if other.min_properties > self.min_properties {
                other.min_properties_at
            } else {
                self.min_properties_at
            },
            min_properties: self.min_properties.max(other.min_properties),
            max_properties: min_option(self.max_properties, other.max_properties),
            additional,
            pattern_props,
            any_of,
            pruned: self.pruned || other.pruned,
            widened: self.widened.or(other.widened),
        }
    }
}

/// The `contains` keyword `value` (at pointer `at`) of schema `s` (whose keywords are `map`), with its
/// `minContains` and `maxContains`. Out of line: see [`Compiler::push_normalized`].
#[inline(never)]
fn contains_of<'a>(
    s: &SRef<'a>,
    map: &'a serde_json::Map<String, Value>,
    value: &'a Value,
    at: String,
) -> Result<Box<Contains<'a>>> {
    let bound = |key: &str| {
        map.get(key)
            .map(|v| count(v, &push_pointer(&s.pointer, key)))
            .transpose()
    };
    Ok(Box::new(Contains {
        schema: s.child(value, at),
        min: bound("minContains")?.unwrap_or(1),
        max: bound("maxContains")?,
        at: s.pointer.clone(),
        conflict: false,
    }))
}

/// Pushes the schema that allows only `values` (`enum`, `const`). Out of line: see
/// [`Compiler::push_normalized`].
#[inline(never)]
fn push_values<'a>(applied: &mut Vec<Norm<'a>>, values: Vec<&'a Value>) {
    applied.push(Norm {
        values: Some(values),
        ..Norm::any()
    });
}

/// The `patternProperties` keyword `value` (at pointer `at`) of schema `s`. Out of line: normalizing
/// recurses once per nesting level, so its frame stays small.
#[inline(never)]
fn pattern_props<'a>(s: &SRef<'a>, value: &'a Value, at: String) -> Result<Box<PatternProps<'a>>> {
    let members = value
        .as_object()
        .ok_or_else(|| invalid(&at, "expected an object"))?;
    let list = members
        .iter()
        .map(|(pattern, sub)| (pattern.as_str(), s.child(sub, push_pointer(&at, pattern))))
        .collect();
    Ok(Box::new(PatternProps {
        list,
        at,
        conflict: None,
    }))
}

fn min_option(a: Option<u64>, b: Option<u64>) -> Option<u64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, None) => a,
        (None, b) => b,
    }
}

/// The schema that holds where one of `branches` does (`false` for none).
pub(super) fn disjunction<'a>(mut branches: Vec<Norm<'a>>) -> Norm<'a> {
    match branches.len() {
        0 => Norm::none(),
        1 => branches.pop().unwrap_or_else(Norm::none),
        _ => Norm {
            any_of: vec![
                branches
                    .into_iter()
                    .map(|b| Branch::Norm(Box::new(b)))
                    .collect(),
            ],
            ..Norm::any()
        },
    }
}

impl<'a> Bound<'a> {
    /// The bound that holds exactly where this one fails (`minimum: 3` → `exclusiveMaximum: 3`).
    fn flipped(&self) -> Bound<'a> {
        let keyword = match (self.keyword.ends_with("inimum"), self.exclusive) {
            (true, false) => "exclusiveMaximum",
            (true, true) => "maximum",
            (false, false) => "exclusiveMinimum",
            (false, true) => "minimum",
        };
        Bound {
            value: self.value,
            exclusive: !self.exclusive,
            keyword,
            pointer: self.pointer.clone(),
        }
    }
}

impl<'a> Compiler<'a> {
    /// Pushes the schema `not: value` (at pointer `at`, in schema `s`): the complement of `value`'s normal
    /// form where [`Compiler::complement`] decides it, else refused with `not` at `s`. Out of line:
    /// normalizing recurses once per nesting level.
    #[inline(never)]
    fn push_negation(
        &mut self,
        s: &SRef<'a>,
        value: &'a Value,
        at: String,
        applied: &mut Vec<Norm<'a>>,
    ) -> Result<()> {
        let inner = s.same_level(value, at);
        let norm = self.normalize(&inner)?;
        let branches = self
            .complement(&inner, norm, "not")?
            .ok_or_else(|| unsupported("not", &s.pointer))?;
        applied.push(disjunction(branches));
        Ok(())
    }

    /// Normalizes `s` onto `applied`. Out of line (and pushing rather than returning) so that the
    /// normalizer's own frame, one per nesting level, holds no `Norm` temporary.
    #[inline(never)]
    fn push_normalized(&mut self, s: &SRef<'a>, applied: &mut Vec<Norm<'a>>) -> Result<()> {
        let norm = self.normalize(s)?;
        applied.push(norm);
        Ok(())
    }

    /// Pushes `if: value` of schema `s` (whose keywords are `map`) with its `then` and `else`: `then` or
    /// not `if` (without `else`), `if` or `else` (without `then`), else (`if` and `then`) or (not `if` and
    /// `else`), each exact; the complement of `if` is [`Compiler::complement`]'s, and where it is not
    /// decidable the schema is refused with `if` at `s`. Out of line: see [`Compiler::push_negation`].
    #[inline(never)]
    fn push_condition(
        &mut self,
        s: &SRef<'a>,
        map: &'a serde_json::Map<String, Value>,
        value: &'a Value,
        applied: &mut Vec<Norm<'a>>,
    ) -> Result<()> {
        let branch = |key: &str| {
            map.get(key)
                .map(|v| s.same_level(v, push_pointer(&s.pointer, key)))
        };
        let (then, otherwise) = (branch("then"), branch("else"));
        let condition = s.same_level(value, push_pointer(&s.pointer, "if"));
        let holds = self.normalize(&condition)?;
        let refuse = || unsupported("if", &s.pointer);
        let branches = match (then, otherwise) {
            (None, None) => return Ok(()),
            (None, Some(otherwise)) => vec![holds, self.normalize(&otherwise)?],
            (Some(then), otherwise) => {
                let then = self.normalize(&then)?;
                let otherwise = match otherwise {
                    Some(o) => Some(self.normalize(&o)?),
                    None => None,
                };
                let fails = self
                    .complement(&condition, holds.clone(), "if")?
                    .ok_or_else(refuse)?;
                // With `if` kept in the `then` branch, branches over one discriminator contradict each
                // other and are pruned when compiled (`then` alone would multiply them).
                let mut out = vec![holds.merge(then)];
                for f in fails {
                    out.push(match &otherwise {
                        Some(o) => f.merge(o.clone()),
                        None => f,
                    });
                }
                out
            }
        };
        applied.push(disjunction(branches));
        Ok(())
    }

    /// The complement of `norm`, the normal form of subschema `s`, as a disjunction of schemas (empty:
    /// `norm` holds for every value), where it is decidable: types (without `integer`, numbers with a
    /// fraction are left out, a narrowing recorded in `widened`), `enum`/`const` (the values excluded),
    /// excluded values (those values), `minLength`/`maxLength`, numeric bounds (each flipped), `properties`
    /// (an object where the property is present and fails its schema: that schema complemented in turn
    /// when compiled), `required` (an object without the name), and `anyOf`/`oneOf` groups (every branch
    /// complemented). `None` for any other keyword, and for a normal form that is itself a narrowing
    /// (`widened`, a pruned `$ref`, `patternProperties`): its complement would be wider than the schema's.
    pub(super) fn complement(
        &mut self,
        s: &SRef<'a>,
        n: Norm<'a>,
        keyword: &'static str,
    ) -> Result<Option<Vec<Norm<'a>>>> {
        self.tick()?;
        if n.pruned
            || !n.widened.is_empty()
            || n.pattern_props.is_some()
            || n.contains.is_some()
            || !n.formats.is_empty()
            || !n.patterns.is_empty()
            || n.additional.is_some()
            || !n.prefix.is_empty()
            || n.items.is_some()
            || n.min_items > 0
            || n.max_items.is_some()
            || n.unique_items.is_some()
            || n.min_properties > 0
            || n.max_properties.is_some()
            || !n.multiple_of.is_empty()
        {
            return Ok(None);
        }
        let mut out = Vec::new();
        let mut types = n.types.complement();
        let mut widened = TypeSet::EMPTY;
        // Numbers with a fraction but no integers: the number regexes cannot tell them apart.
        if types.intersects(TypeSet::FRACTION) && !types.intersects(TypeSet::INTEGER) {
            widened = TypeSet::FRACTION;
            types = types.and(TypeSet::FRACTION.complement());
        }
        if !types.is_empty() || !widened.is_empty() {
            out.push(Norm {
                types,
                widened,
                ..Norm::any()
            });
        }
        if let Some(values) = &n.values {
            out.push(Norm {
                excluded: values.clone(),
                excluded_at: s.pointer.clone(),
                excluded_by: keyword,
                ..Norm::any()
            });
        }
        if !n.excluded.is_empty() {
            out.push(Norm {
                values: Some(n.excluded.clone()),
                ..Norm::any()
            });
        }
        if n.min_length > 0 {
            out.push(Norm {
                types: TypeSet::STRING,
                max_length: Some(n.min_length - 1),
                ..Norm::any()
            });
        }
        if let Some(max) = n.max_length {
            out.push(Norm {
                types: TypeSet::STRING,
                min_length: max.saturating_add(1),
                ..Norm::any()
            });
        }
        for bound in &n.lower {
            out.push(Norm {
                types: TypeSet::NUMBER,
                upper: vec![bound.flipped()],
                ..Norm::any()
            });
        }
        for bound in &n.upper {
            out.push(Norm {
                types: TypeSet::NUMBER,
                lower: vec![bound.flipped()],
                ..Norm::any()
            });
        }
        for (name, conj) in &n.props {
            for sub in conj {
                out.push(Norm {
                    types: TypeSet::OBJECT,
                    required: vec![name],
                    props: vec![(name, vec![sub.negate(keyword)])],
                    ..Norm::any()
                });
            }
        }
        for name in &n.required {
            out.push(Norm {
                types: TypeSet::OBJECT,
                props: vec![(
                    name,
                    vec![s.child(&FALSE, push_pointer(&s.pointer, "required"))],
                )],
                ..Norm::any()
            });
        }
        for group in &n.any_of {
            // Every branch fails: the conjunction of their complements.
            let mut all = Norm::any();
            let mut satisfiable = true;
            for branch in group {
                let (norm, at) = match branch {
                    Branch::Schema(r) => (self.normalize(r)?, r),
                    Branch::Norm(norm) => (Norm::clone(norm), s),
                };
                let Some(fails) = self.complement(at, norm, keyword)? else {
                    return Ok(None);
                };
                if fails.is_empty() {
                    satisfiable = false;
                    break;
                }
                all = all.merge(disjunction(fails));
            }
            if satisfiable {
                out.push(all);
            }
        }
        Ok(Some(out))
    }

    /// Normalises a conjunction (empty: `true`).
    pub(super) fn normalize_conj(&mut self, conj: &[SRef<'a>]) -> Result<Norm<'a>> {
        let mut norm = Norm::any();
        for s in conj {
            norm = norm.merge(self.normalize(s)?);
        }
        Ok(norm)
    }

    /// Normalises one schema: its keywords, `$ref` and `allOf` merged; `anyOf`/`oneOf` kept as groups.
    pub(super) fn normalize(&mut self, s: &SRef<'a>) -> Result<Norm<'a>> {
        if let Some(keyword) = s.negated {
            return self.normalize_negated(s, keyword);
        }
        self.nested(|this| this.normalize_here(s))
    }

    /// The complement of the negated `s` (refused with `keyword`, the `not` or `if` that negated it, at its
    /// schema where not decidable). Out of line: see [`Compiler::push_negation`].
    #[inline(never)]
    fn normalize_negated(&mut self, s: &SRef<'a>, keyword: &'static str) -> Result<Norm<'a>> {
        let positive = SRef {
            negated: None,
            ..s.clone()
        };
        let norm = self.normalize(&positive)?;
        let fails = self
            .complement(&positive, norm, keyword)?
            .ok_or_else(|| unsupported(keyword, &positive.pointer))?;
        Ok(disjunction(fails))
    }

    fn normalize_here(&mut self, s: &SRef<'a>) -> Result<Norm<'a>> {
        self.tick()?;
        let map = match s.value {
            Value::Bool(true) => return Ok(Norm::any()),
            Value::Bool(false) => return Ok(Norm::none()),
            Value::Object(map) => map,
            _ => {
                return Err(invalid(
                    &s.pointer,
                    "a schema must be an object or a boolean",
                ));
            }
        };
        let mut s = s.clone();
        let dialect = Dialect::of(map, s.resource.dialect);
        if dialect.id_of(map).is_some_and(|id| !id.starts_with('#'))
            && s.pointer != s.resource.pointer
        {
            s.resource = self.doc.resource_of(&s.pointer);
        }
        let strict = self.options.strict_keywords;
        // Up to draft-07, `$ref` hides every other keyword beside it.
        let ref_only = dialect.ref_overrides() && map.contains_key("$ref");
        let at = |key: &str| push_pointer(&s.pointer, key);
        // This object's own keywords go straight into `n` (its `additionalProperties` and `items` do not
        // apply to its own `properties` and `prefixItems`); `enum`/`const`, `$ref` targets and `allOf`
        // branches are merged in at the end.
        let mut n = Norm::any();
        let mut applied: Vec<Norm<'a>> = Vec::new();
        // Where this object's `oneOf` groups are in `n.any_of`.
        let mut one_of: Vec<usize> = Vec::new();
        for (key, value) in map {
            if ref_only && key != "$ref" {
                continue;
            }
            match classify(map, key, value, strict) {
                KeywordKind::Ignored => continue,
                KeywordKind::Unsupported => return Err(unsupported(key, &s.pointer)),
                KeywordKind::Supported => {}
            }
            match key.as_str() {
                "type" => n.types = n.types.and(parse_type(value, &at(key))?),
                "enum" => {
                    let values = value
                        .as_array()
                        .ok_or_else(|| invalid(at(key), "expected an array"))?;
                    push_values(&mut applied, values.iter().collect());
                }
                "const" => push_values(&mut applied, vec![value]),
                "properties" => {
                    let members = value
                        .as_object()
                        .ok_or_else(|| invalid(at(key), "expected an object"))?;
                    for (name, sub) in members {
                        n.props
                            .push((name, vec![s.child(sub, push_pointer(&at(key), name))]));
                    }
                }
                "required" => {
                    let names = value
                        .as_array()
                        .ok_or_else(|| invalid(at(key), "expected an array"))?;
                    for name in names {
                        let name = name
                            .as_str()
                            .ok_or_else(|| invalid(at(key), "expected strings"))?;
                        if n.required.contains(&name) {
                            return Err(invalid(at(key), format!("`{name}` is listed twice")));
                        }
                        n.required.push(name);
                    }
                }
                "additionalProperties" => n.additional = Some(vec![s.child(value, at(key))]),
                "patternProperties" => n.pattern_props = Some(pattern_props(&s, value, at(key))?),
                // Draft-04 to 07 tuples: an array `items` is `prefixItems`, `additionalItems` the rest.
                "items" if value.is_array() => {
                    n.prefix = tuple(&s, value, &at(key))?;
                    if let Some(rest) = map.get("additionalItems") {
                        n.items = Some(vec![s.child(rest, at("additionalItems"))]);
                    }
                }
                "items" => n.items = Some(vec![s.child(value, at(key))]),
                // Without an array `items` beside it, `additionalItems` does nothing (`classify`).
                "additionalItems" => {}
                "prefixItems" => n.prefix = tuple(&s, value, &at(key))?,
                "minProperties" => {
                    n.min_properties = n.min_properties.max(count(value, &at(key))?);
                    n.min_properties_at = s.pointer.clone();
                }
                "maxProperties" => {
                    n.max_properties = min_option(n.max_properties, Some(count(value, &at(key))?))
                }
                "uniqueItems" => match value {
                    Value::Bool(true) => n.unique_items = Some(s.pointer.clone()),
                    Value::Bool(false) => {}
                    _ => return Err(invalid(at(key), "expected a boolean")),
                },
                "minItems" => n.min_items = n.min_items.max(count(value, &at(key))?),
                "maxItems" => n.max_items = min_option(n.max_items, Some(count(value, &at(key))?)),
                "minLength" => n.min_length = n.min_length.max(count(value, &at(key))?),
                "maxLength" => {
                    n.max_length = min_option(n.max_length, Some(count(value, &at(key))?))
                }
                "pattern" => {
                    let p = value
                        .as_str()
                        .ok_or_else(|| invalid(at(key), "expected a string"))?;
                    n.patterns.push((p, s.pointer.clone()));
                }
                "format" => {
                    let f = value
                        .as_str()
                        .ok_or_else(|| invalid(at(key), "expected a string"))?;
                    // A format we do not enforce is an annotation (2020-12's default) unless strict.
                    if formats::format(f).is_some() || self.strict_formats {
                        n.formats.push((f, s.pointer.clone()));
                    }
                }
                "multipleOf" => match value {
                    Value::Number(m) if m.as_f64().is_some_and(|f| f > 0.0) => {
                        n.multiple_of.push((m, s.pointer.clone()))
                    }
                    _ => return Err(invalid(at(key), "expected a number above 0")),
                },
                // Draft-04's boolean form modifies the `minimum`/`maximum` beside it.
                "exclusiveMinimum" | "exclusiveMaximum" if value.is_boolean() => {}
                "minimum" | "maximum" | "exclusiveMinimum" | "exclusiveMaximum" => {
                    let Value::Number(number) = value else {
                        return Err(invalid(at(key), "expected a number"));
                    };
                    let draft4_exclusive = match key.as_str() {
                        "minimum" => map.get("exclusiveMinimum") == Some(&Value::Bool(true)),
                        "maximum" => map.get("exclusiveMaximum") == Some(&Value::Bool(true)),
                        _ => false,
                    };
                    let keyword = match key.as_str() {
                        "minimum" => "minimum",
                        "maximum" => "maximum",
                        "exclusiveMinimum" => "exclusiveMinimum",
                        _ => "exclusiveMaximum",
                    };
                    let bound = Bound {
                        value: number,
                        exclusive: draft4_exclusive || keyword.starts_with("exclusive"),
                        keyword,
                        pointer: s.pointer.clone(),
                    };
                    if keyword.ends_with("inimum") {
                        n.lower.push(bound);
                    } else {
                        n.upper.push(bound);
                    }
                }
                "$ref" => {
                    let reference = value
                        .as_str()
                        .ok_or_else(|| invalid(at(key), "expected a string"))?;
                    let target = self.doc.resolve(reference, &s.resource, &s.pointer)?;
                    if s.chain[s.level_start..].contains(&target.pointer) {
                        return Err(invalid(
                            at(key),
                            format!(
                                "`{reference}` refers to itself without an object or array in between"
                            ),
                        ));
                    }
                    let expanded = s.chain.iter().filter(|p| **p == target.pointer).count();
                    if expanded >= self.options.max_recursion_depth {
                        self.pruned = true;
                        applied.push(Norm {
                            pruned: true,
                            ..Norm::none()
                        });
                        continue;
                    }
                    let mut chain = Vec::clone(&s.chain);
                    chain.push(target.pointer.clone());
                    let sub = SRef {
                        value: target.value,
                        pointer: target.pointer,
                        resource: target.resource,
                        chain: Rc::new(chain),
                        level_start: s.level_start,
                        negated: None,
                    };
                    self.push_normalized(&sub, &mut applied)?;
                }
                "allOf" => {
                    for (i, sub) in schema_array(value, &at(key))?.iter().enumerate() {
                        let sub = s.same_level(sub, push_pointer(&at(key), &i.to_string()));
                        self.push_normalized(&sub, &mut applied)?;
                    }
                }
                "not" => self.push_negation(&s, value, at(key), &mut applied)?,
                "if" => self.push_condition(&s, map, value, &mut applied)?,
                // Read with `if` (ignored without it, see `classify`).
                "then" | "else" => {}
                "contains" => n.contains = Some(contains_of(&s, map, value, at(key))?),
                "anyOf" | "oneOf" => {
                    let branches: Vec<SRef<'a>> = schema_array(value, &at(key))?
                        .iter()
                        .enumerate()
                        .map(|(i, sub)| s.same_level(sub, push_pointer(&at(key), &i.to_string())))
                        .collect();
                    if key == "oneOf" {
                        one_of.push(n.any_of.len());
                    }
                    n.any_of
                        .push(branches.into_iter().map(Branch::Schema).collect());
                }
                // `classify` and this match list the same keywords; refuse rather than ignore if they drift.
                other => return Err(unsupported(other, &s.pointer)),
            }
        }
        for other in applied {
            n = n.merge(other);
        }
        if !one_of.is_empty() {
            self.check_one_of(&n, &one_of, &s.pointer)?;
        }
        Ok(n)
    }
}

/// The subschemas of a tuple keyword (`prefixItems`, or draft-07's array `items`).
fn tuple<'a>(s: &SRef<'a>, value: &'a Value, pointer: &str) -> Result<Vec<Conj<'a>>> {
    Ok(schema_array(value, pointer)?
        .iter()
        .enumerate()
        .map(|(i, sub)| vec![s.child(sub, push_pointer(pointer, &i.to_string()))])
        .collect())
}

/// The value of a `type` keyword.
fn parse_type(value: &Value, pointer: &str) -> Result<TypeSet> {
    let one = |v: &Value| {
        v.as_str()
            .and_then(TypeSet::named)
            .ok_or_else(|| invalid(pointer, format!("unknown type {v}")))
    };
    match value {
        Value::Array(names) => {
            let mut set = TypeSet::EMPTY;
            for name in names {
                set = set.or(one(name)?);
            }
            Ok(set)
        }
        v => one(v),
    }
}
