//! `$ref` resolution inside one schema document: JSON pointers, `$anchor`s and embedded `$id` resources.
//! Anything outside the document (a remote or unknown URI) is refused.

use std::collections::HashMap;
use std::rc::Rc;

use serde_json::Value;

use super::keywords::{invalid, subschemas, unsupported};
use crate::Result;

/// A schema resource: the root, or a subschema with its own `$id`.
#[derive(Debug)]
pub(super) struct Resource<'a> {
    /// The resource's schema.
    pub value: &'a Value,
    /// Its JSON pointer in the document.
    pub pointer: String,
    /// Its absolute id, when it has one.
    pub base: Option<String>,
}

/// The resolved target of a `$ref`.
pub(super) struct Target<'a> {
    /// The schema referred to.
    pub value: &'a Value,
    /// Its JSON pointer in the document.
    pub pointer: String,
    /// The resource it lives in (for its own relative references).
    pub resource: Rc<Resource<'a>>,
}

/// Every resource and anchor of one schema document.
pub(super) struct Document<'a> {
    root: Rc<Resource<'a>>,
    resources: Vec<Rc<Resource<'a>>>,
    anchors: HashMap<(String, String), (&'a Value, String)>,
}

impl<'a> Document<'a> {
    /// Indexes `root`.
    pub fn new(root: &'a Value) -> Self {
        let base = root
            .get("$id")
            .and_then(Value::as_str)
            .map(|id| join(None, id));
        let root_resource = Rc::new(Resource {
            value: root,
            pointer: String::new(),
            base,
        });
        let mut doc = Document {
            root: Rc::clone(&root_resource),
            resources: vec![Rc::clone(&root_resource)],
            anchors: HashMap::new(),
        };
        doc.walk(root, String::new(), root_resource, 0);
        doc
    }

    /// The root resource.
    pub fn root(&self) -> Rc<Resource<'a>> {
        Rc::clone(&self.root)
    }

    fn walk(
        &mut self,
        value: &'a Value,
        pointer: String,
        resource: Rc<Resource<'a>>,
        depth: usize,
    ) {
        // Deeper than any sane schema: stop indexing (references into it are then unresolvable).
        if depth > 512 {
            return;
        }
        let Some(map) = value.as_object() else {
            return;
        };
        let mut resource = resource;
        if !pointer.is_empty()
            && let Some(id) = map.get("$id").and_then(Value::as_str)
        {
            let base = join(resource.base.as_deref(), id);
            resource = Rc::new(Resource {
                value,
                pointer: pointer.clone(),
                base: Some(base),
            });
            self.resources.push(Rc::clone(&resource));
        }
        for key in ["$anchor", "$dynamicAnchor"] {
            if let Some(name) = map.get(key).and_then(Value::as_str) {
                self.anchors
                    .entry((resource.pointer.clone(), name.to_string()))
                    .or_insert((value, pointer.clone()));
            }
        }
        for (suffix, sub) in subschemas(value) {
            self.walk(
                sub,
                format!("{pointer}{suffix}"),
                Rc::clone(&resource),
                depth + 1,
            );
        }
    }

    /// The innermost resource containing `pointer`.
    pub fn resource_of(&self, pointer: &str) -> Rc<Resource<'a>> {
        let mut best = Rc::clone(&self.root);
        for r in &self.resources {
            let inside = pointer == r.pointer
                || (pointer.starts_with(&r.pointer) && pointer[r.pointer.len()..].starts_with('/'));
            if inside && r.pointer.len() >= best.pointer.len() {
                best = Rc::clone(r);
            }
        }
        best
    }

    /// Resolves `reference`, found in the schema object at `at` inside `current`.
    pub fn resolve(
        &self,
        reference: &str,
        current: &Rc<Resource<'a>>,
        at: &str,
    ) -> Result<Target<'a>> {
        let ref_pointer = format!("{at}/$ref");
        let (uri, fragment) = match reference.split_once('#') {
            Some((uri, fragment)) => (uri, Some(fragment)),
            None => (reference, None),
        };
        let resource = if uri.is_empty() {
            Rc::clone(current)
        } else {
            let absolute = join(current.base.as_deref(), uri);
            match self
                .resources
                .iter()
                .find(|r| r.base.as_deref() == Some(absolute.as_str()))
            {
                Some(r) => Rc::clone(r),
                // Not in this document: a remote reference.
                None => return Err(unsupported("$ref", at)),
            }
        };
        let fragment = percent_decode(fragment.unwrap_or("")).ok_or_else(|| {
            invalid(
                &ref_pointer,
                format!("bad percent-encoding in `{reference}`"),
            )
        })?;
        if fragment.is_empty() {
            return Ok(Target {
                value: resource.value,
                pointer: resource.pointer.clone(),
                resource,
            });
        }
        if fragment.starts_with('/') {
            let value = lookup(resource.value, &fragment)
                .ok_or_else(|| invalid(&ref_pointer, format!("`{reference}` points at nothing")))?;
            let pointer = format!("{}{}", resource.pointer, fragment);
            let resource = self.resource_of(&pointer);
            return Ok(Target {
                value,
                pointer,
                resource,
            });
        }
        match self
            .anchors
            .get(&(resource.pointer.clone(), fragment.clone()))
        {
            Some((value, pointer)) => Ok(Target {
                value,
                pointer: pointer.clone(),
                resource: self.resource_of(pointer),
            }),
            None => Err(invalid(
                &ref_pointer,
                format!("no anchor `{fragment}` for `{reference}`"),
            )),
        }
    }
}

/// Follows the JSON pointer `pointer` (starting with `/`) from `value`.
fn lookup<'a>(value: &'a Value, pointer: &str) -> Option<&'a Value> {
    let mut here = value;
    for raw in pointer.split('/').skip(1) {
        let token = raw.replace("~1", "/").replace("~0", "~");
        here = match here {
            Value::Object(map) => map.get(&token)?,
            Value::Array(items) => {
                if token.starts_with('+') || (token.len() > 1 && token.starts_with('0')) {
                    return None;
                }
                items.get(token.parse::<usize>().ok()?)?
            }
            _ => return None,
        };
    }
    Some(here)
}

/// Decodes `%XX` escapes; `None` for a malformed escape or invalid UTF-8.
fn percent_decode(text: &str) -> Option<String> {
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = text.get(i + 1..i + 3)?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// Resolves the URI reference `id` against `base` (enough of RFC 3986 for ids written in schemas).
fn join(base: Option<&str>, id: &str) -> String {
    let id = id.strip_suffix('#').unwrap_or(id);
    if id.contains(':') {
        return id.to_string();
    }
    let Some(base) = base else {
        return id.to_string();
    };
    let base = base.split('#').next().unwrap_or(base);
    if id.is_empty() {
        return base.to_string();
    }
    if let Some(path) = id.strip_prefix('/') {
        // Keep scheme and authority of the base.
        if let Some(scheme_end) = base.find("://") {
            let after = &base[scheme_end + 3..];
            let authority_end = after.find('/').map_or(base.len(), |i| scheme_end + 3 + i);
            return format!("{}/{}", &base[..authority_end], path);
        }
        return id.to_string();
    }
    match base.rfind('/') {
        Some(slash) => format!("{}{}", &base[..=slash], id),
        None => id.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Error;
    use serde_json::json;

    #[test]
    fn joins_relative_ids() {
        assert_eq!(
            join(Some("http://x.org/a/b.json"), "c.json"),
            "http://x.org/a/c.json"
        );
        assert_eq!(
            join(Some("http://x.org/a/b.json"), "/c.json"),
            "http://x.org/c.json"
        );
        assert_eq!(join(Some("http://x.org/a/b.json"), "urn:z"), "urn:z");
        assert_eq!(join(None, "http://x.org/a#"), "http://x.org/a");
    }

    #[test]
    fn resolves_pointers_anchors_and_embedded_ids() {
        let schema = json!({
            "$id": "http://x.org/root.json",
            "$defs": {
                "a~b": {"type": "integer"},
                "c": {"$anchor": "cee", "type": "string"},
                "d": {"$id": "other.json", "$defs": {"e": {"type": "null"}}}
            }
        });
        let doc = Document::new(&schema);
        let root = doc.root();
        let t = doc.resolve("#/$defs/a~0b", &root, "").unwrap();
        assert_eq!(t.value, &json!({"type": "integer"}));
        let t = doc.resolve("#cee", &root, "").unwrap();
        assert_eq!(t.pointer, "/$defs/c");
        let t = doc.resolve("other.json#/$defs/e", &root, "").unwrap();
        assert_eq!(t.pointer, "/$defs/d/$defs/e");
        assert_eq!(t.resource.pointer, "/$defs/d");
        let t = doc.resolve("#/%24defs/c", &root, "").unwrap();
        assert_eq!(t.pointer, "/$defs/c");
        let t = doc.resolve("http://x.org/root.json", &root, "").unwrap();
        assert_eq!(t.pointer, "");
    }

    #[test]
    fn refuses_remote_and_missing_targets() {
        let schema = json!({"$defs": {}});
        let doc = Document::new(&schema);
        let root = doc.root();
        assert!(matches!(
            doc.resolve("http://example.com/s.json", &root, "/properties/a"),
            Err(Error::UnsupportedSchemaKeyword { keyword, pointer }) if keyword == "$ref" && pointer == "/properties/a"
        ));
        assert!(matches!(
            doc.resolve("#/$defs/missing", &root, ""),
            Err(Error::InvalidSchema { pointer, .. }) if pointer == "/$ref"
        ));
        assert!(matches!(
            doc.resolve("#nope", &root, ""),
            Err(Error::InvalidSchema { .. })
        ));
        assert!(matches!(
            doc.resolve("#/a%zz", &root, ""),
            Err(Error::InvalidSchema { .. })
        ));
    }
}
