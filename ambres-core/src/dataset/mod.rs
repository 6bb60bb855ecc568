//! Data: scene annotations, the released AmbRes dataset layout, and the simulated tabletop generator.

mod annotation;

pub use annotation::{SceneAnnotation, SceneObject};
