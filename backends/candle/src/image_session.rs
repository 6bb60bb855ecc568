//! What the sessions of the vision-language models (LLaVA, Qwen3-VL) share: a prompt of tokens and images
//! (core's `PrefixItem`), the language model's state continued from the longest kept sequence, the context
//! checks, the checks on accepted tokens, and the sequence handed back to the model when a session ends.
//!
//! Each model says, through [`ImageModel`], how its prompt is read, how its state starts and how items are
//! evaluated; [`prompt_items`] and [`splice`] are the two walks every model does over a prompt.

use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{Message, PrefixItem as Item};
use ambres_core::scene::Observation;

use crate::runtime::{BACKEND, Snapshots, check_accepted, state_lost};

/// A vision-language model as its sessions see it.
pub(crate) trait ImageModel {
    /// What a kept sequence holds besides its items and logits (the KV cache, and whatever else the next
    /// position needs).
    type State: Clone;
    /// One image of a prompt as the language model takes it (projected features, an encoding).
    type Image;
    /// The builder whose `with_context_size` raises the context, named in errors.
    const BUILDER: &'static str;

    fn name(&self) -> &str;
    /// The context in positions.
    fn context_size(&self) -> usize;
    /// How many ids the tokenizer lists (the logits are cut or padded to it).
    fn vocabulary_size(&self) -> usize;
    /// The placeholder token an image's positions replace: its id and its name in errors.
    fn image_token(&self) -> (u32, &'static str);
    /// Sequences evaluated by earlier sessions.
    fn snapshots(&self) -> &Snapshots<Self::State>;
    /// The prompt's items and its images in order (see [`prompt_items`]).
    fn prompt(&self, messages: &[Message]) -> Result<(Vec<Item>, Vec<Self::Image>), Error>;
    /// The state before any position.
    fn fresh_state(&self) -> Result<Self::State, Error>;
    /// Evaluates `items` (with `images`, theirs in order) after the `positions` positions `state` holds,
    /// returning the logits after the last item. On an error the caller drops `state`.
    fn evaluate(
        &self,
        state: &mut Self::State,
        items: &[Item],
        images: &[Self::Image],
        positions: usize,
    ) -> Result<Vec<f32>, Error>;
}

/// The positions `items` take.
pub(crate) fn positions_of(items: &[Item]) -> usize {
    items.iter().map(|i| i.positions() as usize).sum()
}

/// The items of a prompt tokenized to `ids`: each image token (`token`: id, name, text) becomes an image
/// item for the next of `images`, which `encode` turns into what the model takes and the positions it
/// fills. The prompt must hold as many image tokens as there are images (a message text that contains the
/// token's text would add one).
pub(crate) fn prompt_items<I>(
    ids: Vec<u32>,
    images: &[&Arc<Observation>],
    token: (u32, &str, &str),
    mut encode: impl FnMut(&Observation) -> Result<(I, u32), Error>,
) -> Result<(Vec<Item>, Vec<I>), Error> {
    let (image_token, name, text) = token;
    let marks = ids.iter().filter(|&&t| t == image_token).count();
    if marks != images.len() {
        return Err(Error::config(format!(
            "the rendered prompt holds {marks} {name} tokens for {} images (a message text may not \
             contain the {name} token `{text}`)",
            images.len()
        )));
    }
    let mut next = images.iter();
    let mut encoded = Vec::with_capacity(images.len());
    let mut items = Vec::with_capacity(ids.len());
    for id in ids {
        if id != image_token {
            items.push(Item::Token(id));
            continue;
        }
        let Some(image) = next.next() else { break };
        let (value, positions) = encode(image)?;
        items.push(Item::Image {
            id: image.id(),
            positions,
        });
        encoded.push(value);
    }
    Ok((items, encoded))
}

/// A piece of a prompt: a run of tokens between images, or one image.
pub(crate) enum Piece<'a, I> {
    Tokens(&'a [u32]),
    Image(&'a I),
}

/// Walks `items` in order, handing `piece` each run of tokens between images and each image (the next of
/// `images`): how the models build the embeddings of a prompt with the images spliced in.
pub(crate) fn splice<I>(
    items: &[Item],
    images: &[I],
    mut piece: impl FnMut(Piece<'_, I>) -> Result<(), Error>,
) -> Result<(), Error> {
    let mut run: Vec<u32> = Vec::new();
    let mut next = images.iter();
    for item in items {
        match item {
            Item::Token(t) => run.push(*t),
            Item::Image { .. } => {
                if !run.is_empty() {
                    piece(Piece::Tokens(&run))?;
                    run.clear();
                }
                let image = next
                    .next()
                    .ok_or_else(|| Error::model(BACKEND, "an image without features"))?;
                piece(Piece::Image(image))?;
            }
        }
    }
    if !run.is_empty() {
        piece(Piece::Tokens(&run))?;
    }
    Ok(())
}

/// Runs `step(start, len)` over `0..positions` in pieces of at most `batch` positions, keeping the last
/// piece's logits.
pub(crate) fn in_batches(
    positions: usize,
    batch: usize,
    mut step: impl FnMut(usize, usize) -> Result<Vec<f32>, Error>,
) -> Result<Vec<f32>, Error> {
    let mut logits = Vec::new();
    let mut start = 0;
    while start < positions {
        let len = batch.max(1).min(positions - start);
        logits = step(start, len)?;
        start += len;
    }
    Ok(logits)
}

/// One generation on an [`ImageModel`]; the public session types wrap it (`image_session_type!`).
pub(crate) struct ImageSession<M: ImageModel> {
    shared: Arc<M>,
    /// `None` after a failed step (the cache may hold a partial evaluation).
    state: Option<M::State>,
    items: Vec<Item>,
    /// Positions of the sequence so far.
    positions: usize,
    logits: Vec<f32>,
    reused: usize,
    evaluated: usize,
    prompt_items: usize,
}

impl<M: ImageModel> ImageSession<M> {
    /// Reads the prompt, takes the longest kept sequence that is a prefix of it and evaluates the rest.
    pub(crate) fn start(shared: Arc<M>, messages: &[Message]) -> Result<Self, Error> {
        let (items, images) = shared.prompt(messages)?;
        if items.is_empty() {
            return Err(Error::config("the rendered prompt is empty"));
        }
        let total = positions_of(&items);
        if total >= shared.context_size() {
            return Err(Error::config(format!(
                "the prompt takes {total} positions, which does not fit the context of {} with room to \
                 generate; raise {}::with_context_size (max_position_embeddings caps it)",
                shared.context_size(),
                M::BUILDER
            )));
        }
        let (state, done, positions, logits) = match shared.snapshots().take_longest_prefix(&items)
        {
            Some((plan, kept)) => (
                kept.state,
                kept.items,
                plan.positions() as usize,
                kept.logits,
            ),
            None => (shared.fresh_state()?, Vec::new(), 0, Vec::new()),
        };
        let keep = done.len();
        let images_kept = done
            .iter()
            .filter(|i| matches!(i, Item::Image { .. }))
            .count();
        let mut session = ImageSession {
            shared,
            state: Some(state),
            items: done,
            positions,
            logits,
            reused: positions,
            evaluated: total - positions,
            prompt_items: items.len(),
        };
        session.evaluate(&items[keep..], &images[images_kept..])?;
        session.keep();
        Ok(session)
    }

    pub(crate) fn reused_positions(&self) -> usize {
        self.reused
    }

    pub(crate) fn evaluated_positions(&self) -> usize {
        self.evaluated
    }

    pub(crate) fn positions(&self) -> usize {
        self.positions
    }

    /// Evaluates `items` after the sequence so far, leaving the logits of the last.
    fn evaluate(&mut self, items: &[Item], images: &[M::Image]) -> Result<(), Error> {
        if items.is_empty() {
            return Ok(());
        }
        let add = positions_of(items);
        if self.positions + add > self.shared.context_size() {
            self.state = None;
            return Err(Error::model(
                BACKEND,
                format!(
                    "the context of {} positions is full; raise {}::with_context_size",
                    self.shared.context_size(),
                    M::BUILDER
                ),
            ));
        }
        let state = self.state.as_mut().ok_or_else(state_lost)?;
        match self.shared.evaluate(state, items, images, self.positions) {
            Ok(logits) => self.logits = logits,
            Err(e) => {
                self.state = None;
                return Err(e);
            }
        }
        self.positions += add;
        self.items.extend_from_slice(items);
        // The output head and the tokenizer may list different numbers of ids.
        self.logits
            .resize(self.shared.vocabulary_size(), f32::NEG_INFINITY);
        Ok(())
    }

    /// Offers the current sequence to later sessions.
    fn keep(&self) {
        if let Some(state) = &self.state {
            self.shared
                .snapshots()
                .keep(self.items.iter().copied(), state, &self.logits);
        }
    }

    pub(crate) fn logits(&mut self) -> Result<&[f32], Error> {
        if self.state.is_none() {
            return Err(state_lost());
        }
        Ok(&self.logits)
    }

    /// Evaluates `token`, refused when it is outside the vocabulary or the image placeholder.
    pub(crate) fn accept(&mut self, token: u32) -> Result<(), Error> {
        check_accepted(
            token,
            self.state.is_some(),
            self.shared.vocabulary_size(),
            Some(self.shared.image_token()),
        )?;
        self.evaluate(&[Item::Token(token)], &[])
    }

    pub(crate) fn debug(&self, f: &mut std::fmt::Formatter<'_>, name: &str) -> std::fmt::Result {
        f.debug_struct(name)
            .field("model", &self.shared.name())
            .field("positions", &self.positions)
            .field("reused", &self.reused)
            .field("evaluated", &self.evaluated)
            .finish_non_exhaustive()
    }
}

impl<M: ImageModel> Drop for ImageSession<M> {
    fn drop(&mut self) {
        if self.items.len() > self.prompt_items {
            self.keep();
        }
    }
}

/// A public session type over [`ImageSession`]: `image_session_type!(Name, Shared, "the model's doc link")`.
macro_rules! image_session_type {
    ($name:ident, $shared:ty, $model:literal) => {
        #[doc = concat!("One generation on a [`", $model, "`](super::", $model, "): created by `TokenModel::start`, driven by")]
        /// `LocalVlm`. When dropped it hands its sequence back to the model for later sessions to continue
        /// from.
        pub struct $name(crate::image_session::ImageSession<$shared>);

        impl $name {
            pub(crate) fn start(
                shared: std::sync::Arc<$shared>,
                messages: &[ambres_core::model::Message],
            ) -> Result<Self, ambres_core::Error> {
                crate::image_session::ImageSession::start(shared, messages).map($name)
            }

            /// Prompt positions taken from a kept sequence instead of being evaluated.
            pub fn reused_positions(&self) -> usize {
                self.0.reused_positions()
            }

            /// Prompt positions this session evaluated.
            pub fn evaluated_positions(&self) -> usize {
                self.0.evaluated_positions()
            }

            /// Positions of the sequence so far (prompt and accepted tokens; an image takes one per row
            /// of its features).
            pub fn positions(&self) -> usize {
                self.0.positions()
            }
        }

        impl std::fmt::Debug for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                self.0.debug(f, stringify!($name))
            }
        }

        impl ambres_core::model::TokenSession for $name {
            fn logits(&mut self) -> Result<&[f32], ambres_core::Error> {
                self.0.logits()
            }

            fn accept(&mut self, token: u32) -> Result<(), ambres_core::Error> {
                self.0.accept(token)
            }
        }
    };
}

pub(crate) use image_session_type;

#[cfg(test)]
mod tests {
    use super::*;
    use ambres_core::scene::ObservationId;

    #[test]
    fn splice_hands_runs_of_tokens_and_images_in_order() {
        let id =
            |v: u8| ObservationId::of_image(&image::RgbImage::from_pixel(1, 1, image::Rgb([v; 3])));
        let items = [
            Item::Token(1),
            Item::Token(2),
            Item::Image {
                id: id(7),
                positions: 3,
            },
            Item::Token(3),
            Item::Image {
                id: id(8),
                positions: 1,
            },
        ];
        let mut seen = Vec::new();
        splice(&items, &["a", "b"], |piece| {
            seen.push(match piece {
                Piece::Tokens(run) => format!("{run:?}"),
                Piece::Image(image) => image.to_string(),
            });
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, ["[1, 2]", "a", "[3]", "b"]);
        assert_eq!(positions_of(&items), 2 + 3 + 1 + 1);
        // An image item without its features is an error, not a panic.
        let err = splice(&items, &["a"], |_| Ok(())).unwrap_err();
        assert!(
            err.to_string().contains("an image without features"),
            "{err}"
        );
    }

    #[test]
    fn an_image_token_count_unlike_the_images_is_a_config_error() {
        let observation = Arc::new(
            Observation::new(image::RgbImage::from_pixel(2, 2, image::Rgb([9; 3]))).unwrap(),
        );
        let token = (7, "image", "<image>");
        let encode = |_: &Observation| Ok(((), 3));
        // One image token, one image: the token becomes an image item of the positions it fills.
        let (items, encoded) = prompt_items(vec![1, 7, 2], &[&observation], token, encode).unwrap();
        assert_eq!(positions_of(&items), 1 + 3 + 1);
        assert_eq!(encoded.len(), 1);
        // A message text that spells the token adds one: refused, naming the token.
        let err = prompt_items(vec![1, 7, 7], &[&observation], token, encode).unwrap_err();
        assert!(matches!(err, Error::Config { .. }), "{err:?}");
        assert!(
            err.to_string()
                .contains("holds 2 image tokens for 1 images")
                && err.to_string().contains("the image token `<image>`"),
            "{err}"
        );
        let err = prompt_items(vec![1, 2], &[&observation], token, encode).unwrap_err();
        assert!(err.to_string().contains("holds 0 image tokens"), "{err}");
    }

    #[test]
    fn batches_cover_every_position_once_and_keep_the_last_logits() {
        let mut pieces = Vec::new();
        let logits = in_batches(7, 3, |start, len| {
            pieces.push((start, len));
            Ok(vec![start as f32])
        })
        .unwrap();
        assert_eq!(pieces, [(0, 3), (3, 3), (6, 1)]);
        assert_eq!(logits, [6.0]);
    }
}
