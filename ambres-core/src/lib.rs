//! # ambres-core
//!
//! The core of ambres: notice when a natural-language task is ambiguous in the scene a robot sees, ask a
//! clarifying question, understand the answer, and point at the objects to act on (the AmbResVLM method).
//!
//! This crate holds the roles (grounding, ambiguity classification, resolution, location), the agent
//! dialogue, the model layer, schema-guided decoding, the dataset generator and the evaluation. It has no
//! backend dependencies; backends live in their own crates.
#![deny(missing_docs)]

pub mod dataset;
pub mod decoding;
pub mod error;
pub mod eval;
pub mod knowno;
pub mod model;
pub mod outputs;
pub mod pointing;
pub mod prompts;
pub mod roles;
pub mod scene;
pub mod user;
pub mod vlm_roles;

pub use error::{Error, Result};
