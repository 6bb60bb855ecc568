//! What the mock wants to say: a [`ReplyPolicy`] reads the conversation and decides the intended reply.

use std::fmt::Debug;

use ambres_core::Result;
use ambres_core::model::Message;

/// The reply a [`ReplyPolicy`] intends, before the guided-decoding loop constrains it.
///
/// The [`MockModel`](crate::MockModel) turns it into logits that strongly prefer each next byte of `text`
/// and then end-of-sequence. When a constraint masks the preferred byte, a graded fallback takes over, so the
/// output is always valid for the constraint, but it is `text` verbatim only when `text` is itself valid.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct IntendedReply {
    /// The text the model means to produce.
    pub text: String,
    /// Scripted log-probabilities for the first generated token, replacing the usual logits at step 0.
    ///
    /// Each entry is `(token text, natural-log probability)`; every token text must be exactly one token of
    /// the byte-level vocabulary (one byte, e.g. `"A"`). At step 0 the listed tokens get these values as
    /// logits and every other token a value below -100, so the log-probabilities the guided loop reports
    /// for the listed tokens equal the scripted ones (to about 1e-30 when they sum to probability 1). This
    /// is how KnowNo-style tests script the next-token distribution over the letters A–E; the greedy
    /// choice at step 0 is then the most likely listed token, and generation continues with `text`.
    pub first_token_logprobs: Option<Vec<(String, f32)>>,
}

impl IntendedReply {
    /// A reply of `text` with the usual logits at every step.
    pub fn new(text: impl Into<String>) -> Self {
        IntendedReply {
            text: text.into(),
            first_token_logprobs: None,
        }
    }

    /// Scripts the log-probabilities of the first generated token (see
    /// [`first_token_logprobs`](Self::first_token_logprobs)).
    pub fn with_first_token_logprobs(
        mut self,
        logprobs: impl IntoIterator<Item = (impl Into<String>, f32)>,
    ) -> Self {
        self.first_token_logprobs = Some(
            logprobs
                .into_iter()
                .map(|(token, logprob)| (token.into(), logprob))
                .collect(),
        );
        self
    }
}

impl From<&str> for IntendedReply {
    fn from(text: &str) -> Self {
        IntendedReply::new(text)
    }
}

impl From<String> for IntendedReply {
    fn from(text: String) -> Self {
        IntendedReply::new(text)
    }
}

/// Decides what the mock model intends to answer to a conversation.
///
/// Called once per request, on the blocking thread of the guided-decoding loop, with the messages exactly
/// as the model receives them (few-shot examples included).
pub trait ReplyPolicy: Send + Sync + Debug + 'static {
    /// A short name for logs (the model is called `mock:{name}`).
    fn name(&self) -> &str;

    /// The intended reply to `messages`.
    fn reply(&self, messages: &[Message]) -> Result<IntendedReply>;
}
