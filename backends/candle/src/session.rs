//! Sessions: prompt evaluation continuing from a kept sequence, then one token at a time.
//!
//! candle-transformers' quantized modules hold their KV cache inside the model value and can only append to
//! it or start over, not drop a suffix. Cloning a model value is cheap (the weights are shared, the cache
//! tensors are reference-counted), so a clone taken after an evaluation is a snapshot of that sequence. The
//! model keeps the last few snapshots (the end of each session's prompt and the end of its generation); a new
//! session continues from the longest one whose tokens are a prefix of its prompt and evaluates only the rest.
//! The turns of one AmbRes dialogue extend each other (the previous prompt, the reply, the next user
//! message), so turn 2 continues from turn 1's generation. Comparison is on token ids, so a continued
//! sequence is exactly what a fresh evaluation computes (up to the summation order of batched evaluation).
//! With `CandleBuilder::with_cut_kv_cache`, this crate's llama and Gemma 3 modules cut their caches back
//! instead: a session keeps the longest common prefix less the prompt's last token, as llama.cpp keeps its
//! context, so both evaluate the same positions in the same batches (a reply that the next prompt
//! tokenizes differently is cut where the tokens part).

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item, TokenSession};

use crate::model::Shared;
use crate::runtime::{BACKEND, check_accepted, state_lost};
use crate::text::TextWeights;

/// One generation on a [`crate::CandleModel`]: created by `TokenModel::start`, driven by `LocalVlm`.
///
/// When dropped it hands its sequence back to the model for later sessions to continue from.
pub struct CandleSession {
    shared: Arc<Shared>,
    /// `None` after a failed step (the cache may hold a partial evaluation).
    weights: Option<TextWeights>,
    tokens: Vec<u32>,
    logits: Vec<f32>,
    reused: usize,
    evaluated: usize,
}

impl std::fmt::Debug for CandleSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CandleSession")
            .field("model", &self.shared.name)
            .field("tokens", &self.tokens.len())
            .field("reused", &self.reused)
            .field("evaluated", &self.evaluated)
            .finish_non_exhaustive()
    }
}

impl CandleSession {
    pub(crate) fn start(shared: Arc<Shared>, messages: &[Message]) -> Result<Self, Error> {
        let text = shared.template.render(messages, None)?;
        let mut prompt = shared.tokenize(&text)?;
        if let Some(bos) = shared.bos
            && prompt.first() != Some(&bos)
        {
            prompt.insert(0, bos);
        }
        if prompt.is_empty() {
            return Err(Error::config("the rendered prompt is empty"));
        }
        if prompt.len() >= shared.context_size {
            return Err(Error::config(format!(
                "the prompt takes {} tokens, which does not fit the context of {} tokens with room to \
                 generate; raise CandleBuilder::with_context_size (the architecture may cap it)",
                prompt.len(),
                shared.context_size
            )));
        }
        let items: Vec<Item> = prompt.iter().map(|&t| Item::Token(t)).collect();
        let taken = if shared.cut_kv_cache && shared.pristine.can_truncate() {
            shared
                .snapshots
                .take_longest_common_prefix(&items)
                .map(|(plan, mut kept)| {
                    kept.state.truncate(plan.keep());
                    (plan, kept)
                })
        } else {
            shared.snapshots.take_longest_prefix(&items)
        };
        let (weights, reused, logits) = match taken {
            Some((plan, kept)) => (kept.state, plan.keep(), kept.logits),
            None => (shared.pristine.clone(), 0, Vec::new()),
        };
        let mut session = CandleSession {
            shared,
            weights: Some(weights),
            tokens: prompt[..reused].to_vec(),
            logits,
            reused,
            evaluated: prompt.len() - reused,
        };
        session.evaluate(&prompt[reused..])?;
        session.keep();
        Ok(session)
    }

    /// How many prompt tokens came from a kept sequence instead of being evaluated.
    pub fn reused_positions(&self) -> usize {
        self.reused
    }

    /// How many prompt tokens this session evaluated.
    pub fn evaluated_positions(&self) -> usize {
        self.evaluated
    }

    /// Evaluates `tokens` after the sequence so far (in batches), leaving the logits of the last one.
    fn evaluate(&mut self, tokens: &[u32]) -> Result<(), Error> {
        if tokens.is_empty() {
            return Ok(());
        }
        if self.tokens.len() + tokens.len() > self.shared.context_size {
            self.weights = None;
            return Err(Error::model(
                BACKEND,
                format!(
                    "the context of {} tokens is full; raise CandleBuilder::with_context_size",
                    self.shared.context_size
                ),
            ));
        }
        let weights = self.weights.as_mut().ok_or_else(state_lost)?;
        let mut rest = tokens;
        while !rest.is_empty() {
            let step = self.shared.batch_size.min(rest.len());
            let (piece, tail) = rest.split_at(step);
            match weights.forward(piece, self.tokens.len(), &self.shared.device) {
                Ok(logits) => self.logits = logits,
                Err(e) => {
                    self.weights = None;
                    return Err(e);
                }
            }
            self.tokens.extend_from_slice(piece);
            rest = tail;
        }
        let n = self.shared.vocabulary.len();
        if self.logits.len() < n {
            // Tokenizer files may list more ids than the output layer has rows (Gemma 3: one more).
            self.logits.resize(n, f32::NEG_INFINITY);
        }
        Ok(())
    }

    /// Offers the current sequence to later sessions.
    fn keep(&self) {
        if let Some(weights) = &self.weights {
            let items = self.tokens.iter().map(|&t| Item::Token(t));
            self.shared.snapshots.keep(items, weights, &self.logits);
        }
    }
}

impl TokenSession for CandleSession {
    fn logits(&mut self) -> Result<&[f32], Error> {
        if self.weights.is_none() {
            return Err(state_lost());
        }
        Ok(&self.logits)
    }

    fn accept(&mut self, token: u32) -> Result<(), Error> {
        self.accept_many(&[token])
    }

    /// Evaluates all of `tokens` in one forward pass (in batches of the builder's batch size). An id
    /// outside the vocabulary is refused before anything is evaluated.
    fn accept_many(&mut self, tokens: &[u32]) -> Result<(), Error> {
        let n = self.shared.vocabulary.len();
        for &token in tokens {
            check_accepted(token, self.weights.is_some(), n, None)?;
        }
        self.evaluate(tokens)
    }
}

impl Drop for CandleSession {
    fn drop(&mut self) {
        if self.tokens.len() > self.reused + self.evaluated {
            self.keep();
        }
    }
}
