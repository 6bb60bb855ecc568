//! Schema-guided decoding: JSON Schema → regex → DFA → [`TokenIndex`] → [`Guide`].
//!
//! Synchronous, deterministic and bounded. Compile a constraint once per vocabulary (the index is shared
//! behind `Arc`), then hand every request a cheap [`Guide`] cursor whose `mask()` is a lookup.
//!
//! ```
//! use std::sync::Arc;
//! use ambres_core::decoding::{self, CompileOptions, Constraint, Guide, Sampler, Vocabulary};
//! use ambres_core::model::Sampling;
//!
//! let vocabulary = Arc::new(Vocabulary::byte_level());
//! let constraint = Constraint::Regex(r#"\{"ok":(true|false)\}"#.into());
//! let index = decoding::compile(&constraint, &vocabulary, &CompileOptions::default())?;
//! let mut guide = Guide::new(index);
//! let mut sampler = Sampler::new(Sampling::Greedy);
//! let mut text = Vec::new();
//! while !guide.is_finished() {
//!     let mut logits = vec![0.0f32; vocabulary.len()]; // a model's logits
//!     decoding::apply_mask(&mut logits, guide.mask());
//!     let token = sampler.sample(&logits).expect("a live guide allows some token");
//!     guide.advance(token)?;
//!     text.extend_from_slice(vocabulary.token_bytes(token).unwrap_or_default());
//! }
//! assert_eq!(text, br#"{"ok":false}"#);
//! # Ok::<(), ambres_core::Error>(())
//! ```
//!
//! # Limits
//!
//! Every stage is bounded by a [`CompileOptions`] limit with a documented default; going over one is
//! [`Error::LimitExceeded`] naming it.

mod automaton;
mod cache;
mod deriv;
mod dfa;
mod guide;
mod index;
pub mod json_schema;
mod mask;
mod sampling;
mod states;
mod trie;
pub mod vocabulary;

use serde::{Deserialize, Serialize};

pub use cache::{
    DEFAULT_COMPILE_CACHE_BYTES, clear_compile_cache, compile, compile_cache_bytes,
    set_compile_cache_max_bytes,
};
pub use guide::Guide;
pub use index::{IndexStats, TokenIndex};
pub use mask::{TokenMask, apply_mask};
pub use sampling::Sampler;
pub use vocabulary::Vocabulary;

use crate::error::{Error, Result};
use json_schema::SchemaOptions;

/// What a generated text must match.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Constraint {
    /// A JSON Schema (a draft 2020-12 subset, draft-04 to 07 spellings understood): a vocabulary keyword the
    /// compiler does not enforce is refused, never ignored; unknown keywords are annotations.
    JsonSchema(serde_json::Value),
    /// A regular expression that must match the whole text (regex-automata syntax, anchored both ends).
    Regex(String),
}

/// Whitespace allowed between JSON tokens in schema-generated regexes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Whitespace {
    /// No whitespace at all: `{"a":1}`. The default: a model cannot loop on spaces.
    #[default]
    Compact,
    /// Up to `max` whitespace characters (space, `\n`, `\t`, `\r`) between tokens.
    Bounded {
        /// The most whitespace characters in one run.
        max: u8,
    },
}

/// How constraints are compiled, with the resource limits of every stage.
///
/// | setting | default | bounds |
/// |---|---|---|
/// | `whitespace` | [`Whitespace::Compact`] | whitespace between JSON tokens |
/// | `max_recursion_depth` | 3 | how deep a recursive `$ref` is unrolled |
/// | (other schema settings) | [`SchemaOptions::default`] | see [`CompileOptions::with_schema_options`] |
/// | `max_regex_bytes` | 1 MiB | length of the regex a constraint compiles to |
/// | `max_nfa_bytes` | 64 MiB | the Thompson NFA built from the regex; the regex terms of a derivative DFA (terms over it leave the regex to the NFA) |
/// | `max_determinize_bytes` | 256 MiB | working memory while determinizing |
/// | `max_dfa_bytes` | 256 MiB | the dense DFA; a lazily built DFA's table and state sets (or the terms its derivatives add) |
/// | `max_dfa_states` | 100,000 | live states of the minimal DFA (the dense DFA before it is bounded by `max_dfa_bytes`); of a lazily built DFA, the states built so far |
/// | `max_index_bytes` | 256 MiB | the token index (masks, DFA table, state maps), checked as masks are added |
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct CompileOptions {
    schema: SchemaOptions,
    max_regex_bytes: usize,
    max_nfa_bytes: usize,
    max_determinize_bytes: usize,
    max_dfa_bytes: usize,
    max_dfa_states: usize,
    max_index_bytes: usize,
}

impl Default for CompileOptions {
    fn default() -> Self {
        CompileOptions {
            schema: SchemaOptions::default(),
            max_regex_bytes: 1 << 20,
            max_nfa_bytes: 64 << 20,
            max_determinize_bytes: 256 << 20,
            max_dfa_bytes: 256 << 20,
            max_dfa_states: 100_000,
            max_index_bytes: 256 << 20,
        }
    }
}

macro_rules! option {
    ($(#[$doc:meta])* $field:ident, $setter:ident, $ty:ty) => {
        $(#[$doc])*
        pub fn $field(&self) -> $ty {
            self.$field
        }
        #[doc = concat!("Sets `", stringify!($field), "` (see the table on [`CompileOptions`]).")]
        pub fn $setter(mut self, value: $ty) -> Self {
            self.$field = value;
            self
        }
    };
}

impl CompileOptions {
    /// Whitespace allowed between JSON tokens.
    pub fn whitespace(&self) -> Whitespace {
        self.schema.whitespace
    }

    /// Sets the whitespace allowed between JSON tokens.
    pub fn with_whitespace(mut self, whitespace: Whitespace) -> Self {
        self.schema = self.schema.with_whitespace(whitespace);
        self
    }

    /// How deep a recursive `$ref` is unrolled.
    pub fn max_recursion_depth(&self) -> usize {
        self.schema.max_recursion_depth
    }

    /// Sets how deep a recursive `$ref` is unrolled.
    pub fn with_max_recursion_depth(mut self, depth: usize) -> Self {
        self.schema = self.schema.with_max_recursion_depth(depth);
        self
    }

    /// The JSON Schema compiler's settings.
    pub fn schema_options(&self) -> &SchemaOptions {
        &self.schema
    }

    /// Replaces the JSON Schema compiler's settings (whitespace and recursion depth included). Its own
    /// regex limit and `max_regex_bytes` both apply (the smaller wins).
    pub fn with_schema_options(mut self, schema: SchemaOptions) -> Self {
        self.schema = schema;
        self
    }

    option!(
        /// The longest regex a constraint may compile to, in bytes.
        max_regex_bytes, with_max_regex_bytes, usize
    );
    option!(
        /// The largest Thompson NFA, in bytes.
        max_nfa_bytes, with_max_nfa_bytes, usize
    );
    option!(
        /// The most working memory while determinizing, in bytes.
        max_determinize_bytes, with_max_determinize_bytes, usize
    );
    option!(
        /// The largest dense DFA, in bytes.
        max_dfa_bytes, with_max_dfa_bytes, usize
    );
    option!(
        /// The most live states of the minimal DFA.
        max_dfa_states, with_max_dfa_states, usize
    );
    option!(
        /// The largest token index, in bytes.
        max_index_bytes, with_max_index_bytes, usize
    );

    pub(crate) fn dfa_limits(&self) -> dfa::DfaLimits {
        dfa::DfaLimits {
            nfa_bytes: self.max_nfa_bytes,
            determinize_bytes: self.max_determinize_bytes,
            dfa_bytes: self.max_dfa_bytes,
            dfa_states: self.max_dfa_states,
        }
    }
}

/// The regex a constraint stands for (unanchored text; it must match the whole output).
///
/// A regex is passed through; a JSON Schema goes through [`json_schema`]. Errors: the schema compiler's,
/// and [`Error::LimitExceeded`] (`max_regex_bytes`) for a regex longer than the limit.
pub fn constraint_to_regex(constraint: &Constraint, options: &CompileOptions) -> Result<String> {
    let regex = match constraint {
        Constraint::Regex(pattern) => pattern.clone(),
        Constraint::JsonSchema(schema) => {
            let schema_options = options
                .schema
                .clone()
                .with_max_regex_bytes(options.schema.max_regex_bytes.min(options.max_regex_bytes));
            json_schema::schema_to_regex(schema, &schema_options)?
        }
    };
    if regex.len() > options.max_regex_bytes {
        return Err(Error::LimitExceeded {
            limit: "max_regex_bytes",
            detail: format!(
                "the regex is {} bytes (limit {})",
                regex.len(),
                options.max_regex_bytes
            ),
        });
    }
    Ok(regex)
}
