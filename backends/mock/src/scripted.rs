//! [`ScriptedPolicy`]: a queue of intended replies, for unit tests.

use std::collections::VecDeque;
use std::sync::Mutex;

use ambres_core::model::Message;
use ambres_core::{Error, Result};

use crate::model::MockModel;
use crate::policy::{IntendedReply, ReplyPolicy};

/// A mock model that answers from a queue of scripted replies.
pub type ScriptedModel = MockModel<ScriptedPolicy>;

/// Answers each request with the next reply of a queue, and records the last message text of every request
/// it saw. When the queue is empty a request fails with [`Error::Model`].
///
/// ```
/// use ambres_mock::{IntendedReply, ScriptedModel, ScriptedPolicy};
///
/// // Two replies; the second scripts the next-token log-probabilities of the letters A–E at step 0
/// // (KnowNo reads those), then goes on with its text.
/// let policy = ScriptedPolicy::new([
///     IntendedReply::new(r#"{"task_objects":["red block"]}"#),
///     IntendedReply::new("B").with_first_token_logprobs([
///         ("A", -2.0),
///         ("B", -0.3),
///         ("C", -3.0),
///         ("D", -4.0),
///         ("E", -5.0),
///     ]),
/// ]);
/// let model = ScriptedModel::new(policy);
/// assert_eq!(model.policy().remaining(), 2);
/// ```
#[derive(Debug, Default)]
pub struct ScriptedPolicy {
    state: Mutex<ScriptState>,
}

#[derive(Debug, Default)]
struct ScriptState {
    queue: VecDeque<IntendedReply>,
    seen: Vec<String>,
}

impl ScriptedPolicy {
    /// A policy that gives `replies` in order.
    pub fn new(replies: impl IntoIterator<Item = impl Into<IntendedReply>>) -> Self {
        ScriptedPolicy {
            state: Mutex::new(ScriptState {
                queue: replies.into_iter().map(Into::into).collect(),
                seen: Vec::new(),
            }),
        }
    }

    /// Appends a reply to the queue.
    pub fn push(&self, reply: impl Into<IntendedReply>) {
        self.lock().queue.push_back(reply.into());
    }

    /// How many replies are left.
    pub fn remaining(&self) -> usize {
        self.lock().queue.len()
    }

    /// The text of the last message of every request so far, in order.
    pub fn seen(&self) -> Vec<String> {
        self.lock().seen.clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, ScriptState> {
        // A panic while holding the lock cannot leave the queue half-updated, so a poisoned lock is usable.
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

impl ReplyPolicy for ScriptedPolicy {
    fn name(&self) -> &str {
        "scripted"
    }

    fn reply(&self, messages: &[Message]) -> Result<IntendedReply> {
        let mut state = self.lock();
        state.seen.push(
            messages
                .last()
                .map(Message::joined_text)
                .unwrap_or_default(),
        );
        state.queue.pop_front().ok_or_else(|| {
            Error::model(
                "mock",
                format!(
                    "the scripted model has no reply left for request {}",
                    state.seen.len()
                ),
            )
        })
    }
}

impl MockModel<ScriptedPolicy> {
    /// A scripted model that gives `replies` in order (shorthand for `MockModel::new(ScriptedPolicy::new(…))`).
    pub fn scripted(replies: impl IntoIterator<Item = impl Into<IntendedReply>>) -> Self {
        MockModel::new(ScriptedPolicy::new(replies))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_in_order_and_records_what_it_saw() {
        let policy = ScriptedPolicy::new(["one"]);
        policy.push(IntendedReply::new("two"));
        assert_eq!(policy.remaining(), 2);
        let first = policy
            .reply(&[Message::user("a"), Message::user("b")])
            .unwrap();
        let second = policy.reply(&[]).unwrap();
        assert_eq!((first.text.as_str(), second.text.as_str()), ("one", "two"));
        assert_eq!(policy.seen(), ["b", ""]);
        let err = policy.reply(&[Message::user("c")]).unwrap_err();
        assert!(matches!(err, Error::Model { .. }), "{err}");
        assert!(err.to_string().contains("request 3"), "{err}");
    }
}
