//! [`Counting`]: a [`TokenModel`] wrapper that counts the work done on the model it wraps, can narrow its
//! capabilities, and can slow every step down (for cancellation tests).

use std::fmt;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use ambres_core::Result;
use ambres_core::decoding::Vocabulary;
use ambres_core::model::{Capabilities, Message, TokenModel, TokenSession};

/// How much work a [`Counting`] model has done, shared by its clones and sessions.
#[derive(Debug, Default)]
pub struct Counts {
    starts: AtomicUsize,
    steps: AtomicUsize,
    accepts: AtomicUsize,
    batches: AtomicUsize,
    batched: AtomicUsize,
}

impl Counts {
    /// Sessions started (prompts evaluated).
    pub fn starts(&self) -> usize {
        self.starts.load(Ordering::SeqCst)
    }

    /// `logits` calls (model steps).
    pub fn steps(&self) -> usize {
        self.steps.load(Ordering::SeqCst)
    }

    /// Tokens accepted into sessions.
    pub fn accepts(&self) -> usize {
        self.accepts.load(Ordering::SeqCst)
    }

    /// `accept_many` calls (fast-forward's batches).
    pub fn batches(&self) -> usize {
        self.batches.load(Ordering::SeqCst)
    }

    /// Tokens accepted through `accept_many` (counted in [`Counts::accepts`] too).
    pub fn batched(&self) -> usize {
        self.batched.load(Ordering::SeqCst)
    }

    /// Evaluations a backend that evaluates on accept makes after the prompt (llama.cpp: decodes): one
    /// per `accept`, one per `accept_many` batch.
    pub fn evaluations(&self) -> usize {
        self.accepts() - self.batched() + self.batches()
    }

    /// Every call into the model: starts, steps and accepts.
    pub fn model_calls(&self) -> usize {
        self.starts() + self.steps() + self.accepts()
    }
}

/// Wraps a [`TokenModel`], counting `start`, `logits` and `accept` calls in [`Counts`].
///
/// [`Counting::with_capabilities`] makes it claim less than the model can (a text-only, no-log-probability
/// view of a multimodal model), so the kit can check that a backend refuses what it lacks *before* any work;
/// [`Counting::with_step_delay`] sleeps in every `logits` call, so a step is long enough to observe that a
/// dropped request stops within one.
pub struct Counting<M> {
    inner: M,
    counts: Arc<Counts>,
    capabilities: Option<Capabilities>,
    step_delay: Option<Duration>,
}

impl<M: TokenModel> Counting<M> {
    /// Counts the calls into `inner`.
    pub fn new(inner: M) -> Self {
        Counting {
            inner,
            counts: Arc::default(),
            capabilities: None,
            step_delay: None,
        }
    }

    /// Claims `capabilities` instead of the model's own.
    pub fn with_capabilities(mut self, capabilities: Capabilities) -> Self {
        self.capabilities = Some(capabilities);
        self
    }

    /// Sleeps `delay` in every `logits` call.
    pub fn with_step_delay(mut self, delay: Duration) -> Self {
        self.step_delay = Some(delay);
        self
    }

    /// The counters (shared with every session of this model).
    pub fn counts(&self) -> Arc<Counts> {
        Arc::clone(&self.counts)
    }

    /// The wrapped model.
    pub fn inner(&self) -> &M {
        &self.inner
    }
}

impl<M: fmt::Debug> fmt::Debug for Counting<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Counting")
            .field("inner", &self.inner)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl<M: TokenModel> TokenModel for Counting<M> {
    type Session = CountingSession<M::Session>;

    fn name(&self) -> String {
        self.inner.name()
    }

    fn capabilities(&self) -> Capabilities {
        self.capabilities
            .unwrap_or_else(|| self.inner.capabilities())
    }

    fn vocabulary(&self) -> &Arc<Vocabulary> {
        self.inner.vocabulary()
    }

    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        self.inner.encode(text)
    }

    fn start(&self, messages: &[Message]) -> Result<Self::Session> {
        self.counts.starts.fetch_add(1, Ordering::SeqCst);
        Ok(CountingSession {
            inner: self.inner.start(messages)?,
            counts: Arc::clone(&self.counts),
            step_delay: self.step_delay,
        })
    }
}

/// A session of a [`Counting`] model.
pub struct CountingSession<S> {
    inner: S,
    counts: Arc<Counts>,
    step_delay: Option<Duration>,
}

impl<S: TokenSession> TokenSession for CountingSession<S> {
    fn logits(&mut self) -> Result<&[f32]> {
        self.counts.steps.fetch_add(1, Ordering::SeqCst);
        if let Some(delay) = self.step_delay {
            std::thread::sleep(delay);
        }
        self.inner.logits()
    }

    fn accept(&mut self, token: u32) -> Result<()> {
        self.counts.accepts.fetch_add(1, Ordering::SeqCst);
        self.inner.accept(token)
    }

    /// Counts each token as an accept, and the call as a batch.
    fn accept_many(&mut self, tokens: &[u32]) -> Result<()> {
        self.counts
            .accepts
            .fetch_add(tokens.len(), Ordering::SeqCst);
        self.counts.batches.fetch_add(1, Ordering::SeqCst);
        self.counts
            .batched
            .fetch_add(tokens.len(), Ordering::SeqCst);
        self.inner.accept_many(tokens)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A byte-level model whose every step scores all tokens alike.
    #[derive(Debug)]
    struct Flat(Arc<Vocabulary>);

    struct FlatSession(Vec<f32>);

    impl TokenModel for Flat {
        type Session = FlatSession;
        fn name(&self) -> String {
            "flat".into()
        }
        fn capabilities(&self) -> Capabilities {
            Capabilities::default()
        }
        fn vocabulary(&self) -> &Arc<Vocabulary> {
            &self.0
        }
        fn start(&self, _messages: &[Message]) -> Result<FlatSession> {
            Ok(FlatSession(vec![0.0; self.0.len()]))
        }
    }

    impl TokenSession for FlatSession {
        fn logits(&mut self) -> Result<&[f32]> {
            Ok(&self.0)
        }
        fn accept(&mut self, _token: u32) -> Result<()> {
            Ok(())
        }
    }

    #[test]
    fn batches_count_once_as_evaluations() {
        let model = Counting::new(Flat(Arc::new(Vocabulary::byte_level())));
        let counts = model.counts();
        let mut session = model.start(&[Message::user("hi")]).unwrap();
        session.logits().unwrap();
        session.accept(u32::from(b'a')).unwrap();
        session.accept_many(&[98, 99, 100]).unwrap();
        session.accept_many(&[101]).unwrap();
        session.accept(u32::from(b'f')).unwrap();
        assert_eq!(counts.starts(), 1);
        assert_eq!(counts.steps(), 1);
        assert_eq!(counts.accepts(), 6);
        assert_eq!((counts.batches(), counts.batched()), (2, 4));
        assert_eq!(counts.evaluations(), 4, "two accepts and two batches");
    }
}
