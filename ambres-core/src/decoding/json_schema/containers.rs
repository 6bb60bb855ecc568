//! Objects and arrays.

use super::compile::Compiler;
use super::normalize::Norm;
use super::strings;
use crate::Result;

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
    pub(super) fn compile_object(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
        let ws = self.ws.clone();
        let sep = format!("{ws},{ws}");
        let member = |key: &str, value: &str| format!("{key}{ws}:{ws}{value}");
        // (member regex, required)
        let mut members: Vec<(String, bool)> = Vec::new();
        let mut names: Vec<&str> = Vec::new();
        for (name, conj) in &norm.props {
            names.push(name);
            let required = norm.required.contains(name);
            match self.compile_conj(conj)? {
                Some(value) => members.push((member(&strings::key(name), &value), required)),
                None if required => return Ok(None),
                None => {}
            }
        }
        let mut additional: Option<Option<String>> = None;
        for name in &norm.required {
            if names.contains(name) {
                continue;
            }
            names.push(name);
            if additional.is_none() {
                additional = Some(self.additional_values(norm)?);
            }
            match additional.as_ref().and_then(Option::as_ref) {
                Some(value) => members.push((member(&strings::key(name), value), true)),
                None => return Ok(None),
            }
        }
        let additional = match additional {
            Some(done) => done,
            None => self.additional_values(norm)?,
        };
        let extra = additional.map(|value| member(&strings::key_not_in(&names), &value));

        let any_required = members.iter().any(|(_, r)| *r);
        let mut body = String::new();
        if any_required {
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
            // Alternatives by the first property present.
            let mut alts = Vec::new();
            for (i, (m, _)) in members.iter().enumerate() {
                let mut alt = m.clone();
                for (later, _) in &members[i + 1..] {
                    alt.push_str(&format!("(?:{sep}{later})?"));
                }
                if let Some(e) = &extra {
                    alt.push_str(&format!("(?:{sep}{e})*"));
                }
                alts.push(self.sized(alt)?);
            }
            if let Some(e) = &extra {
                alts.push(format!("{e}(?:{sep}{e})*"));
            }
            if !alts.is_empty() {
                body = format!("(?:{})?", alts.join("|"));
            }
        }
        self.sized(format!(r"\{{{ws}{body}{ws}\}}")).map(Some)
    }

    /// Arrays: `prefixItems`, then `items`, with the element count in `[minItems, maxItems]`.
    pub(super) fn compile_array(&mut self, norm: &Norm<'a>) -> Result<Option<String>> {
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
