//! `oneOf` is compiled as `anyOf` only when no value can satisfy two branches, proved from the schemas (not
//! from the regexes, which may be narrower than the schemas). A proof uses only over-approximations of a
//! branch's values: the types a narrowing left out count (`Norm::over_types`), and a pruned `$ref`
//! allows anything. Each branch is taken together with the rest of the schema object holding the `oneOf`
//! (its `type`, `properties`, `additionalProperties`, …): only values valid for that rest matter.

use serde_json::Value;

use super::compile::Compiler;
use super::keywords::unsupported;
use super::literal::json_eq;
use super::normalize::{Branch, Norm, SRef, TypeSet};
use crate::Result;

/// What every value valid for one branch has in common (over-approximated).
struct Summary<'a> {
    types: TypeSet,
    values: Option<Vec<&'a Value>>,
    /// Values no valid value equals (complements of `enum`/`const`).
    excluded: Vec<&'a Value>,
    /// Required properties whose values come from a finite set, or are kept from a set.
    tags: Vec<Tag<'a>>,
    /// Required properties.
    required: Vec<&'a str>,
    /// Properties no value of which is valid: an object has none of these keys.
    forbidden: Vec<&'a str>,
    /// With no extra keys allowed (`additionalProperties: false`): the only keys an object may have.
    closed: Option<Vec<&'a str>>,
}

/// What a required property's valid values have in common.
struct Tag<'a> {
    name: &'a str,
    values: Option<Vec<&'a Value>>,
    excluded: Vec<&'a Value>,
}

fn disjoint_values(a: &[&Value], b: &[&Value]) -> bool {
    !a.iter().any(|x| b.iter().any(|y| json_eq(x, y)))
}

/// Whether no value is both among `values` (if finite) and outside `excluded`, for `(values, excluded)`
/// of one side and the other.
fn disjoint_sets(
    (a, a_out): (&Option<Vec<&Value>>, &[&Value]),
    (b, b_out): (&Option<Vec<&Value>>, &[&Value]),
) -> bool {
    let inside = |values: &[&Value], out: &[&Value]| {
        values.iter().all(|v| out.iter().any(|x| json_eq(v, x)))
    };
    match (a, b) {
        (Some(x), Some(y)) => disjoint_values(x, y) || inside(x, b_out) || inside(y, a_out),
        (Some(x), None) => inside(x, b_out),
        (None, Some(y)) => inside(y, a_out),
        (None, None) => false,
    }
}

fn disjoint(a: &Summary, b: &Summary) -> bool {
    if !a.types.intersects(b.types) {
        return true;
    }
    if disjoint_sets((&a.values, &a.excluded), (&b.values, &b.excluded)) {
        return true;
    }
    // Only objects can satisfy both: a proof about objects suffices.
    if TypeSet::OBJECT.or(a.types.and(b.types)) == TypeSet::OBJECT {
        // A key one branch requires and the other does not allow.
        let excludes = |x: &Summary, y: &Summary| {
            y.closed
                .as_ref()
                .is_some_and(|keys| x.required.iter().any(|r| !keys.contains(r)))
                || x.required.iter().any(|r| y.forbidden.contains(r))
        };
        if excludes(a, b) || excludes(b, a) {
            return true;
        }
        for x in &a.tags {
            if let Some(y) = b.tags.iter().find(|t| t.name == x.name)
                && disjoint_sets((&x.values, &x.excluded), (&y.values, &y.excluded))
            {
                return true;
            }
        }
    }
    false
}

impl<'a> Compiler<'a> {
    /// What every value valid for `branch` and `context` (the rest of the schema object) has in common.
    fn summarize(&mut self, context: &Norm<'a>, branch: &SRef<'a>) -> Result<Summary<'a>> {
        let norm = context.clone().merge(self.normalize(branch)?);
        if norm.pruned {
            return Ok(Summary {
                types: TypeSet::ALL,
                values: None,
                excluded: Vec::new(),
                tags: Vec::new(),
                required: Vec::new(),
                forbidden: Vec::new(),
                closed: None,
            });
        }
        let types = norm.over_types();
        let mut tags = Vec::new();
        let mut forbidden = Vec::new();
        if types.intersects(TypeSet::OBJECT) {
            for (name, conj) in &norm.props {
                let prop = self.normalize_conj(conj)?;
                if prop.pruned {
                    continue;
                }
                if prop.over_types().is_empty() && prop.any_of.is_empty() {
                    forbidden.push(*name);
                } else if norm.required.contains(name)
                    && (prop.values.is_some() || !prop.excluded.is_empty())
                {
                    tags.push(Tag {
                        name,
                        values: prop.values,
                        excluded: prop.excluded,
                    });
                }
            }
        }
        let closed = match &norm.additional {
            // Keys matching a pattern are allowed whatever `additionalProperties` says.
            _ if norm.pattern_props.is_some() => false,
            None if self.options.forbid_unlisted_properties => true,
            None => false,
            Some(conj) => {
                let extra = self.normalize_conj(conj)?;
                extra.over_types().is_empty() && !extra.pruned
            }
        };
        Ok(Summary {
            types,
            values: norm.values,
            excluded: norm.excluded,
            tags,
            required: norm.required.clone(),
            forbidden,
            closed: closed.then(|| norm.props.iter().map(|(n, _)| *n).collect()),
        })
    }

    /// Fails with `UnsupportedSchemaKeyword` `oneOf` unless the branches of each group `n.any_of[i]`, `i`
    /// in `one_of`, are pairwise disjoint among the values the rest of `n` (the schema object holding
    /// them, without its `anyOf`/`oneOf` groups) allows.
    #[inline(never)]
    pub(super) fn check_one_of(
        &mut self,
        n: &Norm<'a>,
        one_of: &[usize],
        pointer: &str,
    ) -> Result<()> {
        let context = Norm {
            any_of: Vec::new(),
            ..n.clone()
        };
        for &i in one_of {
            let branches: Vec<SRef<'a>> = n.any_of[i]
                .iter()
                .filter_map(|b| match b {
                    Branch::Schema(s) => Some(s.clone()),
                    Branch::Norm(_) => None,
                })
                .collect();
            self.check_disjoint(&context, &branches, pointer)?;
        }
        Ok(())
    }

    /// Fails with `UnsupportedSchemaKeyword` `oneOf` unless the branches are pairwise disjoint.
    fn check_disjoint(
        &mut self,
        context: &Norm<'a>,
        branches: &[SRef<'a>],
        pointer: &str,
    ) -> Result<()> {
        let mut summaries = Vec::with_capacity(branches.len());
        for b in branches {
            summaries.push(self.summarize(context, b)?);
        }
        for (i, a) in summaries.iter().enumerate() {
            for b in &summaries[i + 1..] {
                if !disjoint(a, b) {
                    return Err(unsupported("oneOf", pointer));
                }
            }
        }
        Ok(())
    }
}
