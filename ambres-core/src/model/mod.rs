//! The model layer: one async trait, [`Vlm`], that every backend offers, and the synchronous
//! [`TokenModel`] / [`TokenSession`] pair that local backends implement so that the one guided-decoding loop
//! in [`LocalVlm`] drives them.
//!
//! Remote backends implement [`Vlm`] directly (the server does the constrained decoding from the schema we
//! send; the reply is validated). Local backends implement [`TokenModel`] and are wrapped in [`LocalVlm`].

mod blocking;
mod local;
mod prefix;
#[cfg(feature = "chat-template")]
mod template;

pub use blocking::run_blocking;
pub use local::LocalVlm;
pub use prefix::{PrefixItem, PrefixReuse};
#[cfg(feature = "chat-template")]
pub use template::{ChatTemplate, read_folder_json};

use std::fmt::Debug;
use std::sync::Arc;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use crate::decoding::{Constraint, Vocabulary};
use crate::error::{Error, Result};
use crate::scene::Observation;

/// Who says a message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[non_exhaustive]
pub enum Role {
    /// Instructions for the model.
    System,
    /// The person (or the agent speaking for them).
    User,
    /// The model.
    Assistant,
}

/// One piece of a message.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub enum Content {
    /// Text.
    Text(String),
    /// An image, placed where it appears among the parts.
    Image(Arc<Observation>),
}

/// One message of a conversation: a role and its parts (text and images, in order). Build it with
/// [`Message::new`] or the shorthands ([`Message::user`], [`Message::user_with_image`], …).
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct Message {
    /// Who says it.
    pub role: Role,
    /// What is said, in order.
    pub content: Vec<Content>,
}

impl Role {
    /// The role's name in chat templates and chat-completion APIs: `system`, `user`, `assistant`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        }
    }
}

impl Message {
    /// A message of `role` with `content`, in order.
    pub fn new(role: Role, content: Vec<Content>) -> Self {
        Message { role, content }
    }

    /// A text-only message.
    pub fn text(role: Role, text: impl Into<String>) -> Self {
        Message {
            role,
            content: vec![Content::Text(text.into())],
        }
    }

    /// A user message.
    pub fn user(text: impl Into<String>) -> Self {
        Message::text(Role::User, text)
    }

    /// An assistant message.
    pub fn assistant(text: impl Into<String>) -> Self {
        Message::text(Role::Assistant, text)
    }

    /// A system message.
    pub fn system(text: impl Into<String>) -> Self {
        Message::text(Role::System, text)
    }

    /// A user message with an image first, then text.
    pub fn user_with_image(image: Arc<Observation>, text: impl Into<String>) -> Self {
        Message {
            role: Role::User,
            content: vec![Content::Image(image), Content::Text(text.into())],
        }
    }

    /// The text parts joined, images left out.
    pub fn joined_text(&self) -> String {
        let mut out = String::new();
        for part in &self.content {
            if let Content::Text(t) = part {
                out.push_str(t);
            }
        }
        out
    }

    /// The images in this message, in order.
    pub fn images(&self) -> impl Iterator<Item = &Arc<Observation>> {
        self.content.iter().filter_map(|c| match c {
            Content::Image(i) => Some(i),
            Content::Text(_) => None,
        })
    }
}

/// How the next token is chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Sampling {
    /// Always the most likely allowed token (ties broken by the lowest id).
    #[default]
    Greedy,
    /// Temperature and nucleus (top-p) sampling with a seeded generator, so a run is reproducible.
    Temperature {
        /// Softmax temperature (> 0).
        temperature: f32,
        /// Nucleus mass in (0, 1]; 1 keeps every token.
        top_p: f32,
        /// Seed of the generator.
        seed: u64,
    },
}

/// One chat request to a [`Vlm`]: [`ChatRequest::new`], then the `with_*` setters; read with the getters.
#[derive(Clone, Debug)]
pub struct ChatRequest {
    pub(crate) messages: Vec<Message>,
    pub(crate) constraint: Option<Constraint>,
    pub(crate) sampling: Sampling,
    pub(crate) max_tokens: usize,
    pub(crate) stop: Vec<String>,
    pub(crate) top_logprobs: Option<usize>,
}

impl ChatRequest {
    /// The most log-probabilities per step a request may ask for (`top_logprobs`): 20, the OpenAI API's
    /// limit, so a request valid on one backend is valid on every backend.
    pub const MAX_TOP_LOGPROBS: usize = 20;

    /// Checks the request's own settings, independent of any backend: at least one message, `max_tokens` at
    /// least 1, a finite temperature above 0 and a top-p in (0, 1] when sampling, no empty stop string, and
    /// `top_logprobs` (when set) in 1..=[`Self::MAX_TOP_LOGPROBS`].
    ///
    /// Every backend calls this first, so a malformed request is the same [`Error::InvalidRequest`]
    /// everywhere, before capabilities are checked and before any model or network call. Cost: a pass over
    /// the stop strings and messages' headers.
    pub fn validate(&self) -> Result<()> {
        if self.messages.is_empty() {
            return Err(Error::invalid_request(
                "messages",
                "must hold at least one message",
            ));
        }
        if self.max_tokens == 0 {
            return Err(Error::invalid_request("max_tokens", "must be at least 1"));
        }
        if let Sampling::Temperature {
            temperature, top_p, ..
        } = self.sampling
        {
            if !(temperature.is_finite() && temperature > 0.0) {
                return Err(Error::invalid_request(
                    "temperature",
                    format!("must be a finite number above 0, got {temperature}"),
                ));
            }
            if !(top_p > 0.0 && top_p <= 1.0) {
                return Err(Error::invalid_request(
                    "top_p",
                    format!("must be in (0, 1], got {top_p}"),
                ));
            }
        }
        if let Some(at) = self.stop.iter().position(String::is_empty) {
            return Err(Error::invalid_request(
                "stop",
                format!("stop string {at} is empty"),
            ));
        }
        if let Some(k) = self.top_logprobs
            && !(1..=Self::MAX_TOP_LOGPROBS).contains(&k)
        {
            return Err(Error::invalid_request(
                "top_logprobs",
                format!("must be in 1..={}, got {k}", Self::MAX_TOP_LOGPROBS),
            ));
        }
        Ok(())
    }

    /// A greedy, unconstrained request for `messages` with a 512-token limit.
    pub fn new(messages: Vec<Message>) -> Self {
        ChatRequest {
            messages,
            constraint: None,
            sampling: Sampling::Greedy,
            max_tokens: 512,
            stop: Vec::new(),
            top_logprobs: None,
        }
    }

    /// The conversation so far; the model answers as the assistant.
    pub fn messages(&self) -> &[Message] {
        &self.messages
    }

    /// What the reply must match, if anything.
    pub fn constraint(&self) -> Option<&Constraint> {
        self.constraint.as_ref()
    }

    /// How tokens are chosen (default greedy).
    pub fn sampling(&self) -> Sampling {
        self.sampling
    }

    /// At most this many generated tokens (default 512).
    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    /// Generation stops after any of these strings appears (it is kept out of the reply).
    pub fn stop(&self) -> &[String] {
        &self.stop
    }

    /// When set, this many most likely tokens with their log-probabilities are returned at every step.
    pub fn top_logprobs(&self) -> Option<usize> {
        self.top_logprobs
    }

    /// Replaces the messages.
    pub fn with_messages(mut self, messages: Vec<Message>) -> Self {
        self.messages = messages;
        self
    }

    /// Constrains the reply.
    pub fn with_constraint(mut self, constraint: Constraint) -> Self {
        self.constraint = Some(constraint);
        self
    }

    /// Sets the sampling.
    pub fn with_sampling(mut self, sampling: Sampling) -> Self {
        self.sampling = sampling;
        self
    }

    /// Sets the token limit.
    pub fn with_max_tokens(mut self, max_tokens: usize) -> Self {
        self.max_tokens = max_tokens;
        self
    }

    /// Adds stop strings.
    pub fn with_stop(mut self, stop: impl IntoIterator<Item = impl Into<String>>) -> Self {
        self.stop.extend(stop.into_iter().map(Into::into));
        self
    }

    /// Asks for the `k` most likely tokens and their log-probabilities at every step.
    pub fn with_top_logprobs(mut self, k: usize) -> Self {
        self.top_logprobs = Some(k);
        self
    }

    /// Whether any message carries an image.
    pub fn has_images(&self) -> bool {
        self.messages.iter().any(|m| m.images().next().is_some())
    }
}

/// Why generation ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum FinishReason {
    /// The model ended (EOS), or the constraint was complete.
    Stop,
    /// A stop string appeared.
    StopString,
    /// The token limit was reached.
    Length,
}

/// A token and its log-probability. Made with [`TokenLogprob::new`] (and [`TokenLogprob::with_id`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct TokenLogprob {
    /// The token's text (lossy UTF-8 of its bytes).
    pub token: String,
    /// The exact bytes the token emits (a token may hold part of a UTF-8 character).
    pub bytes: Vec<u8>,
    /// The token id in the model's vocabulary, when the backend knows it (local models do; servers give
    /// only text and bytes).
    pub id: Option<u32>,
    /// Natural-log probability.
    pub logprob: f32,
}

impl TokenLogprob {
    /// A token of `bytes` with natural-log probability `logprob`; its text is the lossy UTF-8 of the bytes.
    pub fn new(bytes: impl Into<Vec<u8>>, logprob: f32) -> Self {
        let bytes = bytes.into();
        TokenLogprob {
            token: String::from_utf8_lossy(&bytes).into_owned(),
            bytes,
            id: None,
            logprob,
        }
    }

    /// Sets the token id.
    pub fn with_id(mut self, id: u32) -> Self {
        self.id = Some(id);
        self
    }
}

/// What was generated at one step, and the most likely alternatives there.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct StepLogprobs {
    /// The chosen token.
    pub chosen: TokenLogprob,
    /// The most likely tokens at this step, most likely first, before any constraint mask.
    pub top: Vec<TokenLogprob>,
}

impl StepLogprobs {
    /// A step that chose `chosen`, with the most likely tokens `top` (most likely first).
    pub fn new(chosen: TokenLogprob, top: Vec<TokenLogprob>) -> Self {
        StepLogprobs { chosen, top }
    }
}

/// A model's reply: [`ChatReply::new`] and the `with_*` setters; read with the getters.
#[derive(Clone, Debug, PartialEq)]
pub struct ChatReply {
    pub(crate) text: String,
    pub(crate) finish: FinishReason,
    pub(crate) logprobs: Option<Vec<StepLogprobs>>,
    pub(crate) generated_tokens: Option<usize>,
}

impl ChatReply {
    /// A reply with text and finish reason, no log-probabilities, no token count.
    pub fn new(text: impl Into<String>, finish: FinishReason) -> Self {
        ChatReply {
            text: text.into(),
            finish,
            logprobs: None,
            generated_tokens: None,
        }
    }

    /// Sets the per-step log-probabilities.
    pub fn with_logprobs(mut self, steps: Vec<StepLogprobs>) -> Self {
        self.logprobs = Some(steps);
        self
    }

    /// Sets how many tokens were generated.
    pub fn with_generated_tokens(mut self, tokens: usize) -> Self {
        self.generated_tokens = Some(tokens);
        self
    }

    /// The generated text.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The generated text, taken out of the reply.
    pub fn into_text(self) -> String {
        self.text
    }

    /// Why generation ended.
    pub fn finish(&self) -> FinishReason {
        self.finish
    }

    /// Per-step log-probabilities, when they were asked for.
    pub fn logprobs(&self) -> Option<&[StepLogprobs]> {
        self.logprobs.as_deref()
    }

    /// How many tokens were generated, when the backend says.
    pub fn generated_tokens(&self) -> Option<usize> {
        self.generated_tokens
    }
}

/// What a backend can do; checked up front ([`Capabilities::check`]) so a request fails with
/// `Error::Unsupported` before any work. [`Default`] (nothing) and the `with_*` setters; read with the
/// getters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Capabilities {
    pub(crate) images: bool,
    pub(crate) logprobs: bool,
    pub(crate) json_schema: bool,
    pub(crate) regex: bool,
    pub(crate) deterministic: bool,
}

/// One thing a request may need from a backend ([`Capabilities::lacking`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Capability {
    /// Images in the messages.
    Images,
    /// Top log-probabilities (`top_logprobs`).
    Logprobs,
    /// A JSON-Schema constraint.
    JsonSchema,
    /// A regex constraint.
    Regex,
}

impl Capability {
    /// The [`Error::Unsupported`] for a request that needs this on `model`, which lacks it.
    pub fn refusal(self, model: &str) -> Error {
        Error::unsupported(match self {
            Capability::Images => format!("images: model `{model}` takes text only"),
            Capability::Logprobs => {
                format!("log-probabilities: model `{model}` does not give them")
            }
            Capability::JsonSchema => {
                format!("JSON-Schema constraints: model `{model}` does not enforce them")
            }
            Capability::Regex => {
                format!("regex constraints: model `{model}` does not enforce them")
            }
        })
    }
}

impl Capabilities {
    /// The first of images, log-probabilities, a JSON-Schema or a regex constraint that `request` needs
    /// and these capabilities lack, in that order; `None` when they serve it. For a backend that words its
    /// own refusal ([`Capabilities::check`] gives the generic one).
    pub fn lacking(&self, request: &ChatRequest) -> Option<Capability> {
        if request.has_images() && !self.images {
            return Some(Capability::Images);
        }
        if request.top_logprobs.is_some() && !self.logprobs {
            return Some(Capability::Logprobs);
        }
        match &request.constraint {
            Some(Constraint::JsonSchema(_)) if !self.json_schema => Some(Capability::JsonSchema),
            Some(Constraint::Regex(_)) if !self.regex => Some(Capability::Regex),
            _ => None,
        }
    }

    /// Refuses with [`Error::Unsupported`] what `request` needs and these capabilities lack
    /// ([`Capabilities::lacking`], [`Capability::refusal`]). `model` names the backend in the message.
    /// Backends call it after [`ChatRequest::validate`] and before any work.
    pub fn check(&self, request: &ChatRequest, model: &str) -> Result<()> {
        match self.lacking(request) {
            Some(lacking) => Err(lacking.refusal(model)),
            None => Ok(()),
        }
    }

    /// Accepts images in messages.
    pub fn images(&self) -> bool {
        self.images
    }

    /// Can return top log-probabilities.
    pub fn logprobs(&self) -> bool {
        self.logprobs
    }

    /// Honours JSON-Schema constraints.
    pub fn json_schema(&self) -> bool {
        self.json_schema
    }

    /// Honours regex constraints.
    pub fn regex(&self) -> bool {
        self.regex
    }

    /// Sampling with a seed gives the same output every time (the conformance kit then checks it).
    pub fn deterministic(&self) -> bool {
        self.deterministic
    }

    /// Sets `images`.
    pub fn with_images(mut self, v: bool) -> Self {
        self.images = v;
        self
    }
    /// Sets `logprobs`.
    pub fn with_logprobs(mut self, v: bool) -> Self {
        self.logprobs = v;
        self
    }
    /// Sets `json_schema`.
    pub fn with_json_schema(mut self, v: bool) -> Self {
        self.json_schema = v;
        self
    }
    /// Sets `regex`.
    pub fn with_regex(mut self, v: bool) -> Self {
        self.regex = v;
        self
    }
    /// Sets `deterministic`.
    pub fn with_deterministic(mut self, v: bool) -> Self {
        self.deterministic = v;
        self
    }
}

/// A vision-language model (or a text model) that answers chat requests.
///
/// Dyn-compatible: applications hold an `Arc<dyn Vlm>` and swap backends freely.
#[async_trait]
pub trait Vlm: Send + Sync + Debug + 'static {
    /// A short name for logs and reports (e.g. `mock`, `llama-cpp:SmolLM2-135M`).
    fn name(&self) -> String;

    /// What this backend supports.
    fn capabilities(&self) -> Capabilities;

    /// Answers one request.
    async fn chat(&self, request: ChatRequest) -> Result<ChatReply>;
}

#[async_trait]
impl<T: Vlm + ?Sized> Vlm for Arc<T> {
    fn name(&self) -> String {
        (**self).name()
    }
    fn capabilities(&self) -> Capabilities {
        (**self).capabilities()
    }
    async fn chat(&self, request: ChatRequest) -> Result<ChatReply> {
        (**self).chat(request).await
    }
}

/// A local model seen token by token: the synchronous half of the model layer.
///
/// Backends (candle, ort, llama.cpp, mock) implement this; [`LocalVlm`] runs the guided-decoding loop over it.
/// Methods may be slow (they run inference); they are always called on a blocking thread.
pub trait TokenModel: Send + Sync + Debug + 'static {
    /// The per-request state.
    type Session: TokenSession;

    /// A short name for logs and reports.
    fn name(&self) -> String;

    /// What this model supports (`json_schema`/`regex` are provided by the guided loop and need not be set).
    fn capabilities(&self) -> Capabilities;

    /// The model's vocabulary: exact bytes per token id, EOS ids. Logit vectors have `vocabulary().len()`
    /// entries.
    fn vocabulary(&self) -> &Arc<Vocabulary>;

    /// How many sessions may run at once by default when [`LocalVlm`] drives this model (`None`: no limit).
    /// A model whose sessions each hold a large context and all cores (llama.cpp) says `Some(1)`;
    /// [`LocalVlm::with_max_concurrent`] overrides it.
    fn max_concurrent(&self) -> Option<usize> {
        None
    }

    /// Starts a session for `messages`: applies the chat template (ending with the assistant's turn opening),
    /// evaluates the prompt, and is ready to give the logits of the first generated token.
    fn start(&self, messages: &[Message]) -> Result<Self::Session>;

    /// The model's own (canonical) tokenization of `text` as part of a reply: no BOS, special tokens as
    /// plain text, and tokens whose bytes are exactly `text` ([`Vocabulary::spells`] checks a tokenizer's
    /// output: a normalizer may add a space the constraint never forced); `None` when they would not be.
    /// [`LocalVlm`] uses it to fast-forward the text a constraint forces
    /// ([`crate::decoding::Guide::forced`]) through [`TokenSession::accept_many`]. `None`, the default: the
    /// model cannot tokenize, and forced text is generated token by token like any other.
    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        let _ = text;
        None
    }
}

/// One generation in progress on a [`TokenModel`].
pub trait TokenSession: Send {
    /// Logits of the next token, one per vocabulary id.
    fn logits(&mut self) -> Result<&[f32]>;

    /// Appends `token` to the sequence (the next `logits` call then predicts the token after it).
    fn accept(&mut self, token: u32) -> Result<()>;

    /// Appends `tokens` in order, as many [`TokenSession::accept`] calls would (the next `logits` call
    /// predicts the token after the last one). The default is one `accept` per token; a backend that can
    /// evaluate several tokens at once (llama.cpp: one batch) overrides it. [`LocalVlm`] calls it with the
    /// tokens of text a constraint forces.
    fn accept_many(&mut self, tokens: &[u32]) -> Result<()> {
        tokens.iter().try_for_each(|&token| self.accept(token))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refusal(caps: Capabilities, request: &ChatRequest) -> String {
        match caps.check(request, "m") {
            Err(Error::Unsupported { what }) => what,
            other => panic!("expected Error::Unsupported, got {other:?}"),
        }
    }

    #[test]
    fn a_request_lacks_the_first_capability_it_needs_in_order() {
        let image = Arc::new(Observation::new(image::RgbImage::new(2, 2)).unwrap());
        let everything = ChatRequest::new(vec![Message::user_with_image(image, "look")])
            .with_top_logprobs(1)
            .with_constraint(Constraint::Regex("a".into()));
        let mut caps = Capabilities::default();
        assert_eq!(caps.lacking(&everything), Some(Capability::Images));
        assert_eq!(
            refusal(caps, &everything),
            "images: model `m` takes text only"
        );
        caps = caps.with_images(true);
        assert_eq!(caps.lacking(&everything), Some(Capability::Logprobs));
        assert_eq!(
            refusal(caps, &everything),
            "log-probabilities: model `m` does not give them"
        );
        caps = caps.with_logprobs(true);
        assert_eq!(caps.lacking(&everything), Some(Capability::Regex));
        assert_eq!(
            refusal(caps, &everything),
            "regex constraints: model `m` does not enforce them"
        );
        caps = caps.with_regex(true);
        assert_eq!(caps.lacking(&everything), None);
        assert!(caps.check(&everything, "m").is_ok());

        let schema = ChatRequest::new(vec![Message::user("hi")]).with_constraint(
            Constraint::JsonSchema(serde_json::json!({"type": "integer"})),
        );
        assert_eq!(caps.lacking(&schema), Some(Capability::JsonSchema));
        assert_eq!(
            refusal(caps, &schema),
            "JSON-Schema constraints: model `m` does not enforce them"
        );
        assert_eq!(caps.with_json_schema(true).lacking(&schema), None);
    }
}
