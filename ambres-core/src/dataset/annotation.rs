//! The annotation of one scene: its objects (names, classes, pixel positions) and its ambiguity map.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::scene::Point;

/// One object in an annotated scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneObject {
    /// The object's unique name in the scene, as tasks and answers use it (e.g. `"red block"`,
    /// `"red block on the left"`).
    pub name: String,
    /// The generic class (e.g. `"block"`, `"bowl"`).
    pub class: String,
    /// The colour name, when the object has one (e.g. `"red"`).
    pub color: Option<String>,
    /// The object's centre in pixels of the scene image.
    pub center: Point,
    /// The value of this object's pixels in the instance-mask image (1-based; 0 is background), when the
    /// scene has one.
    pub instance_id: Option<u16>,
}

/// What is known about one scene: image size, objects, and which generic names are ambiguous.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneAnnotation {
    /// Scene (image) id.
    pub id: String,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// The objects.
    pub objects: Vec<SceneObject>,
    /// Generic name → the specific objects it could mean (e.g. `"block"` → `["red block", "blue block"]`).
    /// Only names that match two or more objects are keys.
    pub ambiguity_map: BTreeMap<String, Vec<String>>,
}

impl SceneAnnotation {
    /// The object called `name`, if any.
    pub fn object(&self, name: &str) -> Option<&SceneObject> {
        self.objects.iter().find(|o| o.name == name)
    }

    /// The object names, in annotation order (the dataset's `obj_list`).
    pub fn object_names(&self) -> Vec<String> {
        self.objects.iter().map(|o| o.name.clone()).collect()
    }
}
