//! Schema-guided decoding: JSON Schema → regex → DFA → [`TokenIndex`] → [`Guide`].
//!
//! Synchronous, deterministic and bounded. Compile a constraint once per vocabulary (the index is shared
//! behind `Arc`), then hand every request a cheap [`Guide`] cursor whose `mask()` is a lookup.

pub mod json_schema;
pub mod vocabulary;

use serde::{Deserialize, Serialize};

pub use vocabulary::Vocabulary;

/// What a generated text must match.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Constraint {
    /// A JSON Schema (draft 2020-12 subset; unsupported keywords are refused, never ignored).
    JsonSchema(serde_json::Value),
    /// A regular expression that must match the whole text (regex-automata syntax, anchored both ends).
    Regex(String),
}

/// Whitespace allowed between JSON tokens in schema-generated regexes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Whitespace {
    /// No whitespace at all: `{"a":1}`. The default: a model cannot loop on spaces.
    Compact,
    /// Up to `max` whitespace characters (space, `\n`, `\t`, `\r`) between tokens.
    Bounded {
        /// The most whitespace characters in one run.
        max: u8,
    },
}

impl Default for Whitespace {
    fn default() -> Self {
        Whitespace::Compact
    }
}
