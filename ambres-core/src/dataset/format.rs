//! The records of the released AmbRes layout: per-image task templates and expanded samples.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// One image and its task templates (`{"id", "obj_list", "ambiguity_map", "tasks"}`).
///
/// A template names objects between braces: `"Put the {block} in the {blue bowl}."`. Each placeholder is
/// an object of `obj_list` or a key of `ambiguity_map`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageRecord {
    /// Image id (the image is `{split}/{id}.png`).
    pub id: String,
    /// The objects in the image, by their unique names.
    pub obj_list: Vec<String>,
    /// Generic name → the objects it could mean (two or more).
    pub ambiguity_map: BTreeMap<String, Vec<String>>,
    /// Task templates with `{placeholder}` objects.
    pub tasks: Vec<String>,
}

/// Why a sample is (or is not) ambiguous; used for the per-kind breakdown of the evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AmbiguityKind {
    /// Every object is named uniquely.
    Clear,
    /// A generic name covers objects that differ in an attribute such as colour ("the block" among a red and
    /// a blue block).
    Colour,
    /// Two objects share colour and class and differ only by position ("the red block" with one on the left
    /// and one on the right).
    Instance,
}

impl AmbiguityKind {
    /// All kinds, in report order.
    pub const ALL: [AmbiguityKind; 3] = [
        AmbiguityKind::Clear,
        AmbiguityKind::Colour,
        AmbiguityKind::Instance,
    ];

    /// The kind's name as written in files (`clear`, `colour`, `instance`).
    pub fn name(self) -> &'static str {
        match self {
            AmbiguityKind::Clear => "clear",
            AmbiguityKind::Colour => "colour",
            AmbiguityKind::Instance => "instance",
        }
    }

    /// The kind of an ambiguous generic name from its members alone, for data that does not record it:
    /// [`AmbiguityKind::Instance`] when every member is the generic name plus a qualifier (`"red block"` →
    /// `"red block on the left"`), else [`AmbiguityKind::Colour`].
    pub fn infer(generic: &str, members: &[String]) -> AmbiguityKind {
        let prefix = format!("{generic} ");
        if !members.is_empty() && members.iter().all(|m| m.starts_with(&prefix)) {
            AmbiguityKind::Instance
        } else {
            AmbiguityKind::Colour
        }
    }
}

/// One expanded image–task pair (`{"id", "obj_list", "task_description", "ambiguity_bool",
/// "task_objects", "task_objects_gt"}`), plus the ambiguity kind this project records.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sample {
    /// The image id.
    pub id: String,
    /// The objects in the image.
    pub obj_list: Vec<String>,
    /// The task as the user says it.
    pub task_description: String,
    /// Whether the task is ambiguous in this image.
    pub ambiguity_bool: bool,
    /// The objects as the task names them (an ambiguous task keeps one generic name).
    pub task_objects: Vec<String>,
    /// The objects the user means, each a member of `obj_list`.
    pub task_objects_gt: Vec<String>,
    /// Why the task is ambiguous or not. Absent in the released data; see [`Sample::kind`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambiguity_kind: Option<AmbiguityKind>,
}

impl Sample {
    /// The recorded kind; for data without one, [`AmbiguityKind::Clear`] when not ambiguous, else the kind
    /// inferred ([`AmbiguityKind::infer`]) from the first generic object and its members in `ambiguity_map`
    /// ([`AmbiguityKind::Colour`] when no map is given or the name is not a key).
    pub fn kind(&self, ambiguity_map: Option<&BTreeMap<String, Vec<String>>>) -> AmbiguityKind {
        if let Some(kind) = self.ambiguity_kind {
            return kind;
        }
        if !self.ambiguity_bool {
            return AmbiguityKind::Clear;
        }
        let map = match ambiguity_map {
            Some(map) => map,
            None => return AmbiguityKind::Colour,
        };
        self.task_objects
            .iter()
            .find_map(|o| map.get(o).map(|members| AmbiguityKind::infer(o, members)))
            .unwrap_or(AmbiguityKind::Colour)
    }

    /// The generic object the task leaves open and the object the user means by it, when ambiguous:
    /// the first position where `task_objects` and `task_objects_gt` differ.
    pub fn intended(&self) -> Option<(&str, &str)> {
        if !self.ambiguity_bool {
            return None;
        }
        self.task_objects
            .iter()
            .zip(&self.task_objects_gt)
            .find(|(said, meant)| said != meant)
            .map(|(said, meant)| (said.as_str(), meant.as_str()))
    }
}

/// The placeholders of a template, in order: `"Put the {a} in the {b}."` → `["a", "b"]`. An unclosed or
/// empty brace is `Err` with a description.
pub fn placeholders(template: &str) -> Result<Vec<&str>, String> {
    let mut out = Vec::new();
    let mut rest = template;
    while let Some(open) = rest.find(['{', '}']) {
        if rest.as_bytes()[open] == b'}' {
            return Err(format!("unmatched `}}` in template {template:?}"));
        }
        let after = &rest[open + 1..];
        let close = after
            .find(['{', '}'])
            .filter(|&i| after.as_bytes()[i] == b'}')
            .ok_or_else(|| format!("unclosed `{{` in template {template:?}"))?;
        let name = &after[..close];
        if name.trim().is_empty() {
            return Err(format!("empty placeholder in template {template:?}"));
        }
        out.push(name);
        rest = &after[close + 1..];
    }
    Ok(out)
}

/// Fills a template's placeholders, in order, with `values` (as many as there are placeholders).
pub(crate) fn fill(template: &str, values: &[&str]) -> String {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    let mut values = values.iter();
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').map_or(rest.len(), |c| open + c);
        out.push_str(values.next().copied().unwrap_or(""));
        rest = &rest[(close + 1).min(rest.len())..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn placeholders_are_read_in_order_and_bad_braces_are_refused() {
        assert_eq!(
            placeholders("Put the {block} in the {blue bowl}.").unwrap(),
            vec!["block", "blue bowl"]
        );
        assert!(placeholders("Grasp it.").unwrap().is_empty());
        assert!(placeholders("Put the {block in the bowl.").is_err());
        assert!(placeholders("Put the block} in.").is_err());
        assert!(placeholders("Put the {} in.").is_err());
        assert!(placeholders("Put the {a{b}} in.").is_err());
        assert_eq!(
            fill(
                "Put the {block} in the {blue bowl}.",
                &["red block", "blue bowl"]
            ),
            "Put the red block in the blue bowl."
        );
    }

    #[test]
    fn samples_read_the_released_format_and_kinds_are_inferred_when_absent() {
        let text = r#"{"id": "12", "obj_list": ["top drawer", "middle drawer", "banana"],
            "task_description": "Put the banana in the drawer.", "ambiguity_bool": true,
            "task_objects": ["banana", "drawer"], "task_objects_gt": ["banana", "middle drawer"]}"#;
        let sample: Sample = serde_json::from_str(text).unwrap();
        assert_eq!(sample.ambiguity_kind, None);
        assert_eq!(sample.intended(), Some(("drawer", "middle drawer")));
        let mut map = BTreeMap::new();
        map.insert(
            "drawer".to_string(),
            vec!["top drawer".to_string(), "middle drawer".to_string()],
        );
        assert_eq!(sample.kind(Some(&map)), AmbiguityKind::Colour);
        map.insert(
            "drawer".to_string(),
            vec![
                "drawer on the left".to_string(),
                "drawer on the right".to_string(),
            ],
        );
        assert_eq!(sample.kind(Some(&map)), AmbiguityKind::Instance);
        // Writing it again keeps the released keys only.
        let back = serde_json::to_string(&sample).unwrap();
        assert!(!back.contains("ambiguity_kind"));
    }
}
