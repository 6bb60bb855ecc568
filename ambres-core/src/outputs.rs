//! Typed model outputs that match the JSON Schemas in `schemas/`.

use serde::{Deserialize, Serialize};

/// The JSON Schema of turns 1 and 3 (`schemas/task_objects.schema.json`).
pub const TASK_OBJECTS_SCHEMA: &str = include_str!("../../schemas/task_objects.schema.json");

/// The JSON Schema of turn 2 (`schemas/ambiguity.schema.json`).
pub const AMBIGUITY_SCHEMA: &str = include_str!("../../schemas/ambiguity.schema.json");

/// Turn 1 and turn 3: the objects the task refers to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskObjects {
    /// Object names, as the model uses them for the scene (e.g. `"red block"`).
    pub task_objects: Vec<String>,
}

/// Turn 2: whether the task is ambiguous, why, and the question to ask.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmbiguityVerdict {
    /// Whether the task is ambiguous in this scene.
    pub task_ambiguous: bool,
    /// Why.
    pub explanation: String,
    /// What to ask the user (meaningful when ambiguous).
    pub clarifying_question: String,
}
