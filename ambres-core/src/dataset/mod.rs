//! Data: scene annotations, the released AmbRes dataset layout, and the simulated tabletop generator.

mod annotation;
pub mod tabletop;

pub use annotation::{SceneAnnotation, SceneObject};
pub use tabletop::{TabletopConfig, TabletopScene};
