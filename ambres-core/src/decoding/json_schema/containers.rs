//! Objects and arrays.

use super::ANY_KEY_ORDER_MAX_MEMBERS;
use super::compile::Compiler;
use super::keywords::unsupported;
use super::literal;
use super::normalize::{Conj, Norm, TypeSet};
use super::pattern;
use super::strings;

/// Most sequences of distinct elements (counting every prefix, the empty one too) a `uniqueItems` array's
/// regex may list: 1,957 for a domain of 6 without `maxItems`, 13,700 for 7 (refused); 8 values with
/// `maxItems: 3`: 401.
const MAX_UNIQUE_SEQUENCES: u64 = 2000;

/// Most distinct elements a `uniqueItems` array may draw from (one bit each in the regex builder).
const MAX_UNIQUE_DOMAIN: usize = 32;

/// The largest `minContains` compiled (its regex holds that many copies of the element).
const MAX_MIN_CONTAINS: u64 = 8;

/// The most links in the chain of an object's optional members (see [`Compiler::optional_members`]): each
/// link nests one group deeper. More members than this are linked in blocks.
const MAX_OPTIONAL_LINKS: usize = 8;
use crate::{Error, Result};

impl<'a> Compiler<'a> {
    /// The regex for extra keys' values: `None` when extra keys are not allowed.
    fn additional_values(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
        match &norm.additional {
            None if self.options.forbid_unlisted_properties => Ok(None),
            None => Ok(Some(self.any_value(self.options.any_value_depth))),
            Some(conj) => self.compile_conj(conj),
        }
    }

    /// Objects: listed properties in order (optional ones may be absent), required ones not listed after
    /// them, then any extra keys.
    ///
    /// `patternProperties` (a documented narrowing): a listed or required name that matches a key pattern
    /// must also satisfy that pattern's schema (a name that is not plain ASCII, where ECMA-262 and Unicode
    /// readings of a pattern may differ, is taken to match every pattern); an extra key's value must
    /// satisfy every pattern's schema and `additionalProperties`, or, for a key matching one of the
    /// patterns that no listed name can match, every pattern's schema alone.
    pub(super) fn compile_object(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
        if let Some(at) = norm
            .pattern_props
            .as_ref()
            .and_then(|p| p.conflict.as_ref())
        {
            return Err(unsupported("patternProperties", at));
        }
        let Some((members, extra)) = self.object_members(norm)? else {
            return Ok(None);
        };
        let ws = self.ws.clone();
        let sep = format!("{ws},{ws}");

        let lo = norm.min_properties;
        let hi = norm.max_properties;
        let required_count = members.iter().filter(|(_, r)| *r).count() as u64;
        let most = (extra.is_none()).then_some(members.len() as u64);
        if hi.is_some_and(|h| h < required_count) || most.is_some_and(|m| m < lo) {
            return Ok(None);
        }
        let counts_bind = lo > required_count || hi.is_some_and(|h| most.is_none_or(|m| m > h));
        let any_required = required_count > 0;
        let mut body = String::new();
        if counts_bind {
            match self.counted_members(&members, extra.as_deref(), lo, hi)? {
                Some(counted) => body = counted,
                // Objects with more extra keys would do; we cannot count them.
                None if extra.is_some() && lo > required_count && hi.is_none_or(|h| h >= lo) => {
                    return Err(unsupported("minProperties", &norm.min_properties_at));
                }
                None => return Ok(None),
            }
        } else if members.len() >= 2 && members.len() <= self.options.any_key_order {
            body = self.any_order(&members, extra.as_deref())?;
        } else if any_required {
            let first = members.iter().position(|(_, r)| *r).unwrap_or(0);
            for (i, (m, required)) in members.iter().enumerate() {
                if i < first {
                    body.push_str(&format!("(?:{m}{sep})?"));
                } else if i == first {
                    body.push_str(m);
                } else if *required {
                    body.push_str(&format!("{sep}{m}"));
                } else {
                    body.push_str(&format!("(?:{sep}{m})?"));
                }
            }
            if let Some(e) = &extra {
                body.push_str(&format!("(?:{sep}{e})*"));
            }
        } else {
            body = self.optional_members(&members, extra.as_deref())?;
        }
        self.sized(format!(r"\{{{ws}{body}{ws}\}}")).map(Some)
    }

    /// The member regexes of an object (each with whether it is required) and the regex of one extra
    /// member; `None` when a required member has no valid value. Out of line: [`Compiler::compile_object`]
    /// recurses once per nesting level, so its frame stays small.
    #[inline(never)]
    #[allow(clippy::type_complexity)]
    fn object_members(
        &mut self,
        norm: &Norm<'a>,
    ) -> Result<Option<(Vec<(String, bool)>, Option<String>)>> {
        let keys = self.key_patterns(norm)?;
        let ws = self.ws.clone();
        let member = |key: &str, value: &str| format!("{key}{ws}:{ws}{value}");
        // (member regex, required)
        let mut members: Vec<(String, bool)> = Vec::new();
        let mut names: Vec<&str> = Vec::new();
        // Per key pattern: whether some name may match it (then its keys could repeat that name).
        let mut named = vec![false; keys.regexes.len()];
        for (name, conj) in &norm.props {
            names.push(name);
            let required = norm.required.contains(name);
            let conj = keys.extend_for(name, conj.clone(), &mut named);
            match self.compile_conj(&conj)? {
                Some(value) => members.push((member(&strings::key(name), &value), required)),
                None if required => return Ok(None),
                None => {}
            }
        }
        for name in &norm.required {
            if names.contains(name) {
                continue;
            }
            names.push(name);
            match self.unlisted_required(norm, &keys, name, &mut named)? {
                Some(value) => members.push((member(&strings::key(name), &value), true)),
                None => return Ok(None),
            }
        }
        let extra = self.extra_members(norm, &keys, &names, &named)?;
        Ok(Some((members, extra)))
    }

    /// The value regex of a required key not listed in `properties` (`None`: no value fits): the schemas
    /// of the patterns it may match, else `additionalProperties`. Out of line: [`Compiler::compile_object`]
    /// recurses once per nesting level, so its frame stays small.
    #[inline(never)]
    fn unlisted_required(
        &mut self,
        norm: &Norm<'a>,
        keys: &KeyPatterns<'a>,
        name: &str,
        named: &mut [bool],
    ) -> Result<Option<String>> {
        if keys.is_empty() {
            return self.additional_values(norm);
        }
        // A key matching a pattern is not an additional property.
        if keys.matching(name).next().is_some() {
            let conj = keys.extend_for(name, Vec::new(), named);
            return self.compile_conj(&conj);
        }
        match &norm.additional {
            None if self.options.forbid_unlisted_properties => Ok(None),
            additional => self.compile_conj(&additional.clone().unwrap_or_default()),
        }
    }

    /// The regex of one extra member (`None`: no extra keys): a key that is none of `names` with a value of
    /// `additionalProperties` and every pattern's schema, or a key matching a pattern no name may match
    /// (`named`) with a value of every pattern's schema.
    #[inline(never)]
    fn extra_members(
        &mut self,
        norm: &Norm<'a>,
        keys: &KeyPatterns<'a>,
        names: &[&str],
        named: &[bool],
    ) -> Result<Option<String>> {
        let ws = self.ws.clone();
        let member = |key: &str, value: &str| format!("{key}{ws}:{ws}{value}");
        if keys.is_empty() {
            return Ok(self
                .additional_values(norm)?
                .map(|value| member(&strings::key_not_in(names), &value)));
        }
        let mut alts = Vec::new();
        let every: Conj<'a> = keys.schemas.clone();
        let unlisted = match &norm.additional {
            None if self.options.forbid_unlisted_properties => None,
            None => self.compile_conj(&every)?,
            Some(additional) => {
                let mut conj = every.clone();
                conj.extend(additional.iter().cloned());
                self.compile_conj(&conj)?
            }
        };
        if let Some(value) = unlisted {
            alts.push(member(&strings::key_not_in(names), &value));
        }
        if let Some(value) = self.compile_conj(&every)? {
            for ((key, _), _) in keys.regexes.iter().zip(named).filter(|(_, n)| !**n) {
                alts.push(member(key, &value));
            }
        }
        Ok(match alts.len() {
            0 => None,
            1 => alts.pop(),
            _ => Some(self.sized(format!("(?:{})", alts.join("|")))?),
        })
    }

    /// Arrays whose elements satisfy `items` with at least `minContains` of them also satisfying
    /// `contains`: `[(I,)* C (,(I,)* C){k-1} (,I)*]` for items `I`, `C` = items and contains, exact.
    /// Refused: `maxContains`, `minContains` over [`MAX_MIN_CONTAINS`], two `contains` merged, and
    /// `contains` beside `prefixItems`, `uniqueItems`, `maxItems` or a `minItems` above `minContains`
    /// (counting both at once is not done). Out of line: see [`Compiler::object_members`].
    #[inline(never)]
    fn compile_contains(
        &mut self,
        norm: &Norm<'a>,
        contains: &super::normalize::Contains<'a>,
    ) -> Result<Option<String>> {
        if contains.min == 0 && contains.max.is_none() {
            // `contains` with `minContains: 0` holds for every array.
            let mut rest = norm.clone();
            rest.contains = None;
            return self.compile_array(&rest);
        }
        let at = &contains.at;
        if contains.max.is_some() {
            return Err(unsupported("maxContains", at));
        }
        if contains.min > MAX_MIN_CONTAINS {
            return Err(unsupported("minContains", at));
        }
        if contains.conflict
            || !norm.prefix.is_empty()
            || norm.unique_items.is_some()
            || norm.max_items.is_some()
            || norm.min_items > contains.min
        {
            return Err(unsupported("contains", at));
        }
        let items = norm.items.clone().unwrap_or_default();
        let mut both = items.clone();
        both.push(contains.schema.clone());
        let (Some(item), Some(hit)) = (self.compile_conj(&items)?, self.compile_conj(&both)?)
        else {
            // No element satisfies `contains`: no array does.
            return Ok(None);
        };
        let ws = self.ws.clone();
        let sep = format!("{ws},{ws}");
        let skip = format!("(?:{item}{sep})*");
        let mut body = format!("{skip}{hit}");
        for _ in 1..contains.min {
            body.push_str(&format!("{sep}{skip}{hit}"));
            body = self.sized(body)?;
        }
        self.sized(format!(r"\[{ws}{body}(?:{sep}{item})*{ws}\]"))
            .map(Some)
    }

    /// The members of an object in any order (each at most once, the required ones all present), then any
    /// number of `extra` members: one alternative per member that comes first, then recursively over the
    /// members left (memoised per set; the text still lists every order, about `n!·n` member copies). More
    /// than [`ANY_KEY_ORDER_MAX_MEMBERS`] members: [`Error::LimitExceeded`] `any_key_order`.
    /// Out of line: see [`Compiler::object_members`].
    #[inline(never)]
    fn any_order(&self, members: &[(String, bool)], extra: Option<&str>) -> Result<String> {
        let ws = &self.ws;
        let sep = format!("{ws},{ws}");
        let tail = extra.map_or(String::new(), |e| format!("(?:{sep}{e})*"));
        // `from[mask]`: one member of `mask` first, then the rest of `mask` (all of its required ones).
        // Capped: the text grows as `n!·n`, `from` as `2^n` (and `1 << 64` overflows).
        let full = u32::try_from(members.len())
            .ok()
            .filter(|&n| n as usize <= ANY_KEY_ORDER_MAX_MEMBERS)
            .and_then(|n| 1usize.checked_shl(n))
            .map(|subsets| subsets - 1)
            .ok_or_else(|| Error::LimitExceeded {
                limit: "any_key_order",
                detail: format!(
                    "an object with {} members and SchemaOptions::with_any_key_order({}): any key \
                     order is supported for at most {ANY_KEY_ORDER_MAX_MEMBERS} members",
                    members.len(),
                    self.options.any_key_order
                ),
            })?;
        let required = members
            .iter()
            .enumerate()
            .filter(|(_, (_, r))| *r)
            .fold(0usize, |mask, (i, _)| mask | 1 << i);
        let mut from: Vec<String> = vec![String::new(); full + 1];
        for mask in 1..=full {
            let mut alts = Vec::new();
            for (i, (m, _)) in members.iter().enumerate() {
                if mask & 1 << i == 0 {
                    continue;
                }
                let left = mask & !(1 << i);
                let rest = if left == 0 {
                    tail.clone()
                } else if left & required != 0 {
                    format!("{sep}{}", from[left])
                } else {
                    format!("(?:{sep}{}|{tail})", from[left])
                };
                alts.push(format!("{m}{rest}"));
            }
            from[mask] = self.sized(format!("(?:{})", alts.join("|")))?;
        }
        let all = std::mem::take(&mut from[full]);
        Ok(match (required != 0, extra) {
            (true, _) => all,
            (false, Some(e)) => format!("(?:{all}|{e}{tail})?"),
            (false, None) => format!("(?:{all})?"),
        })
    }

    /// The body of an object none of whose `members` is required: any of them in order, then any number
    /// of `extra` members, or nothing.
    ///
    /// Written so that the text stays linear in the members: with `Q(i)` a non-empty ordered choice from
    /// members `i…`, `Q(i) = (?:(?:m_i,)?Q(i+1)|m_i)` holds each member twice (listing the alternatives by
    /// the first member present held member `i` `i` times and the extra member once per alternative). The
    /// chain nests one group a link, so members are linked in at most [`MAX_OPTIONAL_LINKS`] blocks, each
    /// block one alternative per first member present. Then `(?:(?:Q(0)|e)(?:,e)*)?`: the same language
    /// as `Q(0)(?:,e)*|e(?:,e)*|ε`, with `e` written twice.
    fn optional_members(&self, members: &[(String, bool)], extra: Option<&str>) -> Result<String> {
        let ws = &self.ws;
        let sep = format!("{ws},{ws}");
        let block = members.len().div_ceil(MAX_OPTIONAL_LINKS).max(1);
        // Each block: a non-empty ordered choice of its members, by the first one present.
        let mut blocks: Vec<String> = Vec::new();
        for chunk in members.chunks(block) {
            let mut alts = Vec::with_capacity(chunk.len());
            for (i, (m, _)) in chunk.iter().enumerate() {
                let mut alt = m.clone();
                for (later, _) in &chunk[i + 1..] {
                    alt.push_str(&format!("(?:{sep}{later})?"));
                }
                alts.push(alt);
            }
            blocks.push(match alts.len() {
                1 => alts.pop().unwrap_or_default(),
                _ => self.sized(format!("(?:{})", alts.join("|")))?,
            });
        }
        // Linked: `(?:(?:B0,)?(?:(?:B1,)?…Bk|B1)|B0)`, written front to back in one string (nesting
        // each link around the text of the rest would copy the rest once per link).
        let chain = match blocks.split_last() {
            None => None,
            Some((last, front)) => {
                let bytes = blocks.iter().map(|b| 2 * b.len() + sep.len() + 10).sum();
                let mut chain = String::with_capacity(bytes);
                for b in front {
                    chain.extend(["(?:(?:", b, &sep, ")?"]);
                }
                chain.push_str(last);
                for b in front.iter().rev() {
                    chain.extend(["|", b, ")"]);
                }
                Some(self.sized(chain)?)
            }
        };
        let first = match (chain, extra) {
            (None, None) => return Ok(String::new()),
            (Some(chain), None) => return Ok(format!("(?:{chain})?")),
            (None, Some(e)) => e.to_string(),
            (Some(chain), Some(e)) => format!("(?:{chain}|{e})"),
        };
        let e = extra.unwrap_or_default();
        self.sized(format!("(?:{first}(?:{sep}{e})*)?"))
    }

    /// The key patterns of `patternProperties`, translated.
    fn key_patterns(&mut self, norm: &Norm<'a>) -> Result<KeyPatterns<'a>> {
        let mut keys = KeyPatterns {
            regexes: Vec::new(),
            schemas: Vec::new(),
        };
        let Some(props) = norm.pattern_props.as_deref() else {
            return Ok(keys);
        };
        for (source, schema) in &props.list {
            // Translated and checked once per pattern text (errors, which name a pointer, are not kept).
            let known = match self.key_patterns.get(*source) {
                Some(known) => known.clone(),
                None => {
                    let translated =
                        pattern::translate(source, &props.at).map_err(|e| match e {
                            crate::Error::UnsupportedSchemaKeyword { .. } => {
                                unsupported("patternProperties", &schema.pointer)
                            }
                            other => other,
                        })?;
                    let known = match translated.content {
                        Some(content) => {
                            let key = format!("\"{content}\"");
                            let checker = regex_automata::meta::Regex::new(&format!("^(?:{key})$"))
                                .map_err(|e| crate::Error::InvalidRegex {
                                    reason: e.to_string(),
                                })?;
                            Some((key, checker))
                        }
                        None => None,
                    };
                    self.key_patterns.insert(source.to_string(), known.clone());
                    known
                }
            };
            // A pattern no string matches has no keys, so its schema binds nothing.
            let Some((key, checker)) = known else {
                continue;
            };
            keys.schemas.push(schema.clone());
            keys.regexes.push((key, checker));
        }
        Ok(keys)
    }

    /// The members of an object in order (`members`: a member regex and whether it is required; then any
    /// number of `extra` members), with between `lo` and `hi` members in all (`minProperties`,
    /// `maxProperties`): one alternative per way of counting, exact but for extra members, of which only
    /// one counts towards `lo`. Built from the last member back, one
    /// regex per count so far (counts at `lo` and over are one when there is no upper bound); `None` when no
    /// count fits.
    ///
    /// Cost: regex text of about `members^min(lo, hi)` member copies, bounded by `max_regex_bytes`.
    fn counted_members(
        &self,
        members: &[(String, bool)],
        extra: Option<&str>,
        lo: u64,
        hi: Option<u64>,
    ) -> Result<Option<String>> {
        let ws = &self.ws;
        let sep = format!("{ws},{ws}");
        let cap = hi.unwrap_or(lo.max(1));
        // Without extra members, counts past the members there are cannot occur: a smaller table.
        let cap = match extra {
            None => cap.min((members.len() as u64).max(1)),
            Some(_) => cap,
        };
        // The extra members after `c` listed ones. Two extra keys may repeat each other (see the module's
        // approximations), so towards the minimum they count as one at most, towards the maximum each.
        let tail = |c: u64| -> Option<String> {
            let need = lo.saturating_sub(c);
            let most = hi.map(|h| h - c);
            match extra {
                _ if most == Some(0) => (need == 0).then(String::new),
                None => (need == 0).then(String::new),
                Some(_) if need > 1 => None,
                Some(e) if c > 0 => Some(strings::repeat(&format!("(?:{sep}{e})"), need, most)),
                Some(e) => {
                    let more = strings::repeat(
                        &format!("(?:{sep}{e})"),
                        need.saturating_sub(1),
                        most.map(|m| m - 1),
                    );
                    Some(if need == 0 {
                        format!("(?:{e}{more})?")
                    } else {
                        format!("{e}{more}")
                    })
                }
            }
        };
        // Before member `i`, at most `i` members are present: counts `0..=min(i, cap)`.
        let reach = |i: usize| (i as u64).min(cap);
        let mut next: Vec<Option<String>> = (0..=reach(members.len())).map(tail).collect();
        for (i, (m, required)) in members.iter().enumerate().rev() {
            let mut here: Vec<Option<String>> = Vec::with_capacity(next.len());
            for c in 0..=reach(i) {
                let lead = if c > 0 { sep.as_str() } else { "" };
                let regex = if c == cap && hi.is_none() {
                    // Past the minimum with no maximum: each member present or not, the same remainder.
                    next[c as usize].as_ref().map(|rest| {
                        if *required {
                            format!("{lead}{m}{rest}")
                        } else {
                            format!("(?:{lead}{m})?{rest}")
                        }
                    })
                } else {
                    let present = if hi.is_none_or(|h| c < h) {
                        next[(c + 1).min(cap) as usize]
                            .as_ref()
                            .map(|rest| format!("{lead}{m}{rest}"))
                    } else {
                        None
                    };
                    let absent = if *required {
                        None
                    } else {
                        next[c as usize].clone()
                    };
                    match (present, absent) {
                        (Some(p), Some(a)) => Some(format!("(?:{p}|{a})")),
                        (p, a) => p.or(a),
                    }
                };
                here.push(regex.map(|r| self.sized(r)).transpose()?);
            }
            next = here;
        }
        Ok(next.swap_remove(0))
    }

    /// `uniqueItems` over a small finite element domain: every sequence of distinct elements with a length
    /// in `[minItems, maxItems]`, as a trie (one branch per element not used yet). The domain is the
    /// `enum`/`const` values of `items` (or `boolean`/`null` alone), each written as its literal; at most
    /// [`MAX_UNIQUE_DOMAIN`] of them, and at most [`MAX_UNIQUE_SEQUENCES`] sequences up to `maxItems`.
    /// Anything else is refused with `uniqueItems`.
    fn compile_unique(&mut self, norm: &Norm<'a>, pointer: &str) -> Result<Option<String>> {
        let refuse = || unsupported("uniqueItems", pointer);
        if !norm.prefix.is_empty() {
            return Err(refuse());
        }
        let conj = norm.items.clone().unwrap_or_default();
        let items = self.normalize_conj(&conj)?;
        let candidates: Vec<serde_json::Value> = match &items.values {
            Some(values) => values.iter().map(|v| (*v).clone()).collect(),
            None => {
                let types = items.effective_types();
                if types.is_empty()
                    || TypeSet::BOOLEAN.or(TypeSet::NULL).or(types)
                        != TypeSet::BOOLEAN.or(TypeSet::NULL)
                {
                    return Err(refuse());
                }
                let mut out = Vec::new();
                if types.intersects(TypeSet::BOOLEAN) {
                    out.extend([
                        serde_json::Value::Bool(false),
                        serde_json::Value::Bool(true),
                    ]);
                }
                if types.intersects(TypeSet::NULL) {
                    out.push(serde_json::Value::Null);
                }
                out
            }
        };
        // The elements the item schema allows, one literal each (distinct literals: distinct values).
        let Some(element) = self.compile_conj(&conj)? else {
            let ws = &self.ws;
            return Ok((norm.min_items == 0).then(|| format!(r"\[{ws}\]")));
        };
        let checker =
            regex_automata::meta::Regex::new(&format!("^(?:{element})$")).map_err(|e| {
                crate::Error::InvalidRegex {
                    reason: e.to_string(),
                }
            })?;
        let mut seen = std::collections::HashSet::new();
        let mut domain: Vec<String> = Vec::new();
        for value in &candidates {
            if seen.insert(literal::canonical_key(value))
                && checker.is_match(&literal::compact(value))
            {
                domain.push(literal::regex(value, &self.ws));
            }
        }
        if domain.len() > MAX_UNIQUE_DOMAIN {
            return Err(refuse());
        }
        let d = domain.len() as u64;
        let min = norm.min_items;
        let max = norm.max_items.map_or(d, |m| m.min(d));
        if min > max {
            return Ok(None);
        }
        // The sequences of each length k ≤ max: d·(d-1)·…·(d-k+1).
        let (mut sequences, mut of_length) = (0u64, 1u64);
        for k in 0..=max {
            sequences = sequences.saturating_add(of_length);
            of_length = of_length.saturating_mul(d - k);
        }
        if sequences > MAX_UNIQUE_SEQUENCES {
            return Err(refuse());
        }
        let ws = self.ws.clone();
        let sep = format!("{ws},{ws}");
        // The continuations once the elements in `used` are written.
        fn rest(domain: &[String], used: u32, min: u64, max: u64, sep: &str) -> Option<String> {
            let count = u64::from(used.count_ones());
            let mut alts = Vec::new();
            if count < max {
                for (i, e) in domain.iter().enumerate() {
                    if used & (1 << i) == 0
                        && let Some(more) = rest(domain, used | (1 << i), min, max, sep)
                    {
                        let lead = if count > 0 { sep } else { "" };
                        alts.push(format!("{lead}{e}{more}"));
                    }
                }
            }
            let end = count >= min;
            match (alts.len(), end) {
                (0, true) => Some(String::new()),
                (0, false) => None,
                (_, end) => Some(format!(
                    "(?:{}){}",
                    alts.join("|"),
                    if end { "?" } else { "" }
                )),
            }
        }
        match rest(&domain, 0, min, max, &sep) {
            Some(body) => self.sized(format!(r"\[{ws}{body}{ws}\]")).map(Some),
            None => Ok(None),
        }
    }

    /// Arrays: `prefixItems`, then `items`, with the element count in `[minItems, maxItems]`.
    pub(super) fn compile_array(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
        if let Some(contains) = norm.contains.as_deref() {
            return self.compile_contains(norm, contains);
        }
        if let Some(pointer) = &norm.unique_items
            && norm.max_items.is_none_or(|m| m > 1)
        {
            return self.compile_unique(norm, pointer);
        }
        let ws = self.ws.clone();
        let sep = format!("{ws},{ws}");
        let min = norm.min_items;
        let mut max = norm.max_items;
        let mut prefix = Vec::new();
        let mut cut = false;
        for conj in &norm.prefix {
            if max.is_some_and(|m| m <= prefix.len() as u64) {
                cut = true;
                break;
            }
            match self.compile_conj(conj)? {
                Some(re) => prefix.push(re),
                None => {
                    cut = true;
                    break;
                }
            }
        }
        let k = prefix.len() as u64;
        let rest = if cut || max == Some(k) {
            None
        } else {
            match &norm.items {
                None => Some(self.any_value(self.options.any_value_depth)),
                Some(conj) => self.compile_conj(conj)?,
            }
        };
        if rest.is_none() {
            max = Some(max.map_or(k, |m| m.min(k)));
        }
        if max.is_some_and(|m| m < min) {
            return Ok(None);
        }
        let lo = min.saturating_sub(k);
        let hi = max.map(|m| m - k);
        let mut acc = match &rest {
            None => String::new(),
            Some(r) if k > 0 => strings::repeat(&format!("(?:{sep}{r})"), lo, hi),
            Some(r) if lo >= 1 => format!(
                "{r}{}",
                strings::repeat(&format!("(?:{sep}{r})"), lo - 1, hi.map(|h| h - 1))
            ),
            Some(r) => match hi {
                Some(1) => format!("(?:{r})?"),
                _ => format!(
                    "(?:{r}{})?",
                    strings::repeat(&format!("(?:{sep}{r})"), 0, hi.map(|h| h - 1))
                ),
            },
        };
        for (i, p) in prefix.iter().enumerate().rev() {
            let lead = if i > 0 { sep.as_str() } else { "" };
            let element = format!("{lead}{p}{acc}");
            acc = if i as u64 >= min {
                format!("(?:{element})?")
            } else {
                element
            };
            acc = self.sized(acc)?;
        }
        self.sized(format!(r"\[{ws}{acc}{ws}\]")).map(Some)
    }
}

/// The translated key patterns of one object's `patternProperties`.
struct KeyPatterns<'a> {
    /// Per pattern: the regex of the quoted keys it matches (a narrowing where ECMA-262 and Unicode
    /// readings differ: exact on plain ASCII), and a checker of that regex.
    regexes: Vec<(String, regex_automata::meta::Regex)>,
    /// Per pattern: its value schema.
    schemas: Vec<super::normalize::SRef<'a>>,
}

impl<'a> KeyPatterns<'a> {
    fn is_empty(&self) -> bool {
        self.regexes.is_empty()
    }

    /// The patterns `name` may match: those whose translation matches it, or all of them for a name that
    /// is not plain printable ASCII (there the translation may leave out matches).
    fn matching(&self, name: &str) -> impl Iterator<Item = usize> + '_ {
        let decided = name.bytes().all(|b| (0x20..0x7f).contains(&b));
        let quoted = serde_json::Value::String(name.to_string()).to_string();
        self.regexes
            .iter()
            .enumerate()
            .filter(move |(_, (_, checker))| !decided || checker.is_match(&quoted))
            .map(|(i, _)| i)
    }

    /// `conj` with the schemas of the patterns `name` may match, marking those patterns in `named`.
    fn extend_for(&self, name: &str, mut conj: Conj<'a>, named: &mut [bool]) -> Conj<'a> {
        for i in self.matching(name) {
            named[i] = true;
            conj.push(self.schemas[i].clone());
        }
        conj
    }
}
