//! `oneOf` is compiled as `anyOf` only when no value can satisfy two branches, proved from the schemas (not
//! from the regexes, which may be narrower than the schemas). A proof uses only over-approximations of a
//! branch's values: the types a narrowing left out count (`Norm::over_types`), and a pruned `$ref`
//! allows anything.

use serde_json::Value;

use super::compile::Compiler;
use super::keywords::unsupported;
use super::literal::json_eq;
use super::normalize::{SRef, TypeSet};
use crate::Result;

/// What every value valid for one branch has in common (over-approximated).
struct Summary<'a> {
    types: TypeSet,
    values: Option<Vec<&'a Value>>,
    /// Required properties whose values come from a finite set.
    tags: Vec<(&'a str, Vec<&'a Value>)>,
    /// Required properties.
    required: Vec<&'a str>,
    /// With no extra keys allowed (`additionalProperties: false`): the only keys an object may have.
    closed: Option<Vec<&'a str>>,
}

fn disjoint_values(a: &[&Value], b: &[&Value]) -> bool {
    !a.iter().any(|x| b.iter().any(|y| json_eq(x, y)))
}

fn disjoint(a: &Summary, b: &Summary) -> bool {
    if !a.types.intersects(b.types) {
        return true;
    }
    if let (Some(x), Some(y)) = (&a.values, &b.values)
        && disjoint_values(x, y)
    {
        return true;
    }
    let objects_only =
        |s: &Summary| !s.types.is_empty() && TypeSet::OBJECT.or(s.types) == TypeSet::OBJECT;
    if objects_only(a) && objects_only(b) {
        // A key one branch requires and the other does not allow.
        let excludes = |x: &Summary, y: &Summary| {
            y.closed
                .as_ref()
                .is_some_and(|keys| x.required.iter().any(|r| !keys.contains(r)))
        };
        if excludes(a, b) || excludes(b, a) {
            return true;
        }
        for (name, x) in &a.tags {
            if let Some((_, y)) = b.tags.iter().find(|(n, _)| n == name)
                && disjoint_values(x, y)
            {
                return true;
            }
        }
    }
    false
}

impl<'a> Compiler<'a> {
    fn summarize(&mut self, branch: &SRef<'a>) -> Result<Summary<'a>> {
        let norm = self.normalize(branch)?;
        if norm.pruned {
            return Ok(Summary {
                types: TypeSet::ALL,
                values: None,
                tags: Vec::new(),
                required: Vec::new(),
                closed: None,
            });
        }
        let types = norm.over_types();
        let mut tags = Vec::new();
        if TypeSet::OBJECT.or(types) == TypeSet::OBJECT {
            for name in &norm.required {
                if let Some((_, conj)) = norm.props.iter().find(|(n, _)| n == name) {
                    let prop = self.normalize_conj(conj)?;
                    if let Some(values) = prop.values
                        && !prop.pruned
                    {
                        tags.push((*name, values));
                    }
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
            tags,
            required: norm.required.clone(),
            closed: closed.then(|| norm.props.iter().map(|(n, _)| *n).collect()),
        })
    }

    /// Fails with `UnsupportedSchemaKeyword` `oneOf` unless the branches are pairwise disjoint.
    pub(super) fn check_disjoint(&mut self, branches: &[SRef<'a>], pointer: &str) -> Result<()> {
        let mut summaries = Vec::with_capacity(branches.len());
        for b in branches {
            summaries.push(self.summarize(b)?);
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
