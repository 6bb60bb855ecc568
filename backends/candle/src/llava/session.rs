//! One generation on a [`LlavaModel`](super::LlavaModel): the prompt's items (tokens and images), the
//! language model's KV cache, and the forward passes over embeddings with image features spliced in (the
//! session itself is `image_session`'s).

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item};
use ambres_core::scene::Observation;
use candle_core::{DType, Tensor};
use candle_transformers::models::llama::Cache;

use super::LlavaShared;
use crate::image_session::{
    ImageModel, Piece, image_session_type, in_batches, positions_of, prompt_items, splice,
};
use crate::runtime::{BACKEND, Snapshots, candle_error};

image_session_type!(LlavaSession, LlavaShared, "LlavaModel");

impl ImageModel for LlavaShared {
    type State = Cache;
    type Image = Arc<Tensor>;
    const BUILDER: &'static str = "LlavaBuilder";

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
        (self.config.image_token, "image")
    }

    fn snapshots(&self) -> &Snapshots<Cache> {
        &self.snapshots
    }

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
        let positions = u32::try_from(self.config.image_positions()).unwrap_or(u32::MAX);
        prompt_items(
            ids,
            &images,
            (self.config.image_token, "image", &self.marker),
            |image| Ok((self.image_features(image)?, positions)),
        )
    }

    fn fresh_state(&self) -> Result<Cache, Error> {
        Cache::new(true, DType::F32, &self.config.text, &self.device)
            .map_err(|e| candle_error("cannot set up the KV cache", e))
    }

    /// Embeds `items` (token embeddings, each image's features) and runs the language model over them in
    /// batches of positions.
    fn evaluate(
        &self,
        cache: &mut Cache,
        items: &[Item],
        features: &[Arc<Tensor>],
        positions: usize,
    ) -> Result<Vec<f32>, Error> {
        let mut pieces: Vec<Tensor> = Vec::new();
        splice(items, features, |piece| {
            pieces.push(match piece {
                Piece::Tokens(run) => Tensor::new(run, &self.device)
                    .and_then(|t| self.llama.embed(&t))
                    .map_err(|e| candle_error("cannot embed the tokens", e))?,
                Piece::Image(f) => (**f).clone(),
            });
            Ok(())
        })?;
        let embeddings =
            Tensor::cat(&pieces, 0).map_err(|e| candle_error("cannot join the embeddings", e))?;
        in_batches(positions_of(items), self.batch_size, |start, len| {
            embeddings
                .narrow(0, start, len)
                .and_then(|t| t.unsqueeze(0))
                .and_then(|x| self.llama.forward_input_embed(&x, positions + start, cache))
                .and_then(|t| t.squeeze(0))
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| candle_error("the forward pass failed", e))
        })
    }
}
