//! One generation on a [`QwenVlModel`](super::QwenVlModel): the prompt's items (tokens and images), the
//! language model's KV cache and the next rotary position, and the forward passes over embeddings with the
//! image features spliced in at the image-pad tokens (the session itself is `image_session`'s).

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item};
use ambres_core::scene::Observation;
use candle_core::{DType, Tensor};

use super::QwenVlShared;
use super::text::KvCache;
use super::vision::Encoded;
use crate::image_session::{
    ImageModel, Piece, image_session_type, in_batches, positions_of, prompt_items, splice,
};
use crate::runtime::{BACKEND, Snapshots, candle_error};

/// What a kept sequence holds besides its items and logits: the cache and the rotary position of the next
/// token (behind the cache's length after an image: an image advances it by the longer side of its merged
/// grid).
#[derive(Clone)]
pub(crate) struct QwenState {
    cache: KvCache,
    next: u32,
}

image_session_type!(QwenVlSession, QwenVlShared, "QwenVlModel");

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

impl ImageModel for QwenVlShared {
    type State = QwenState;
    type Image = Arc<Encoded>;
    const BUILDER: &'static str = "QwenVlBuilder";

    fn name(&self) -> &str {
        &self.name
    }

    fn context_size(&self) -> usize {
        self.context_size
    }

    fn vocabulary_size(&self) -> usize {
        self.vocabulary.len()
    }

    fn image_token(&self) -> (u32, &'static str) {
        (self.config.image_token, "image-pad")
    }

    fn snapshots(&self) -> &Snapshots<QwenState> {
        &self.snapshots
    }

    /// The prompt's items, and the encodings of its images in order.
    fn prompt(&self, messages: &[Message]) -> Result<(Vec<Item>, Vec<Arc<Encoded>>), Error> {
        let images: Vec<&Arc<Observation>> = messages.iter().flat_map(Message::images).collect();
        let text = self.render(messages)?;
        let ids = self
            .tokenizer
            .encode(text.as_str(), false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| Error::model(BACKEND, format!("the tokenizer failed: {e}")))?;
        prompt_items(
            ids,
            &images,
            (self.config.image_token, "image-pad", &self.pad_text),
            |image| {
                let encoded = self.image_encoding(image)?;
                let (rows, columns) = encoded.merged_grid;
                Ok((encoded, u32::try_from(rows * columns).unwrap_or(u32::MAX)))
            },
        )
    }

    fn fresh_state(&self) -> Result<QwenState, Error> {
        Ok(QwenState {
            cache: self.text.new_cache(),
            next: 0,
        })
    }

    /// Embeds `items` (token embeddings, each image's features, and the DeepStack additions per tapped
    /// layer: zero at the tokens, none without images) and runs the language model over them in batches of
    /// positions with their 3-D rotary positions.
    fn evaluate(
        &self,
        state: &mut QwenState,
        items: &[Item],
        images: &[Arc<Encoded>],
        _positions: usize,
    ) -> Result<Vec<f32>, Error> {
        let hidden = self.config.text.hidden;
        let taps = if images.is_empty() {
            0
        } else {
            self.config.vision.deepstack.len()
        };
        let mut pieces: Vec<Tensor> = Vec::new();
        let mut extra: Vec<Vec<Tensor>> = vec![Vec::new(); taps];
        splice(items, images, |piece| {
            match piece {
                Piece::Tokens(run) => {
                    let embedded = Tensor::new(run, &self.device)
                        .and_then(|t| self.text.embed(&t))
                        .map_err(|e| candle_error("cannot embed the tokens", e))?;
                    pieces.push(embedded);
                    if !extra.is_empty() {
                        let zeros = Tensor::zeros((run.len(), hidden), DType::F32, &self.device)
                            .map_err(|e| candle_error("cannot allocate", e))?;
                        for e in extra.iter_mut() {
                            e.push(zeros.clone());
                        }
                    }
                }
                Piece::Image(image) => {
                    pieces.push(image.features.clone());
                    for (e, d) in extra.iter_mut().zip(&image.deepstack) {
                        e.push(d.clone());
                    }
                }
            }
            Ok(())
        })?;
        let join = |p: &[Tensor]| {
            Tensor::cat(p, 0).map_err(|e| candle_error("cannot join the embeddings", e))
        };
        let embeddings = join(&pieces)?;
        let deepstack = extra
            .iter()
            .map(|e| join(e))
            .collect::<Result<Vec<_>, _>>()?;
        let (rotary, next) = rotary_positions(items, images, state.next);
        let logits = in_batches(positions_of(items), self.batch_size, |start, len| {
            embeddings
                .narrow(0, start, len)
                .and_then(|x| {
                    let extra = deepstack
                        .iter()
                        .map(|d| d.narrow(0, start, len))
                        .collect::<candle_core::Result<Vec<_>>>()?;
                    self.text
                        .forward(&x, &rotary[start..start + len], &extra, &mut state.cache)
                })
                .map_err(|e| candle_error("the forward pass failed", e))
        })?;
        state.next = next;
        Ok(logits)
    }
}
