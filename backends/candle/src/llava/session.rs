//! One generation on a [`LlavaModel`](super::LlavaModel): the prompt's items (tokens and images), the
//! language model's KV cache, and the forward passes over embeddings with image features spliced in.

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item, TokenSession};
use ambres_core::scene::Observation;
use candle_core::{DType, Tensor};
use candle_transformers::models::llama::Cache;

use super::LlavaShared;
use crate::runtime::{BACKEND, candle_error, check_accepted, state_lost};

/// One generation on a [`LlavaModel`](super::LlavaModel): created by `TokenModel::start`, driven by
/// `LocalVlm`. When dropped it hands its sequence back to the model for later sessions to continue from.
pub struct LlavaSession {
    shared: Arc<LlavaShared>,
    /// `None` after a failed step (the cache may hold a partial evaluation).
    cache: Option<Cache>,
    items: Vec<Item>,
    positions: usize,
    logits: Vec<f32>,
    reused: usize,
    evaluated: usize,
    prompt_items: usize,
}

impl std::fmt::Debug for LlavaSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlavaSession")
            .field("model", &self.shared.name)
            .field("positions", &self.positions)
            .field("reused", &self.reused)
            .field("evaluated", &self.evaluated)
            .finish_non_exhaustive()
    }
}

impl LlavaShared {
    /// The prompt's items, and the features of its images in order.
    fn prompt(&self, messages: &[Message]) -> Result<(Vec<Item>, Vec<Arc<Tensor>>), Error> {
        let images: Vec<&Arc<Observation>> = messages.iter().flat_map(Message::images).collect();
        let text = self.render(messages)?;
        let mut ids = self
            .tokenizer
            .encode(text.as_str(), true)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| Error::model(BACKEND, format!("the tokenizer failed: {e}")))?;
        // A template that writes the BOS itself and a tokenizer that adds one would give two.
        if ids.len() >= 2 && ids[0] == ids[1] && Some(ids[0]) == self.bos {
            ids.remove(0);
        }
        let image_token = self.config.image_token;
        let marks = ids.iter().filter(|&&t| t == image_token).count();
        if marks != images.len() {
            return Err(Error::config(format!(
                "the rendered prompt holds {marks} image tokens for {} images (a message text may not \
                 contain the image token `{}`)",
                images.len(),
                self.marker
            )));
        }
        let positions = u32::try_from(self.config.image_positions()).unwrap_or(u32::MAX);
        let mut next = images.into_iter();
        let mut features = Vec::new();
        let mut items = Vec::with_capacity(ids.len());
        for id in ids {
            if id != image_token {
                items.push(Item::Token(id));
                continue;
            }
            let Some(image) = next.next() else { break };
            features.push(self.image_features(image)?);
            items.push(Item::Image {
                id: image.id(),
                positions,
            });
        }
        Ok((items, features))
    }
}

fn positions_of(items: &[Item]) -> usize {
    items.iter().map(|i| i.positions() as usize).sum()
}

impl LlavaSession {
    pub(crate) fn start(shared: Arc<LlavaShared>, messages: &[Message]) -> Result<Self, Error> {
        let (items, features) = shared.prompt(messages)?;
        if items.is_empty() {
            return Err(Error::config("the rendered prompt is empty"));
        }
        let total = positions_of(&items);
        if total >= shared.context_size {
            return Err(Error::config(format!(
                "the prompt takes {total} positions, which does not fit the context of {} with room to \
                 generate; raise LlavaBuilder::with_context_size (max_position_embeddings caps it)",
                shared.context_size
            )));
        }
        let (cache, done, positions, logits) = match shared.snapshots.take_longest_prefix(&items) {
            Some((plan, kept)) => (
                kept.state,
                kept.items,
                plan.positions() as usize,
                kept.logits,
            ),
            None => (
                Cache::new(true, DType::F32, &shared.config.text, &shared.device)
                    .map_err(|e| candle_error("cannot set up the KV cache", e))?,
                Vec::new(),
                0,
                Vec::new(),
            ),
        };
        let keep = done.len();
        let images_kept = done
            .iter()
            .filter(|i| matches!(i, Item::Image { .. }))
            .count();
        let mut session = LlavaSession {
            shared,
            cache: Some(cache),
            items: done,
            positions,
            logits,
            reused: positions,
            evaluated: total - positions,
            prompt_items: items.len(),
        };
        session.evaluate(&items[keep..], &features[images_kept..])?;
        session.keep();
        Ok(session)
    }

    /// Prompt positions taken from a kept sequence instead of being evaluated.
    pub fn reused_positions(&self) -> usize {
        self.reused
    }

    /// Prompt positions this session evaluated.
    pub fn evaluated_positions(&self) -> usize {
        self.evaluated
    }

    /// Positions of the sequence so far (prompt and accepted tokens).
    pub fn positions(&self) -> usize {
        self.positions
    }

    /// Embeddings `[S, hidden]` of `items`: token embeddings, and each image's features.
    fn embeddings(&self, items: &[Item], features: &[Arc<Tensor>]) -> Result<Tensor, Error> {
        let llama = &self.shared.llama;
        let device = &self.shared.device;
        let mut pieces: Vec<Tensor> = Vec::new();
        let mut run: Vec<u32> = Vec::new();
        let mut images = features.iter();
        let flush = |run: &mut Vec<u32>, pieces: &mut Vec<Tensor>| -> Result<(), Error> {
            if run.is_empty() {
                return Ok(());
            }
            let ids = Tensor::new(run.as_slice(), device)
                .and_then(|t| llama.embed(&t))
                .map_err(|e| candle_error("cannot embed the tokens", e))?;
            pieces.push(ids);
            run.clear();
            Ok(())
        };
        for item in items {
            match item {
                Item::Token(t) => run.push(*t),
                Item::Image { .. } => {
                    flush(&mut run, &mut pieces)?;
                    let f = images
                        .next()
                        .ok_or_else(|| Error::model(BACKEND, "an image without features"))?;
                    pieces.push((**f).clone());
                }
            }
        }
        flush(&mut run, &mut pieces)?;
        Tensor::cat(&pieces, 0).map_err(|e| candle_error("cannot join the embeddings", e))
    }

    /// Evaluates `items` after the sequence so far (in batches of positions), leaving the logits of the last.
    fn evaluate(&mut self, items: &[Item], features: &[Arc<Tensor>]) -> Result<(), Error> {
        if items.is_empty() {
            return Ok(());
        }
        let add = positions_of(items);
        if self.positions + add > self.shared.context_size {
            self.cache = None;
            return Err(Error::model(
                BACKEND,
                format!(
                    "the context of {} positions is full; raise LlavaBuilder::with_context_size",
                    self.shared.context_size
                ),
            ));
        }
        let embeddings = self.embeddings(items, features)?;
        let cache = self.cache.as_mut().ok_or_else(state_lost)?;
        let mut start = 0;
        while start < add {
            let len = self.shared.batch_size.min(add - start);
            let step = embeddings
                .narrow(0, start, len)
                .and_then(|t| t.unsqueeze(0))
                .and_then(|x| {
                    self.shared
                        .llama
                        .forward_input_embed(&x, self.positions + start, cache)
                })
                .and_then(|t| t.squeeze(0))
                .and_then(|t| t.to_vec1::<f32>());
            match step {
                Ok(logits) => self.logits = logits,
                Err(e) => {
                    self.cache = None;
                    return Err(candle_error("the forward pass failed", e));
                }
            }
            start += len;
        }
        self.positions += add;
        self.items.extend_from_slice(items);
        let n = self.shared.vocabulary.len();
        // The output head and the tokenizer may list different numbers of ids.
        self.logits.resize(n, f32::NEG_INFINITY);
        Ok(())
    }

    /// Offers the current sequence to later sessions.
    fn keep(&self) {
        if let Some(cache) = &self.cache {
            self.shared
                .snapshots
                .keep(self.items.iter().copied(), cache, &self.logits);
        }
    }
}

impl TokenSession for LlavaSession {
    fn logits(&mut self) -> Result<&[f32], Error> {
        if self.cache.is_none() {
            return Err(state_lost());
        }
        Ok(&self.logits)
    }

    fn accept(&mut self, token: u32) -> Result<(), Error> {
        check_accepted(
            token,
            self.cache.is_some(),
            self.shared.vocabulary.len(),
            Some((self.shared.config.image_token, "image")),
        )?;
        self.evaluate(&[Item::Token(token)], &[])
    }
}

impl Drop for LlavaSession {
    fn drop(&mut self) {
        if self.items.len() > self.prompt_items {
            self.keep();
        }
    }
}
