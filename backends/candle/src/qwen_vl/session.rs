//! One generation on a [`QwenVlModel`](super::QwenVlModel): the prompt's items (tokens and images), the
//! language model's KV cache and the next rotary position, and the forward passes over embeddings with the
//! image features spliced in at the image-pad tokens.

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item, TokenSession};
use ambres_core::scene::Observation;
use candle_core::{DType, Tensor};

use super::QwenVlShared;
use super::text::KvCache;
use super::vision::Encoded;
use crate::runtime::{BACKEND, candle_error, check_accepted, state_lost};

/// What a kept sequence holds besides its items and logits: the cache and the next rotary position.
#[derive(Clone)]
pub(crate) struct QwenState {
    cache: KvCache,
    next: u32,
}

/// One generation on a [`QwenVlModel`](super::QwenVlModel): created by `TokenModel::start`, driven by
/// `LocalVlm`. When dropped it hands its sequence back to the model for later sessions to continue from.
pub struct QwenVlSession {
    shared: Arc<QwenVlShared>,
    /// `None` after a failed step (the cache may hold a partial evaluation).
    cache: Option<KvCache>,
    items: Vec<Item>,
    /// Cache entries (one per token, one per merged image patch).
    positions: usize,
    /// The rotary position of the next token (behind `positions` after an image: an image advances it by
    /// the longer side of its merged grid).
    next: u32,
    logits: Vec<f32>,
    reused: usize,
    evaluated: usize,
    prompt_items: usize,
}

impl std::fmt::Debug for QwenVlSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QwenVlSession")
            .field("model", &self.shared.name)
            .field("positions", &self.positions)
            .field("reused", &self.reused)
            .field("evaluated", &self.evaluated)
            .finish_non_exhaustive()
    }
}

fn positions_of(items: &[Item]) -> usize {
    items.iter().map(|i| i.positions() as usize).sum()
}

/// The 3-D rotary positions (temporal, height, width) of `items` from `next` on, as Qwen3-VL's
/// `get_rope_index` gives them: a token at (p, p, p); an image's merged patches at (p, p + row, p + column),
/// after which p moves past the longer side. Returns the positions and the next p.
pub(crate) fn rotary_positions(
    items: &[Item],
    images: &[Arc<Encoded>],
    mut next: u32,
) -> (Vec<[u32; 3]>, u32) {
    let mut out = Vec::with_capacity(positions_of(items));
    let mut images = images.iter();
    for item in items {
        match item {
            Item::Token(_) => {
                out.push([next; 3]);
                next += 1;
            }
            Item::Image { .. } => {
                let Some(image) = images.next() else { break };
                let (rows, columns) = image.merged_grid;
                for r in 0..rows as u32 {
                    for c in 0..columns as u32 {
                        out.push([next, next + r, next + c]);
                    }
                }
                next += rows.max(columns) as u32;
            }
        }
    }
    (out, next)
}

impl QwenVlShared {
    /// The prompt's items, and the encodings of its images in order.
    pub(crate) fn prompt(
        &self,
        messages: &[Message],
    ) -> Result<(Vec<Item>, Vec<Arc<Encoded>>), Error> {
        let images: Vec<&Arc<Observation>> = messages.iter().flat_map(Message::images).collect();
        let text = self.render(messages)?;
        let ids = self
            .tokenizer
            .encode(text.as_str(), false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| Error::model(BACKEND, format!("the tokenizer failed: {e}")))?;
        let image_token = self.config.image_token;
        let marks = ids.iter().filter(|&&t| t == image_token).count();
        if marks != images.len() {
            return Err(Error::config(format!(
                "the rendered prompt holds {marks} image-pad tokens for {} images (a message text may not \
                 contain `{}`)",
                images.len(),
                self.pad_text
            )));
        }
        let mut next = images.into_iter();
        let mut encodings = Vec::new();
        let mut items = Vec::with_capacity(ids.len());
        for id in ids {
            if id != image_token {
                items.push(Item::Token(id));
                continue;
            }
            let Some(image) = next.next() else { break };
            let encoded = self.image_encoding(image)?;
            let (rows, columns) = encoded.merged_grid;
            items.push(Item::Image {
                id: image.id(),
                positions: u32::try_from(rows * columns).unwrap_or(u32::MAX),
            });
            encodings.push(encoded);
        }
        Ok((items, encodings))
    }
}

impl QwenVlSession {
    pub(crate) fn start(shared: Arc<QwenVlShared>, messages: &[Message]) -> Result<Self, Error> {
        let (items, images) = shared.prompt(messages)?;
        if items.is_empty() {
            return Err(Error::config("the rendered prompt is empty"));
        }
        let total = positions_of(&items);
        if total >= shared.context_size {
            return Err(Error::config(format!(
                "the prompt takes {total} positions, which does not fit the context of {} with room to \
                 generate; raise QwenVlBuilder::with_context_size (max_position_embeddings caps it)",
                shared.context_size
            )));
        }
        let (cache, done, positions, next, logits) =
            match shared.snapshots.take_longest_prefix(&items) {
                Some((plan, kept)) => (
                    kept.state.cache,
                    kept.items,
                    plan.positions() as usize,
                    kept.state.next,
                    kept.logits,
                ),
                None => (shared.text.new_cache(), Vec::new(), 0, 0, Vec::new()),
            };
        let keep = done.len();
        let images_kept = done
            .iter()
            .filter(|i| matches!(i, Item::Image { .. }))
            .count();
        let mut session = QwenVlSession {
            shared,
            cache: Some(cache),
            items: done,
            positions,
            next,
            logits,
            reused: positions,
            evaluated: total - positions,
            prompt_items: items.len(),
        };
        session.evaluate(&items[keep..], &images[images_kept..])?;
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

    /// Positions of the sequence so far (prompt and accepted tokens; an image takes one per merged patch).
    pub fn positions(&self) -> usize {
        self.positions
    }

    /// Embeddings `[S, hidden]` of `items` (token embeddings, each image's features) and the DeepStack
    /// additions `[S, hidden]` per tapped layer (zero at the tokens), empty without images.
    fn embeddings(
        &self,
        items: &[Item],
        images: &[Arc<Encoded>],
    ) -> Result<(Tensor, Vec<Tensor>), Error> {
        let text = &self.shared.text;
        let device = &self.shared.device;
        let hidden = self.shared.config.text.hidden;
        let taps = if images.is_empty() {
            0
        } else {
            self.shared.config.vision.deepstack.len()
        };
        let mut pieces: Vec<Tensor> = Vec::new();
        let mut extra: Vec<Vec<Tensor>> = vec![Vec::new(); taps];
        let mut run: Vec<u32> = Vec::new();
        let mut encoded = images.iter();
        let flush = |run: &mut Vec<u32>,
                     pieces: &mut Vec<Tensor>,
                     extra: &mut Vec<Vec<Tensor>>|
         -> Result<(), Error> {
            if run.is_empty() {
                return Ok(());
            }
            let embedded = Tensor::new(run.as_slice(), device)
                .and_then(|t| text.embed(&t))
                .map_err(|e| candle_error("cannot embed the tokens", e))?;
            pieces.push(embedded);
            if !extra.is_empty() {
                let zeros = Tensor::zeros((run.len(), hidden), DType::F32, device)
                    .map_err(|e| candle_error("cannot allocate", e))?;
                for e in extra.iter_mut() {
                    e.push(zeros.clone());
                }
            }
            run.clear();
            Ok(())
        };
        for item in items {
            match item {
                Item::Token(t) => run.push(*t),
                Item::Image { .. } => {
                    flush(&mut run, &mut pieces, &mut extra)?;
                    let image = encoded
                        .next()
                        .ok_or_else(|| Error::model(BACKEND, "an image without features"))?;
                    pieces.push(image.features.clone());
                    for (e, d) in extra.iter_mut().zip(&image.deepstack) {
                        e.push(d.clone());
                    }
                }
            }
        }
        flush(&mut run, &mut pieces, &mut extra)?;
        let join = |p: &[Tensor]| {
            Tensor::cat(p, 0).map_err(|e| candle_error("cannot join the embeddings", e))
        };
        let deepstack = extra
            .iter()
            .map(|e| join(e))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((join(&pieces)?, deepstack))
    }

    /// Evaluates `items` after the sequence so far (in batches of positions), leaving the logits of the last.
    fn evaluate(&mut self, items: &[Item], images: &[Arc<Encoded>]) -> Result<(), Error> {
        if items.is_empty() {
            return Ok(());
        }
        let add = positions_of(items);
        if self.positions + add > self.shared.context_size {
            self.cache = None;
            return Err(Error::model(
                BACKEND,
                format!(
                    "the context of {} positions is full; raise QwenVlBuilder::with_context_size",
                    self.shared.context_size
                ),
            ));
        }
        let (embeddings, deepstack) = self.embeddings(items, images)?;
        let (rotary, next) = rotary_positions(items, images, self.next);
        let cache = self.cache.as_mut().ok_or_else(state_lost)?;
        let mut start = 0;
        while start < add {
            let len = self.shared.batch_size.min(add - start);
            let step = embeddings.narrow(0, start, len).and_then(|x| {
                let extra = deepstack
                    .iter()
                    .map(|d| d.narrow(0, start, len))
                    .collect::<candle_core::Result<Vec<_>>>()?;
                self.shared
                    .text
                    .forward(&x, &rotary[start..start + len], &extra, cache)
            });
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
        self.next = next;
        self.items.extend_from_slice(items);
        let n = self.shared.vocabulary.len();
        // The output head and the tokenizer may list different numbers of ids.
        self.logits.resize(n, f32::NEG_INFINITY);
        Ok(())
    }

    /// Offers the current sequence to later sessions.
    fn keep(&self) {
        if let Some(cache) = &self.cache {
            let state = QwenState {
                cache: cache.clone(),
                next: self.next,
            };
            self.shared
                .snapshots
                .keep(self.items.iter().copied(), &state, &self.logits);
        }
    }
}

impl TokenSession for QwenVlSession {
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
            Some((self.shared.config.image_token, "image-pad")),
        )?;
        self.evaluate(&[Item::Token(token)], &[])
    }
}

impl Drop for QwenVlSession {
    fn drop(&mut self) {
        if self.items.len() > self.prompt_items {
            self.keep();
        }
    }
}
