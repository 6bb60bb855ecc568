//! The per-request cursor over a [`TokenIndex`].

use std::sync::Arc;

use super::TokenIndex;
use super::index::Cursor;
use super::mask::TokenMask;
use crate::error::{Error, Result};

/// Where one generation stands in a constraint: the allowed next tokens and how to move on.
///
/// Cheap to create (an `Arc` clone and a few words); `mask()` is two array lookups, `advance` walks the
/// token's bytes through the DFA (a table lookup per byte). EOS ids are allowed exactly in accepting
/// states.
#[derive(Clone, Debug)]
pub struct Guide {
    index: Arc<TokenIndex>,
    cursor: Cursor,
    mask: u32,
    ended: bool,
}

impl Guide {
    /// A guide at the start of `index`.
    pub fn new(index: Arc<TokenIndex>) -> Self {
        let cursor = index.start();
        let mask = index.mask_id(cursor);
        Guide {
            index,
            cursor,
            mask,
            ended: false,
        }
    }

    /// The tokens allowed next (a ready bitset; after EOS, empty).
    #[inline]
    pub fn mask(&self) -> &TokenMask {
        self.index.mask_by_id(self.mask)
    }

    /// Whether `token` is allowed next.
    #[inline]
    pub fn allows(&self, token: u32) -> bool {
        self.mask().contains(token)
    }

    /// Moves past `token`. A token the mask does not allow is [`Error::TokenRejected`] and leaves the guide
    /// unchanged; an EOS id ends the guide.
    pub fn advance(&mut self, token: u32) -> Result<()> {
        if !self.allows(token) {
            return Err(Error::TokenRejected { token });
        }
        if self.index.vocabulary().is_eos(token) {
            self.ended = true;
            self.mask = self.index.empty_mask_id();
            return Ok(());
        }
        self.cursor = self.index.step(self.cursor, token);
        self.mask = self.index.mask_id(self.cursor);
        Ok(())
    }

    /// Whether the text so far matches the whole constraint (so EOS is allowed).
    pub fn is_accepting(&self) -> bool {
        !self.ended && self.index.is_accepting(self.cursor)
    }

    /// Whether generation is over: EOS was advanced, or the text is complete and no other token may follow.
    pub fn is_finished(&self) -> bool {
        self.ended || (self.is_accepting() && !self.index.continues(self.mask))
    }

    /// Back to the start, for a new generation over the same index.
    pub fn reset(&mut self) {
        self.cursor = self.index.start();
        self.mask = self.index.mask_id(self.cursor);
        self.ended = false;
    }

    /// The index this guide walks.
    pub fn index(&self) -> &Arc<TokenIndex> {
        &self.index
    }
}
