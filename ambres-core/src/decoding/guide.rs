//! The per-request cursor over a [`TokenIndex`].

use std::sync::Arc;

use super::TokenIndex;
use super::index::{Allowed, Cursor};
use super::mask::TokenMask;
use crate::error::{Error, Result};

/// Where one generation stands in a constraint: the allowed next tokens and how to move on.
///
/// Cheap to create (two `Arc` clones and a few words); `mask()` is a field read, `advance` walks the
/// token's bytes through the DFA (a table lookup per byte) and looks the next state's mask up (one trie
/// walk the first time any guide of the index reaches that state). EOS ids are allowed exactly in
/// accepting states.
#[derive(Clone, Debug)]
pub struct Guide {
    index: Arc<TokenIndex>,
    cursor: Cursor,
    allowed: Allowed,
    ended: bool,
}

impl Guide {
    /// A guide at the start of `index`.
    pub fn new(index: Arc<TokenIndex>) -> Self {
        let cursor = index.start();
        // The build computed the start state's mask.
        let allowed = index.allowed(cursor).unwrap_or_else(|_| index.empty());
        Guide {
            index,
            cursor,
            allowed,
            ended: false,
        }
    }

    /// The tokens allowed next (a ready bitset; after EOS, empty).
    #[inline]
    pub fn mask(&self) -> &TokenMask {
        &self.allowed.mask
    }

    /// Whether `token` is allowed next.
    #[inline]
    pub fn allows(&self, token: u32) -> bool {
        self.mask().contains(token)
    }

    /// Moves past `token`. A token the mask does not allow is [`Error::TokenRejected`] and leaves the guide
    /// unchanged; an EOS id ends the guide. A state no guide of the index reached before costs one trie walk
    /// to find its mask; when that mask would take the index past `max_index_bytes` the result is
    /// [`Error::LimitExceeded`] and the guide is unchanged.
    pub fn advance(&mut self, token: u32) -> Result<()> {
        if !self.allows(token) {
            return Err(Error::TokenRejected { token });
        }
        if self.index.vocabulary().is_eos(token) {
            self.ended = true;
            self.allowed = self.index.empty();
            return Ok(());
        }
        let cursor = self.index.step(self.cursor, token)?;
        self.allowed = self.index.allowed(cursor)?;
        self.cursor = cursor;
        Ok(())
    }

    /// The fewest bytes of text still needed to complete the constraint (0 when the text is complete).
    pub fn bytes_to_finish(&self) -> usize {
        if self.ended {
            0
        } else {
            self.index.distance(self.cursor) as usize
        }
    }

    /// The allowed tokens after which the text can still be completed within `remaining` tokens in all
    /// (this one included), so that a generation with a token limit always ends complete.
    ///
    /// Returns [`Guide::mask`] itself when the budget cannot bind (the common case: a comparison, plus one
    /// pass over the state's allowed tokens the first time a state is asked, cached in the index);
    /// otherwise a narrowed mask the index keeps per state and distance (one pass over the state's
    /// allowed tokens the first time, then a binary search), or, at the first step of a space-stripping
    /// vocabulary and in states with very many distinct distances, the allowed tokens filtered into
    /// `scratch` (one DFA walk per allowed token). The bound
    /// counts bytes, so it holds for vocabularies that have a token for every single byte (byte-level BPE,
    /// SentencePiece with byte fallback, tiktoken); EOS counts as no text. When even the shortest
    /// completion does not fit, the mask is left as is.
    pub fn mask_within<'a>(
        &'a self,
        remaining: usize,
        scratch: &'a mut TokenMask,
    ) -> &'a TokenMask {
        let mask = self.mask();
        let after = remaining.saturating_sub(1);
        if self.ended
            || self.index.max_distance() as usize <= after
            || self.bytes_to_finish() > remaining
            || self.index.max_next_distance(self.cursor, mask) as usize <= after
        {
            return mask;
        }
        if let Some(narrowed) =
            self.index
                .narrowed(self.cursor, mask, u32::try_from(after).unwrap_or(u32::MAX))
        {
            return narrowed;
        }
        if scratch.len() != mask.len() {
            *scratch = TokenMask::new(mask.len());
        } else {
            scratch.words_mut().fill(0);
        }
        self.index.filter_within(self.cursor, mask, after, scratch);
        scratch
    }

    /// The text the constraint forces next: the bytes every allowed continuation starts with, up to the
    /// first place where it allows a choice or the text could end (for the ambiguity schema at its start,
    /// `{"task_ambiguous":`). A generation loop can hand the tokens of this text to the model in one batch
    /// instead of one step each (fast-forward; see [`crate::model::LocalVlm::with_fast_forward`]).
    ///
    /// Empty inside free text (a string body, a number), in accepting states, after EOS, and at the first
    /// step of a vocabulary that strips a leading space (its first token may carry a space the text does
    /// not). The bytes may end inside a UTF-8 character where two continuations share its first bytes.
    /// Cost: one DFA row scan per forced byte; a state with a choice stops at its second live byte class.
    pub fn forced(&self) -> Vec<u8> {
        let mut out = Vec::new();
        if !self.ended {
            self.index.forced_bytes(self.cursor, &mut out);
        }
        out
    }

    /// Whether the text so far matches the whole constraint (so EOS is allowed).
    pub fn is_accepting(&self) -> bool {
        !self.ended && self.index.is_accepting(self.cursor)
    }

    /// Whether generation is over: EOS was advanced, or the text is complete and no other token may follow.
    pub fn is_finished(&self) -> bool {
        self.ended || (self.is_accepting() && !self.allowed.continues)
    }

    /// Back to the start, for a new generation over the same index.
    pub fn reset(&mut self) {
        self.cursor = self.index.start();
        self.allowed = self
            .index
            .allowed(self.cursor)
            .unwrap_or_else(|_| self.index.empty());
        self.ended = false;
    }

    /// The index this guide walks.
    pub fn index(&self) -> &Arc<TokenIndex> {
        &self.index
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use rand::{Rng, SeedableRng};

    use super::Guide;
    use crate::decoding::{self, CompileOptions, Constraint, Vocabulary};
    use crate::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};

    fn guide(constraint: &Constraint, vocabulary: &Arc<Vocabulary>) -> Guide {
        Guide::new(decoding::compile(constraint, vocabulary, &CompileOptions::default()).unwrap())
    }

    fn advance_text(guide: &mut Guide, text: &[u8]) {
        for &b in text {
            guide.advance(u32::from(b)).unwrap();
        }
    }

    #[test]
    fn the_fixed_keys_of_the_ambiguity_schema_are_forced() {
        let vocabulary = Arc::new(Vocabulary::byte_level());
        let mut g = guide(&AmbiguityVerdict::constraint(), &vocabulary);
        assert_eq!(g.forced(), br#"{"task_ambiguous":"#);
        advance_text(&mut g, br#"{"task_ambiguous":"#);
        // `true` or `false`: a choice.
        assert_eq!(g.forced(), b"");
        advance_text(&mut g, b"t");
        assert_eq!(g.forced(), br#"rue,"explanation":""#);
        advance_text(&mut g, br#"rue,"explanation":"There"#);
        // Inside a string body nothing is forced.
        assert_eq!(g.forced(), b"");
        advance_text(&mut g, br#"","clarifying_question":"x""#);
        assert_eq!(g.forced(), b"}");
        advance_text(&mut g, b"}");
        // Complete: EOS is allowed, so nothing is forced; after EOS neither.
        assert!(g.is_accepting());
        assert_eq!(g.forced(), b"");
        g.advance(vocabulary.eos_ids()[0]).unwrap();
        assert_eq!(g.forced(), b"");
    }

    #[test]
    fn nothing_is_forced_where_a_regex_allows_a_choice_or_an_end() {
        let vocabulary = Arc::new(Vocabulary::byte_level());
        let mut g = guide(&Constraint::Regex("ab(c|d)e+".into()), &vocabulary);
        assert_eq!(g.forced(), b"ab");
        advance_text(&mut g, b"abd");
        assert_eq!(g.forced(), b"e");
        advance_text(&mut g, b"e");
        assert_eq!(g.forced(), b"", "accepting: the text may end");
        // Two multi-byte characters that share their first byte force only that byte.
        let g = guide(&Constraint::Regex("(é|è)".into()), &vocabulary);
        assert_eq!(g.forced(), [0xc3]);
    }

    #[test]
    fn forced_text_is_exactly_where_one_token_of_a_byte_vocabulary_is_allowed() {
        // Over the byte-level vocabulary (one token per byte), a byte is forced exactly when the mask
        // allows that byte alone and no EOS; checked along seeded random walks of several schemas.
        let vocabulary = Arc::new(Vocabulary::byte_level());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
        let constraints = [
            AmbiguityVerdict::constraint(),
            TaskObjects::constraint(),
            Constraint::JsonSchema(serde_json::json!({
                "type": "object",
                "properties": {
                    "n": {"type": "integer", "minimum": 0},
                    "kind": {"enum": ["alpha", "alps", "beta"]},
                    "ok": {"const": true}
                },
                "required": ["n", "kind", "ok"],
                "additionalProperties": false
            })),
        ];
        for constraint in &constraints {
            for _ in 0..40 {
                let mut g = guide(constraint, &vocabulary);
                for _ in 0..200 {
                    if g.is_finished() {
                        break;
                    }
                    let forced = g.forced();
                    let mut walk = g.clone();
                    for &b in &forced {
                        let allowed: Vec<u32> = walk.mask().iter_ones().collect();
                        assert_eq!(allowed, [u32::from(b)], "forced {forced:?}");
                        walk.advance(u32::from(b)).unwrap();
                    }
                    let after: Vec<u32> = walk.mask().iter_ones().collect();
                    assert!(
                        after.len() != 1 || walk.is_accepting(),
                        "the forced run {forced:?} stops before a single choice {after:?}"
                    );
                    let token = after[rng.random_range(0..after.len())];
                    g = walk;
                    g.advance(token).unwrap();
                }
            }
        }
    }
}
