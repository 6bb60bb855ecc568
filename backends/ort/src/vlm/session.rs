//! One generation on an [`OrtVlm`](super::OrtVlm): the prompt's items, the KV cache as ONNX Runtime values,
//! and the decoder runs.

use std::borrow::Cow;
use std::sync::Arc;

use ambres_core::model::{Message, PrefixItem as Item, PrefixReuse, TokenSession};
use ambres_core::scene::Observation;
use ambres_core::{Error, Result};
use ort::session::SessionInputValue;
use ort::value::{DynValue, Tensor};

use super::layout::VisionLayout;
use super::{Shared, Vision};
use crate::graph::shape_text;
use crate::runtime::{BACKEND, ort_error};

/// One image's features: `n` rows of the model width.
pub(crate) struct ImageFeatures {
    n: usize,
    data: Vec<f32>,
}

/// What a KV cache holds: the items evaluated (positions `0..positions`) and one tensor per
/// `past_key_values` input, in the layout's order.
pub(crate) struct KvState {
    items: Vec<Item>,
    positions: usize,
    tensors: Vec<DynValue>,
}

/// A rendered, tokenized prompt: its items and the features of its images, in order.
struct Prompt {
    items: Vec<Item>,
    features: Vec<Arc<ImageFeatures>>,
}

fn tensor_error(what: &str) -> impl Fn(ort::Error) -> Error + '_ {
    move |e| ort_error(format!("cannot build {what}: {e}"), e)
}

fn state_lost() -> Error {
    Error::model(BACKEND, "session state lost after an error")
}

impl KvState {
    fn empty(shared: &Shared) -> Result<KvState> {
        Self::from_data(shared, Vec::new(), 0, |_| Ok(Vec::new()))
    }

    fn from_data(
        shared: &Shared,
        items: Vec<Item>,
        positions: usize,
        mut data: impl FnMut(usize) -> Result<Vec<f32>>,
    ) -> Result<KvState> {
        let d = &shared.layout.decoder;
        let shape = [1usize, d.kv_heads, positions, d.head_dim];
        let tensors = (0..d.kv.len())
            .map(|i| {
                Tensor::from_array((shape, data(i)?))
                    .map(Tensor::into_dyn)
                    .map_err(tensor_error("the KV cache"))
            })
            .collect::<Result<_>>()?;
        Ok(KvState {
            items,
            positions,
            tensors,
        })
    }

    /// This cache cut to its first `keep` items (`positions` positions).
    fn truncated(self, shared: &Shared, keep: usize, positions: usize) -> Result<KvState> {
        let KvState {
            mut items,
            positions: have,
            tensors,
        } = self;
        items.truncate(keep);
        if positions == have {
            return Ok(KvState {
                items,
                positions,
                tensors,
            });
        }
        let head_dim = shared.layout.decoder.head_dim;
        Self::from_data(shared, items, positions, |i| {
            let (_, data) = tensors[i]
                .try_extract_tensor::<f32>()
                .map_err(|e| ort_error(format!("cannot read the KV cache: {e}"), e))?;
            let per_head = have * head_dim;
            Ok(data
                .chunks(per_head)
                .flat_map(|head| &head[..positions * head_dim])
                .copied()
                .collect())
        })
    }
}

impl Shared {
    pub(crate) fn render(&self, messages: &[Message]) -> Result<String> {
        self.template
            .render(messages, self.vision.as_ref().map(|v| v.marker.as_str()))
    }

    pub(crate) fn encode(&self, text: &str) -> Result<Vec<u32>> {
        self.tokenizer
            .encode(text, false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| Error::model(BACKEND, format!("the tokenizer failed: {e}")))
    }

    /// `text` tokenized as the continuation of a reply, when its tokens spell it exactly.
    pub(crate) fn encode_reply(&self, text: &str) -> Option<Vec<u32>> {
        let tokenizer = self.reply_tokenizer.as_ref().unwrap_or(&self.tokenizer);
        let ids = tokenizer.encode(text, false).ok()?.get_ids().to_vec();
        self.vocabulary.spells(&ids, text).then_some(ids)
    }

    fn prompt(&self, messages: &[Message]) -> Result<Prompt> {
        let images: Vec<&Arc<Observation>> = messages.iter().flat_map(Message::images).collect();
        if !images.is_empty() && self.vision.is_none() {
            return Err(Error::unsupported(format!(
                "images: {} has no vision encoder (vision_encoder.onnx)",
                self.name
            )));
        }
        let ids = self.encode(&self.render(messages)?)?;
        let Some(vision) = &self.vision else {
            return Ok(Prompt {
                items: ids.into_iter().map(Item::Token).collect(),
                features: Vec::new(),
            });
        };
        let marks = ids.iter().filter(|&&t| t == vision.image_token).count();
        if marks != images.len() {
            return Err(Error::config(format!(
                "the rendered prompt holds {marks} image tokens for {} images (the image marker `{}` must \
                 tokenize to the image token once)",
                images.len(),
                vision.marker
            )));
        }
        let mut next = images.iter();
        let mut features = Vec::with_capacity(images.len());
        let mut items = Vec::with_capacity(ids.len());
        for id in ids {
            if id != vision.image_token {
                items.push(Item::Token(id));
                continue;
            }
            let image = next.next().expect("counted above");
            let layout = self
                .layout
                .vision
                .as_ref()
                .expect("a vision layout with the encoder");
            let f = vision.cache.get_or_encode(image, |o| {
                encode_image(vision, layout, o, self.layout.width)
            })?;
            items.push(Item::Image {
                id: image.id(),
                positions: u32::try_from(f.n).unwrap_or(u32::MAX),
            });
            features.push(f);
        }
        Ok(Prompt { items, features })
    }

    /// Embeddings `[S, D]` of `ids`.
    fn embed(&self, ids: &[u32]) -> Result<Vec<f32>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let layout = &self.layout.embed;
        let input: Vec<i64> = ids.iter().map(|&t| i64::from(t)).collect();
        let tensor = Tensor::from_array(([1usize, ids.len()], input))
            .map_err(tensor_error("the token ids"))?;
        let mut session = self.embed.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![layout.input_ids.as_str() => tensor])
            .map_err(|e| ort_error(format!("embed_tokens failed: {e}"), e))?;
        let (shape, data) = outputs
            .get(&layout.embeds)
            .ok_or_else(|| {
                Error::model(BACKEND, format!("embed_tokens gave no `{}`", layout.embeds))
            })?
            .try_extract_tensor::<f32>()
            .map_err(|e| ort_error(format!("embed_tokens output: {e}"), e))?;
        if data.len() != ids.len() * self.layout.width {
            return Err(Error::model(
                BACKEND,
                format!(
                    "embed_tokens gave {} for {} tokens of width {}",
                    shape_text(shape),
                    ids.len(),
                    self.layout.width
                ),
            ));
        }
        Ok(data.to_vec())
    }
}

fn encode_image(
    vision: &Vision,
    layout: &VisionLayout,
    observation: &Observation,
    width: usize,
) -> Result<ImageFeatures> {
    let (h, w) = vision.preprocess.size;
    let pixels = vision.preprocess.pixels(observation.image());
    let tensor = Tensor::from_array(([1usize, 3, h, w], pixels))
        .map_err(tensor_error("the image tensor"))?;
    let mut session = vision.session.lock().unwrap_or_else(|p| p.into_inner());
    let mut outputs = session
        .run(ort::inputs![layout.pixels.as_str() => tensor])
        .map_err(|e| ort_error(format!("the vision encoder failed: {e}"), e))?;
    let value = outputs.remove(&layout.features).ok_or_else(|| {
        Error::model(
            BACKEND,
            format!("the vision encoder gave no `{}`", layout.features),
        )
    })?;
    let (shape, data) = value
        .try_extract_tensor::<f32>()
        .map_err(|e| ort_error(format!("vision encoder output: {e}"), e))?;
    let last = shape.last().copied().unwrap_or(0);
    if last != width as i64 || data.is_empty() || data.len() % width != 0 {
        return Err(Error::model(
            BACKEND,
            format!(
                "the vision encoder gave {}, not rows of width {width}",
                shape_text(shape)
            ),
        ));
    }
    Ok(ImageFeatures {
        n: data.len() / width,
        data: data.to_vec(),
    })
}

/// One generation on an [`OrtVlm`](super::OrtVlm): created by `TokenModel::start`, driven by `LocalVlm`.
///
/// When dropped it hands its KV cache back to the model for the next session to reuse.
pub struct OrtVlmSession {
    shared: Arc<Shared>,
    state: Option<KvState>,
    logits: Vec<f32>,
    reused: usize,
    evaluated: usize,
}

impl std::fmt::Debug for OrtVlmSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrtVlmSession")
            .field("model", &self.shared.name)
            .field("reused", &self.reused)
            .field("evaluated", &self.evaluated)
            .finish_non_exhaustive()
    }
}

impl OrtVlmSession {
    pub(crate) fn start(shared: Arc<Shared>, messages: &[Message]) -> Result<Self> {
        let prompt = shared.prompt(messages)?;
        match prompt.items.last() {
            None => return Err(Error::config("the rendered prompt is empty")),
            Some(Item::Image { .. }) => {
                return Err(Error::config(
                    "the rendered prompt ends with an image; the chat template must open the assistant's turn",
                ));
            }
            Some(Item::Token(_)) => {}
        }
        let total: usize = prompt.items.iter().map(|i| i.positions() as usize).sum();
        if let Some(max) = shared.context_size.filter(|m| total >= *m) {
            return Err(Error::config(format!(
                "the prompt takes {total} positions, which leaves no room to generate in the context of {max} \
                 (max_position_embeddings; OrtVlmBuilder::with_context_size)"
            )));
        }
        let cached = if shared.reuse_kv_cache {
            shared.cache.lock().ok().and_then(|mut c| c.take())
        } else {
            None
        };
        let (state, plan) = match cached {
            Some(state) => {
                let plan = PrefixReuse::plan(&state.items, &prompt.items);
                if plan.keep() > 0 {
                    let positions = plan.positions() as usize;
                    (state.truncated(&shared, plan.keep(), positions)?, plan)
                } else {
                    (KvState::empty(&shared)?, plan)
                }
            }
            None => (
                KvState::empty(&shared)?,
                PrefixReuse::keeping(&prompt.items, 0),
            ),
        };
        let mut session = OrtVlmSession {
            shared,
            state: Some(state),
            logits: Vec::new(),
            reused: plan.positions() as usize,
            evaluated: total - plan.positions() as usize,
        };
        let kept_images = prompt.items[..plan.keep()]
            .iter()
            .filter(|i| matches!(i, Item::Image { .. }))
            .count();
        let rest = plan.rest(&prompt.items);
        let embeds = session.assemble(rest, &prompt.features[kept_images..])?;
        session.step(embeds, rest.to_vec())?;
        Ok(session)
    }

    /// How many prompt positions came from the cache instead of being evaluated.
    pub fn reused_positions(&self) -> usize {
        self.reused
    }

    /// How many prompt positions this session evaluated.
    pub fn evaluated_positions(&self) -> usize {
        self.evaluated
    }

    /// The embeddings `[S, D]` of `items`: token embeddings, and image features in place of images.
    fn assemble(&self, items: &[Item], features: &[Arc<ImageFeatures>]) -> Result<Vec<f32>> {
        let ids: Vec<u32> = items
            .iter()
            .filter_map(|i| match i {
                Item::Token(t) => Some(*t),
                Item::Image { .. } => None,
            })
            .collect();
        let width = self.shared.layout.width;
        let tokens = self.shared.embed(&ids)?;
        let mut rows = tokens.chunks(width);
        let mut images = features.iter();
        let mut out = Vec::new();
        for item in items {
            match item {
                Item::Token(_) => out.extend_from_slice(rows.next().unwrap_or_default()),
                Item::Image { .. } => {
                    let f = images
                        .next()
                        .ok_or_else(|| Error::model(BACKEND, "an image without features"))?;
                    out.extend_from_slice(&f.data);
                }
            }
        }
        Ok(out)
    }

    /// Runs the decoder on `embeds` (`[S, D]`) after the cache, keeping the last row's logits and the new
    /// cache. On an error the session's state is gone (later calls fail).
    fn step(&mut self, embeds: Vec<f32>, items: Vec<Item>) -> Result<()> {
        let shared = Arc::clone(&self.shared);
        let d = &shared.layout.decoder;
        let s = embeds.len() / shared.layout.width;
        let state = self.state.take().ok_or_else(state_lost)?;
        let p = state.positions;
        if let Some(max) = shared.context_size.filter(|m| p + s > *m) {
            return Err(Error::model(
                BACKEND,
                format!(
                    "the context of {max} positions is full (OrtVlmBuilder::with_context_size)"
                ),
            ));
        }
        let bad = tensor_error("a decoder input");
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
            Vec::with_capacity(d.kv.len() + 4);
        inputs.push((
            Cow::from(d.embeds.as_str()),
            Tensor::from_array(([1usize, s, shared.layout.width], embeds))
                .map_err(&bad)?
                .into(),
        ));
        if let Some(name) = &d.attention_mask {
            inputs.push((
                Cow::from(name.as_str()),
                Tensor::from_array(([1usize, p + s], vec![1i64; p + s]))
                    .map_err(&bad)?
                    .into(),
            ));
        }
        if let Some(name) = &d.position_ids {
            let positions: Vec<i64> = (p..p + s).map(|i| i as i64).collect();
            inputs.push((
                Cow::from(name.as_str()),
                Tensor::from_array(([1usize, s], positions))
                    .map_err(&bad)?
                    .into(),
            ));
        }
        if let Some(name) = &d.use_cache_branch {
            inputs.push((
                Cow::from(name.as_str()),
                Tensor::from_array(([1usize], vec![p > 0]))
                    .map_err(&bad)?
                    .into(),
            ));
        }
        for (names, value) in d.kv.iter().zip(&state.tensors) {
            inputs.push((Cow::from(names.past.as_str()), value.into()));
        }
        let mut session = shared.decoder.lock().unwrap_or_else(|p| p.into_inner());
        let mut outputs = session
            .run(inputs)
            .map_err(|e| ort_error(format!("the decoder failed: {e}"), e))?;
        shared
            .decoder_runs
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (shape, logits) = outputs
            .get(&d.logits)
            .ok_or_else(|| Error::model(BACKEND, format!("the decoder gave no `{}`", d.logits)))?
            .try_extract_tensor::<f32>()
            .map_err(|e| ort_error(format!("decoder logits: {e}"), e))?;
        let vocab = match **shape {
            [1, rows, v] if rows >= 1 && v as usize >= shared.vocabulary.len() => v as usize,
            _ => {
                return Err(Error::model(
                    BACKEND,
                    format!(
                        "the decoder's logits have shape {}, expected [1, S, V] with V >= {}",
                        shape_text(shape),
                        shared.vocabulary.len()
                    ),
                ));
            }
        };
        self.logits.clear();
        self.logits
            .extend_from_slice(&logits[logits.len() - vocab..]);
        let mut tensors = Vec::with_capacity(d.kv.len());
        for names in &d.kv {
            tensors.push(outputs.remove(&names.present).ok_or_else(|| {
                Error::model(BACKEND, format!("the decoder gave no `{}`", names.present))
            })?);
        }
        let mut items_now = state.items;
        items_now.extend(items);
        self.state = Some(KvState {
            items: items_now,
            positions: p + s,
            tensors,
        });
        Ok(())
    }
}

impl TokenSession for OrtVlmSession {
    fn logits(&mut self) -> Result<&[f32]> {
        if self.state.is_none() {
            return Err(state_lost());
        }
        Ok(&self.logits)
    }

    fn accept(&mut self, token: u32) -> Result<()> {
        self.accept_many(&[token])
    }

    /// All of `tokens` in one embedding run and one decoder run (the merged decoder takes them with the
    /// past), as many [`TokenSession::accept`] calls would give up to float rounding. Nothing is run for
    /// none; a token outside the logits is an [`Error::Model`] before anything runs.
    fn accept_many(&mut self, tokens: &[u32]) -> Result<()> {
        if tokens.is_empty() {
            return Ok(());
        }
        if let Some(&token) = tokens.iter().find(|&&t| t as usize >= self.logits.len()) {
            return Err(Error::model(
                BACKEND,
                format!(
                    "token id {token} is outside the vocabulary of {}",
                    self.logits.len()
                ),
            ));
        }
        let embeds = self.shared.embed(tokens)?;
        self.step(embeds, tokens.iter().map(|&t| Item::Token(t)).collect())
    }
}

impl Drop for OrtVlmSession {
    fn drop(&mut self) {
        if self.shared.reuse_kv_cache
            && let Some(state) = self.state.take()
            && let Ok(mut slot) = self.shared.cache.lock()
        {
            *slot = Some(state);
        }
    }
}
