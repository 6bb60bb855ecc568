//! [`LocalVlm`]: the one guided-decoding loop, turning any [`TokenModel`] into a [`Vlm`].

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use async_trait::async_trait;

use super::{
    Capabilities, ChatReply, ChatRequest, FinishReason, StepLogprobs, TokenLogprob, TokenModel,
    TokenSession, Vlm,
};
use crate::decoding::{self, CompileOptions, Guide, Sampler, TokenMask, Vocabulary};
use crate::error::{Error, Result};

const BACKEND: &str = "local";

/// A [`Vlm`] over a local [`TokenModel`]: prompt → session → logits → mask → sample → advance → … → text.
///
/// Each request runs through [`run_blocking`](super::run_blocking): on Tokio's blocking pool inside a
/// Tokio runtime, on a dedicated thread otherwise, never on the executor that polls it.
///
/// - **Cancellation**: dropping the future of [`Vlm::chat`] stops the generation before its next model
///   step (the loop checks a flag before each `start`/`logits`), so at most the step in progress finishes.
///   [`LocalVlm::generate_cancellable`] gives the same to blocking callers, and reports
///   [`Error::Cancelled`].
/// - **Deadline**: [`LocalVlm::with_deadline`] ends a request that has not finished in time (queueing
///   included) with [`Error::Timeout`], checked before each model step.
/// - **Concurrency**: at most [`LocalVlm::with_max_concurrent`] generations run at once (default: the
///   model's [`TokenModel::max_concurrent`], one for llama.cpp); later requests wait for a free slot,
///   without opening sessions, and a cancelled or timed-out request leaves the queue.
///
/// Constraints are compiled through
/// [`decoding::compile`], whose process-wide cache builds each (constraint, vocabulary, options) index
/// once; the first request with a new schema pays the index build (milliseconds to about a second for
/// 150k-token vocabularies), later ones a lookup.
///
/// The loop, per generated token:
/// 1. the session's logits are copied into a buffer reused across steps (entries past the vocabulary's
///    length are ignored);
/// 2. when log-probabilities are asked for, the top-k of the log-softmax of the *raw* logits (before any
///    mask) and the chosen token's raw log-probability are recorded;
/// 3. the guide's mask is applied (`-inf` for disallowed tokens; EOS only where the text is complete);
/// 4. the sampler picks a token; EOS ends the reply;
/// 5. the guide advances and the session accepts the token; the reply ends when the guide is finished,
///    a stop string appears, or `max_tokens` is reached.
///
/// **Fast-forward** (on by default, [`LocalVlm::with_fast_forward`]): where the constraint allows exactly one
/// continuation ([`Guide::forced`], e.g. `{"task_ambiguous":` or `,"explanation":"`), the loop tokenizes
/// that text the model's own way ([`TokenModel::encode`]) and hands the tokens to
/// [`TokenSession::accept_many`] at once (one batch on llama.cpp) instead of one step each. The last token
/// of the forced text is left to the model, which may merge it with what follows, so where the model's own
/// greedy tokens are the canonical ones the text is the same as without fast-forward. It is skipped for
/// requests that ask for log-probabilities (each step needs its record), for models whose `encode` gives
/// `None`, and for forced text of one byte.
///
/// A constrained request cut off by `max_tokens` before its text is complete is [`Error::Truncated`];
/// one whose text is already complete ends with [`FinishReason::Length`]. The text is decoded from the
/// tokens' exact bytes as UTF-8 (lossy only if the whole reply is not valid UTF-8).
pub struct LocalVlm<M: TokenModel> {
    model: Arc<M>,
    compile_options: CompileOptions,
    name: Option<String>,
    deadline: Option<Duration>,
    slots: Option<Arc<Slots>>,
    fast_forward: bool,
}

impl<M: TokenModel> Clone for LocalVlm<M> {
    /// A clone shares the model and the concurrency slots.
    fn clone(&self) -> Self {
        LocalVlm {
            model: Arc::clone(&self.model),
            compile_options: self.compile_options.clone(),
            name: self.name.clone(),
            deadline: self.deadline,
            slots: self.slots.clone(),
            fast_forward: self.fast_forward,
        }
    }
}

/// A counting semaphore for blocking threads: how many generations may run at once.
#[derive(Debug)]
struct Slots {
    limit: usize,
    busy: Mutex<usize>,
    freed: Condvar,
}

/// A held slot; frees it when dropped.
struct Slot<'a>(&'a Slots);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        let mut busy = self.0.busy.lock().unwrap_or_else(|p| p.into_inner());
        *busy -= 1;
        self.0.freed.notify_one();
    }
}

/// How often a queued request looks at its cancellation flag and deadline.
const QUEUE_POLL: Duration = Duration::from_millis(5);

impl Slots {
    fn new(limit: usize) -> Self {
        Slots {
            limit,
            busy: Mutex::new(0),
            freed: Condvar::new(),
        }
    }

    /// Waits for a free slot; gives up when `stop` says so.
    fn acquire(&self, stop: &Stop<'_>) -> Result<Slot<'_>> {
        let mut busy = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            stop.check()?;
            if *busy < self.limit {
                *busy += 1;
                return Ok(Slot(self));
            }
            busy = self
                .freed
                .wait_timeout(busy, QUEUE_POLL)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

/// When a generation must stop early: its caller cancelled it, or its deadline passed.
struct Stop<'a> {
    cancelled: &'a AtomicBool,
    deadline: Option<(Instant, Duration)>,
    model: &'a str,
}

impl Stop<'_> {
    fn check(&self) -> Result<()> {
        if self.cancelled.load(Ordering::Relaxed) {
            return Err(Error::cancelled(format!("generation on `{}`", self.model)));
        }
        if let Some((end, after)) = self.deadline
            && Instant::now() >= end
        {
            return Err(Error::timeout(
                format!("generation on `{}`", self.model),
                after,
            ));
        }
        Ok(())
    }
}

/// Sets the flag when dropped: the future of a request that is dropped cancels its generation.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl<M: TokenModel> fmt::Debug for LocalVlm<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LocalVlm")
            .field("model", &self.model)
            .field("compile_options", &self.compile_options)
            .field("name", &self.name)
            .field("deadline", &self.deadline)
            .field("max_concurrent", &self.slots.as_ref().map(|s| s.limit))
            .field("fast_forward", &self.fast_forward)
            .finish()
    }
}

impl<M: TokenModel> LocalVlm<M> {
    /// A VLM over `model` with default [`CompileOptions`], no deadline, and the model's
    /// [`TokenModel::max_concurrent`] as the concurrency limit.
    pub fn new(model: Arc<M>) -> Self {
        let slots = model
            .max_concurrent()
            .map(|n| Arc::new(Slots::new(n.max(1))));
        LocalVlm {
            model,
            compile_options: CompileOptions::default(),
            name: None,
            deadline: None,
            slots,
            fast_forward: true,
        }
    }

    /// Whether text the constraint forces is handed to the model in one [`TokenSession::accept_many`]
    /// (default: yes; see the type's documentation). Off, every token is a step of its own.
    pub fn with_fast_forward(mut self, on: bool) -> Self {
        self.fast_forward = on;
        self
    }

    /// Whether forced text is fast-forwarded.
    pub fn fast_forward(&self) -> bool {
        self.fast_forward
    }

    /// At most `n` generations at once (at least 1); more requests wait in line without starting a
    /// session. Clones made after this call share the limit.
    pub fn with_max_concurrent(mut self, n: usize) -> Self {
        self.slots = Some(Arc::new(Slots::new(n.max(1))));
        self
    }

    /// Ends a request that has not finished `deadline` after it was made (waiting for a slot included)
    /// with [`Error::Timeout`]; checked before each model step.
    pub fn with_deadline(mut self, deadline: Duration) -> Self {
        self.deadline = Some(deadline);
        self
    }

    /// The concurrency limit, if any.
    pub fn max_concurrent(&self) -> Option<usize> {
        self.slots.as_ref().map(|s| s.limit)
    }

    /// Sets the options constraints are compiled with (whitespace policy, resource limits).
    pub fn with_compile_options(mut self, options: CompileOptions) -> Self {
        self.compile_options = options;
        self
    }

    /// Overrides the name reported by [`Vlm::name`] (default: the model's name).
    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = Some(name.into());
        self
    }

    /// The wrapped model.
    pub fn model(&self) -> &Arc<M> {
        &self.model
    }

    /// The options constraints are compiled with.
    pub fn compile_options(&self) -> &CompileOptions {
        &self.compile_options
    }

    /// Checks a request before any work: [`ChatRequest::validate`] ([`Error::InvalidRequest`]), then the
    /// model's capabilities ([`Error::Unsupported`] for images on a text-only model or log-probabilities on
    /// a model that cannot give them).
    pub fn check(&self, request: &ChatRequest) -> Result<()> {
        request.validate()?;
        self.capabilities().check(request, &self.model.name())
    }

    /// Runs one request on the calling thread (it blocks for the whole generation, and for a free slot
    /// first when the concurrency limit is reached).
    pub fn generate(&self, request: &ChatRequest) -> Result<ChatReply> {
        self.generate_cancellable(request, &AtomicBool::new(false))
    }

    /// [`LocalVlm::generate`], stopping before the next model step once `cancelled` is set (from another
    /// thread) with [`Error::Cancelled`]. [`Vlm::chat`] is this on a blocking thread, with the flag set
    /// when its future is dropped.
    pub fn generate_cancellable(
        &self,
        request: &ChatRequest,
        cancelled: &AtomicBool,
    ) -> Result<ChatReply> {
        let name = self.model.name();
        let stop = Stop {
            cancelled,
            deadline: self.deadline.map(|d| (Instant::now() + d, d)),
            model: &name,
        };
        self.check(request)?;
        let _slot = match &self.slots {
            Some(slots) => Some(slots.acquire(&stop)?),
            None => None,
        };
        let vocabulary = self.model.vocabulary();
        let guide = match &request.constraint {
            Some(constraint) => Some(Guide::new(decoding::compile(
                constraint,
                vocabulary,
                &self.compile_options,
            )?)),
            None => None,
        };
        stop.check()?;
        let session = self.model.start(&request.messages)?;
        let model = &*self.model;
        let encode = |text: &str| model.encode(text);
        let mut generation = Generation::new(vocabulary, request, guide);
        if self.fast_forward && request.top_logprobs.is_none() {
            generation.encode = Some(&encode);
        }
        generation.run(session, &stop)
    }
}

#[async_trait]
impl<M: TokenModel> Vlm for LocalVlm<M> {
    fn name(&self) -> String {
        self.name.clone().unwrap_or_else(|| self.model.name())
    }

    /// The model's capabilities, plus JSON-Schema and regex constraints (enforced by the loop here).
    fn capabilities(&self) -> Capabilities {
        self.model
            .capabilities()
            .with_json_schema(true)
            .with_regex(true)
    }

    async fn chat(&self, request: ChatRequest) -> Result<ChatReply> {
        self.check(&request)?;
        let cancelled = Arc::new(AtomicBool::new(false));
        let _cancel_on_drop = CancelOnDrop(Arc::clone(&cancelled));
        let this = self.clone();
        super::run_blocking(BACKEND, move || {
            this.generate_cancellable(&request, &cancelled)
        })
        .await
    }
}

/// A model's [`TokenModel::encode`], as the loop holds it.
type Encode<'a> = dyn Fn(&str) -> Option<Vec<u32>> + 'a;

/// The state of one generation.
struct Generation<'a> {
    vocabulary: &'a Vocabulary,
    request: &'a ChatRequest,
    guide: Option<Guide>,
    sampler: Sampler,
    /// The current step's logits, reused.
    logits: Vec<f32>,
    /// Token ids scratch for top-k selection, reused.
    order: Vec<u32>,
    /// The mask narrowed to what still completes within the token limit, reused.
    budget_mask: TokenMask,
    text: Vec<u8>,
    generated: usize,
    logprobs: Option<Vec<StepLogprobs>>,
    /// The model's tokenizer, when forced text is fast-forwarded.
    encode: Option<&'a Encode<'a>>,
}

impl<'a> Generation<'a> {
    fn new(vocabulary: &'a Vocabulary, request: &'a ChatRequest, guide: Option<Guide>) -> Self {
        Generation {
            vocabulary,
            request,
            guide,
            sampler: Sampler::new(request.sampling),
            logits: Vec::with_capacity(vocabulary.len()),
            order: Vec::new(),
            budget_mask: TokenMask::new(0),
            text: Vec::new(),
            generated: 0,
            logprobs: request.top_logprobs.map(|_| Vec::new()),
            encode: None,
        }
    }

    fn run(mut self, mut session: impl TokenSession, stop: &Stop<'_>) -> Result<ChatReply> {
        // Look for forced text at the start and after each sampled token (not right after a fast-forward,
        // whose held-back last token is what is forced then).
        let mut look_for_forced = self.encode.is_some();
        let finish = loop {
            if self.guide.as_ref().is_some_and(Guide::is_finished) {
                break FinishReason::Stop;
            }
            if self.generated >= self.request.max_tokens {
                if let Some(guide) = &self.guide
                    && !guide.is_accepting()
                {
                    return Err(Error::Truncated {
                        max_tokens: self.request.max_tokens,
                        partial: String::from_utf8_lossy(&self.text).into_owned(),
                    });
                }
                break FinishReason::Length;
            }
            stop.check()?;
            if look_for_forced {
                look_for_forced = false;
                match self.fast_forward(&mut session)? {
                    Forwarded::Nothing => {}
                    Forwarded::Accepted => continue,
                    Forwarded::StopString => break FinishReason::StopString,
                }
            }
            {
                let logits = session.logits()?;
                let vocab_len = self.vocabulary.len();
                if logits.len() < vocab_len {
                    return Err(Error::model(
                        BACKEND,
                        format!(
                            "the model gave {} logits for a vocabulary of {vocab_len}",
                            logits.len()
                        ),
                    ));
                }
                self.logits.clear();
                self.logits.extend_from_slice(&logits[..vocab_len]);
            }
            let step = self.request.top_logprobs.map(|k| self.top_logprobs(k));
            if let Some(guide) = &self.guide {
                let remaining = self.request.max_tokens - self.generated;
                let mask = guide.mask_within(remaining, &mut self.budget_mask);
                decoding::apply_mask(&mut self.logits, mask);
            }
            let token = self.sampler.sample(&self.logits).ok_or_else(|| {
                Error::model(
                    BACKEND,
                    "no allowed token has a finite logit (the model's scores are all -inf or NaN)",
                )
            })?;
            if let Some(guide) = &mut self.guide {
                guide.advance(token)?;
            }
            if self.vocabulary.is_eos(token) {
                break FinishReason::Stop;
            }
            if let Some((top, log_z)) = step {
                // The chosen token is allowed, so the mask left its raw logit in place.
                let chosen = self.token_logprob(token, self.logits[token as usize] - log_z);
                if let Some(steps) = &mut self.logprobs {
                    steps.push(StepLogprobs::new(chosen, top));
                }
            }
            if self.push_token(token) {
                break FinishReason::StopString;
            }
            // The model evaluates a token only where another step follows: not the one that completes the
            // constraint, nor the one that reaches the limit (on llama.cpp each is a whole decode).
            let complete = self.guide.as_ref().is_some_and(Guide::is_finished);
            if !complete && self.generated < self.request.max_tokens {
                session.accept(token)?;
            }
            look_for_forced = self.encode.is_some();
        };
        let text = match String::from_utf8(self.text) {
            Ok(text) => text,
            Err(e) => String::from_utf8_lossy(e.as_bytes()).into_owned(),
        };
        let mut reply = ChatReply::new(text, finish).with_generated_tokens(self.generated);
        reply.logprobs = self.logprobs;
        Ok(reply)
    }

    /// Counts `token` as generated and appends its text; whether a stop string then ends the reply.
    fn push_token(&mut self, token: u32) -> bool {
        self.generated += 1;
        let before = self.text.len();
        if let Some(bytes) = self.vocabulary.token_bytes(token) {
            let bytes = match bytes.split_first() {
                Some((b' ', rest)) if before == 0 && self.vocabulary.strips_leading_space() => rest,
                _ => bytes,
            };
            self.text.extend_from_slice(bytes);
        }
        self.text.len() > before && self.cut_at_stop_string(before)
    }

    /// Hands the text the guide forces to the session in one [`TokenSession::accept_many`]: the model's
    /// tokens of it (cut to whole UTF-8 characters), less the last one (the model may merge it with what
    /// follows), at most the tokens left under `max_tokens`, and only as far as the guide allows each.
    fn fast_forward(&mut self, session: &mut impl TokenSession) -> Result<Forwarded> {
        let (Some(encode), Some(guide)) = (self.encode, self.guide.as_mut()) else {
            return Ok(Forwarded::Nothing);
        };
        let forced = guide.forced();
        if forced.len() < 2 {
            return Ok(Forwarded::Nothing);
        }
        let text = match std::str::from_utf8(&forced) {
            Ok(text) => text,
            Err(e) => std::str::from_utf8(&forced[..e.valid_up_to()]).unwrap_or_default(),
        };
        let Some(mut tokens) = encode(text) else {
            return Ok(Forwarded::Nothing);
        };
        tokens.pop();
        tokens.truncate(self.request.max_tokens - self.generated);
        let mut allowed = 0;
        for &token in &tokens {
            if !guide.allows(token) || self.vocabulary.is_eos(token) {
                break;
            }
            guide.advance(token)?;
            allowed += 1;
        }
        if allowed == 0 {
            return Ok(Forwarded::Nothing);
        }
        let tokens = &tokens[..allowed];
        session.accept_many(tokens)?;
        for &token in tokens {
            if self.push_token(token) {
                return Ok(Forwarded::StopString);
            }
        }
        Ok(Forwarded::Accepted)
    }

    /// The `k` most likely tokens under the log-softmax of the current (unmasked) logits, most likely
    /// first (ties by lowest id), and the log normaliser. One pass for the normaliser and one for the
    /// top-k with a bounded sorted list (`k` is at most [`ChatRequest::MAX_TOP_LOGPROBS`]).
    fn top_logprobs(&mut self, k: usize) -> (Vec<TokenLogprob>, f32) {
        let log_z = log_sum_exp(&self.logits);
        self.order.clear();
        top_k(&self.logits, k, &mut self.order);
        let top = self
            .order
            .iter()
            .map(|&id| self.token_logprob(id, self.logits[id as usize] - log_z))
            .collect();
        (top, log_z)
    }

    fn token_logprob(&self, id: u32, logprob: f32) -> TokenLogprob {
        TokenLogprob::new(self.vocabulary.token_bytes(id).unwrap_or_default(), logprob).with_id(id)
    }

    /// Looks for a stop string that ends in the bytes added since `before`; cuts the text there.
    fn cut_at_stop_string(&mut self, before: usize) -> bool {
        let mut cut: Option<usize> = None;
        for stop in &self.request.stop {
            let stop = stop.as_bytes();
            let from = before.saturating_sub(stop.len() - 1);
            if let Some(at) = find(&self.text[from..], stop) {
                let at = from + at;
                cut = Some(cut.map_or(at, |c| c.min(at)));
            }
        }
        match cut {
            Some(at) => {
                self.text.truncate(at);
                true
            }
            None => false,
        }
    }
}

/// What one fast-forward did.
enum Forwarded {
    /// No forced text, or none the model's tokens could take.
    Nothing,
    /// Forced tokens were accepted.
    Accepted,
    /// Forced tokens were accepted and a stop string among them ended the reply.
    StopString,
}

/// The ids of the `k` largest non-NaN `logits` into `out`, largest first, lowest id first on ties. One
/// pass; most entries cost one comparison against the current k-th score.
fn top_k(logits: &[f32], k: usize, out: &mut Vec<u32>) {
    if k == 0 {
        return;
    }
    let mut floor = f32::NEG_INFINITY;
    for (id, &l) in logits.iter().enumerate() {
        if l.is_nan() || (out.len() == k && l <= floor) {
            continue;
        }
        // Insert after every kept entry scoring at least `l` (earlier ids win ties).
        let at = out.partition_point(|&o| logits[o as usize] >= l);
        if out.len() == k {
            out.pop();
        }
        out.insert(at, id as u32);
        if out.len() == k {
            floor = logits[out[k - 1] as usize];
        }
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// `log Σ exp(x)` over the finite entries (`-inf` when there are none).
fn log_sum_exp(xs: &[f32]) -> f32 {
    let max = xs
        .iter()
        .copied()
        .filter(|x| x.is_finite())
        .fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        return max;
    }
    let sum: f64 = xs
        .iter()
        .filter(|x| x.is_finite())
        .map(|&x| f64::from((x - max).exp()))
        .sum();
    max + sum.ln() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Message, Sampling};
    use crate::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};
    use crate::scene::Observation;
    use proptest::strategy::Strategy;

    /// A byte-level model that wants to say `reply`: the next byte of `reply` scores 10; once `reply` is
    /// said, or the text has left it, EOS scores 10 and `"`, `]`, `}` score 1 (so a constrained reply
    /// closes quickly); everything else 0. Extra logits past the vocabulary mimic a padded output layer.
    #[derive(Debug)]
    struct Parrot {
        vocabulary: Arc<Vocabulary>,
        reply: Arc<[u8]>,
        capabilities: Capabilities,
        logits_len: usize,
        /// Model steps (`logits` calls) and `accept_many` calls so far, over all sessions.
        steps: Arc<std::sync::atomic::AtomicUsize>,
        batches: Arc<std::sync::atomic::AtomicUsize>,
        /// Tokens accepted (evaluated) so far, one by one or in batches.
        accepted: Arc<std::sync::atomic::AtomicUsize>,
        /// Whether `encode` tokenizes (one token per byte).
        encodes: bool,
    }

    impl Parrot {
        fn new(reply: &str) -> Self {
            let vocabulary = Arc::new(Vocabulary::byte_level());
            Parrot {
                logits_len: vocabulary.len() + 3,
                vocabulary,
                reply: reply.as_bytes().into(),
                capabilities: Capabilities::default()
                    .with_images(true)
                    .with_logprobs(true)
                    .with_deterministic(true),
                steps: Arc::default(),
                batches: Arc::default(),
                accepted: Arc::default(),
                encodes: true,
            }
        }
    }

    struct ParrotSession {
        reply: Arc<[u8]>,
        vocab_len: usize,
        said: Vec<u8>,
        logits: Vec<f32>,
        steps: Arc<std::sync::atomic::AtomicUsize>,
        batches: Arc<std::sync::atomic::AtomicUsize>,
        accepted: Arc<std::sync::atomic::AtomicUsize>,
    }

    impl TokenModel for Parrot {
        type Session = ParrotSession;
        fn name(&self) -> String {
            "parrot".into()
        }
        fn capabilities(&self) -> Capabilities {
            self.capabilities
        }
        fn vocabulary(&self) -> &Arc<Vocabulary> {
            &self.vocabulary
        }
        fn start(&self, _messages: &[Message]) -> Result<ParrotSession> {
            Ok(ParrotSession {
                reply: Arc::clone(&self.reply),
                vocab_len: self.vocabulary.len(),
                said: Vec::new(),
                logits: vec![0.0; self.logits_len],
                steps: Arc::clone(&self.steps),
                batches: Arc::clone(&self.batches),
                accepted: Arc::clone(&self.accepted),
            })
        }
        fn encode(&self, text: &str) -> Option<Vec<u32>> {
            self.encodes.then(|| text.bytes().map(u32::from).collect())
        }
    }

    impl TokenSession for ParrotSession {
        fn logits(&mut self) -> Result<&[f32]> {
            self.steps.fetch_add(1, Ordering::Relaxed);
            let reply = &self.reply;
            assert!(&reply[..] != b"PANIC", "the parrot model crashed");
            self.logits.fill(0.0);
            if self.logits.len() < self.vocab_len {
                return Ok(&self.logits);
            }
            // Padding past the vocabulary would win if it were not ignored.
            for l in self.logits.iter_mut().skip(self.vocab_len) {
                *l = 100.0;
            }
            if self.said.len() < reply.len() && reply.starts_with(&self.said) {
                self.logits[usize::from(reply[self.said.len()])] = 10.0;
            } else {
                self.logits[256] = 10.0;
                for b in [b'"', b']', b'}'] {
                    self.logits[usize::from(b)] = 1.0;
                }
            }
            Ok(&self.logits)
        }
        fn accept(&mut self, token: u32) -> Result<()> {
            let byte = u8::try_from(token).map_err(|_| Error::model("parrot", "EOS accepted"))?;
            self.accepted.fetch_add(1, Ordering::Relaxed);
            self.said.push(byte);
            Ok(())
        }
        fn accept_many(&mut self, tokens: &[u32]) -> Result<()> {
            self.batches.fetch_add(1, Ordering::Relaxed);
            tokens.iter().try_for_each(|&t| self.accept(t))
        }
    }

    fn vlm(reply: &str) -> LocalVlm<Parrot> {
        LocalVlm::new(Arc::new(Parrot::new(reply)))
    }

    fn request() -> ChatRequest {
        ChatRequest::new(vec![Message::user("hi")])
    }

    #[test]
    fn forced_text_is_fast_forwarded_in_one_batch() {
        let intended = r#"{"task_ambiguous":true,"explanation":"There are two blocks","clarifying_question":"Which one?"}"#;
        let request = request().with_constraint(AmbiguityVerdict::constraint());
        let run = |fast_forward: bool, encodes: bool| {
            let mut parrot = Parrot::new(intended);
            parrot.encodes = encodes;
            let (steps, batches) = (Arc::clone(&parrot.steps), Arc::clone(&parrot.batches));
            let reply = LocalVlm::new(Arc::new(parrot))
                .with_fast_forward(fast_forward)
                .generate(&request)
                .unwrap();
            (
                reply,
                steps.load(Ordering::Relaxed),
                batches.load(Ordering::Relaxed),
            )
        };
        let (slow, slow_steps, slow_batches) = run(false, true);
        let (fast, fast_steps, fast_batches) = run(true, true);
        let (plain, plain_steps, _) = run(true, false);
        assert_eq!(slow.text, intended);
        assert_eq!(fast.text, intended);
        assert_eq!(plain.text, intended);
        assert_eq!(fast.generated_tokens, slow.generated_tokens);
        assert_eq!(fast.finish, FinishReason::Stop);
        assert_eq!(slow_batches, 0);
        // The forced runs: `{"task_ambiguous":` (18 bytes, 17 fast-forwarded), `rue,"explanation":"`
        // (19, after the sampled `t`), `,"clarifying_question":"` (24, after the closing `"`), and `}`
        // (one byte: left to the model).
        assert_eq!(fast_batches, 3);
        let forwarded = (18 - 1) + (19 - 1) + (24 - 1);
        assert_eq!(fast_steps, slow_steps - forwarded);
        // A model that cannot tokenize takes every step.
        assert_eq!(plain_steps, slow_steps);
    }

    #[test]
    fn the_token_that_ends_a_reply_is_not_evaluated() {
        // (reply the parrot wants, request, tokens the model evaluates out of those generated)
        let guided = request().with_constraint(TaskObjects::constraint());
        let cases = [
            // The token that completes the constraint: nothing follows it.
            (r#"{"task_objects":["a"]}"#, guided.clone(), -1),
            (r#"{"task_objects":["a"]}"#, guided.with_top_logprobs(2), -1),
            // The token that reaches the limit (constrained or not).
            ("abcdefgh", request().with_max_tokens(5), -1),
            // Ended by end-of-sequence, which is never accepted: every text token was evaluated.
            ("abc", request(), 0),
        ];
        for (reply, request, evaluated) in cases {
            let parrot = Parrot::new(reply);
            let accepted = Arc::clone(&parrot.accepted);
            let out = LocalVlm::new(Arc::new(parrot))
                .with_fast_forward(false)
                .generate(&request)
                .unwrap();
            let generated = out.generated_tokens.unwrap() as isize;
            assert_eq!(
                accepted.load(Ordering::Relaxed) as isize,
                generated + evaluated,
                "{reply:?} -> {:?}",
                out.text
            );
        }
    }

    #[test]
    fn fast_forward_respects_the_token_limit_and_log_probabilities() {
        // The limit falls inside the first forced run: the reply is cut there, as without fast-forward.
        let base = request().with_constraint(AmbiguityVerdict::constraint());
        for max_tokens in [1, 5, 17, 18, 30, 60] {
            let request = base.clone().with_max_tokens(max_tokens);
            let on = vlm("x").generate(&request);
            let off = vlm("x").with_fast_forward(false).generate(&request);
            assert_eq!(format!("{on:?}"), format!("{off:?}"), "limit {max_tokens}");
        }
        // With log-probabilities every step is recorded, so nothing is fast-forwarded.
        let parrot = Parrot::new(r#"{"task_objects":["a"]}"#);
        let batches = Arc::clone(&parrot.batches);
        let reply = LocalVlm::new(Arc::new(parrot))
            .generate(
                &request()
                    .with_constraint(TaskObjects::constraint())
                    .with_top_logprobs(2),
            )
            .unwrap();
        assert_eq!(reply.logprobs.unwrap().len(), reply.text.len());
        assert_eq!(batches.load(Ordering::Relaxed), 0);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 96,
            failure_persistence: None,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0xff10),
            ..proptest::prelude::ProptestConfig::default()
        })]

        /// Over a byte-level vocabulary a forced byte is the only allowed token, so greedy fast-forward
        /// must give exactly the slow path's reply (or error), schema-valid, for any intended reply.
        #[test]
        fn fast_forward_changes_nothing_over_a_byte_vocabulary(
            intended in proptest::prop_oneof![
                "\\PC{0,40}",
                ("[a-z ]{0,12}", "[A-Za-z .?]{0,16}", "[A-Za-z .?\"]{0,16}").prop_map(|(o, e, q)| {
                    format!(r#"{{"task_objects":["{o}"]}}|{{"task_ambiguous":{},"explanation":"{e}","clarifying_question":"{q}"}}"#, o.len() % 2 == 0)
                }),
            ],
            which in 0..3usize,
            max_tokens in 1..160usize,
            stop in proptest::option::of("[a-z\":,]{1,3}"),
        ) {
            use proptest::prelude::*;
            let (constraint, schema) = match which {
                0 => (AmbiguityVerdict::constraint(), crate::outputs::AMBIGUITY_SCHEMA),
                1 => (TaskObjects::constraint(), crate::outputs::TASK_OBJECTS_SCHEMA),
                _ => (crate::decoding::Constraint::Regex("(ab|cd)+x[0-9]{2}".into()), ""),
            };
            // A `|`-joined intent holds one reply of each schema's shape: take the one for this schema.
            let part = if which == 1 { 0 } else { 1 };
            let intended = intended.split('|').nth(part).unwrap_or(&intended).to_owned();
            let mut request = request().with_constraint(constraint).with_max_tokens(max_tokens);
            if let Some(stop) = stop {
                request = request.with_stop([stop]);
            }
            let on = vlm(&intended).generate(&request);
            let off = vlm(&intended).with_fast_forward(false).generate(&request);
            prop_assert_eq!(format!("{on:?}"), format!("{off:?}"));
            if let Ok(reply) = on
                && reply.finish == FinishReason::Stop
                && !schema.is_empty()
            {
                let schema: serde_json::Value = serde_json::from_str(schema).unwrap();
                let value: serde_json::Value = serde_json::from_str(&reply.text).unwrap();
                prop_assert!(jsonschema::is_valid(&schema, &value), "{}", reply.text);
            }
        }
    }

    #[tokio::test]
    async fn unconstrained_reply_is_what_the_model_prefers() {
        let reply = vlm("héllo").chat(request()).await.unwrap();
        assert_eq!(reply.text, "héllo");
        assert_eq!(reply.finish, FinishReason::Stop);
        assert_eq!(reply.generated_tokens, Some("héllo".len()));
        assert_eq!(reply.logprobs, None);
    }

    #[tokio::test]
    async fn a_schema_breaking_intent_still_comes_out_valid() {
        let request = request().with_constraint(TaskObjects::constraint());
        let reply = vlm("I think it is the banana").chat(request).await.unwrap();
        assert_eq!(reply.finish, FinishReason::Stop);
        // The intended text cannot be followed; the reply is still of the schema.
        assert_eq!(
            TaskObjects::from_model_text(&reply.text).unwrap(),
            TaskObjects::new([""])
        );
    }

    #[tokio::test]
    async fn a_valid_intent_passes_the_constraint_unchanged() {
        let intended = r#"{"task_objects":["red block","bowl"]}"#;
        let request = request().with_constraint(TaskObjects::constraint());
        let reply = vlm(intended).chat(request).await.unwrap();
        assert_eq!(reply.text, intended);
        assert_eq!(
            TaskObjects::from_model_text(&reply.text).unwrap(),
            TaskObjects::new(["red block", "bowl"])
        );
    }

    #[tokio::test]
    async fn regex_constraint_and_point_syntax() {
        let intended = r#"<point x="61.5" y="40.6" alt="cup">cup</point>"#;
        let request = request().with_constraint(crate::pointing::point_constraint());
        let reply = vlm(intended).chat(request).await.unwrap();
        assert_eq!(reply.text, intended);
        let request = ChatRequest::new(vec![Message::user("x")])
            .with_constraint(crate::pointing::point_constraint());
        let reply = vlm("nothing here").chat(request).await.unwrap();
        crate::pointing::parse_points(&reply.text).unwrap();
    }

    #[tokio::test]
    async fn token_limit() {
        let reply = vlm("abcdef")
            .chat(request().with_max_tokens(3))
            .await
            .unwrap();
        assert_eq!(reply.text, "abc");
        assert_eq!(reply.finish, FinishReason::Length);
        let err = vlm(r#"{"task_objects":["a"]}"#)
            .chat(
                request()
                    .with_constraint(TaskObjects::constraint())
                    .with_max_tokens(5),
            )
            .await
            .unwrap_err();
        match err {
            Error::Truncated {
                max_tokens,
                partial,
            } => {
                assert_eq!(max_tokens, 5);
                assert_eq!(partial, "{\"tas");
            }
            other => panic!("{other}"),
        }
    }

    #[tokio::test]
    async fn complete_constrained_text_at_the_limit_is_not_truncated() {
        // `[0-9]+` is complete after one digit but could go on.
        let request = request()
            .with_constraint(crate::decoding::Constraint::Regex("[0-9]+".into()))
            .with_max_tokens(2);
        let reply = vlm("12345").chat(request).await.unwrap();
        assert_eq!(reply.text, "12");
        assert_eq!(reply.finish, FinishReason::Length);
    }

    #[tokio::test]
    async fn a_token_limit_that_fits_a_completion_always_ends_complete() {
        // The intended reply would overrun the limit inside the string; the guide's budget closes it in
        // time. The shortest completion, `{"task_objects":[]}`, is 19 bytes.
        let long = r#"{"task_objects":["a very long name that goes on and on and on"]}"#;
        for max_tokens in [19, 20, 25, 30, 40, 64] {
            let reply = vlm(long)
                .chat(
                    request()
                        .with_constraint(TaskObjects::constraint())
                        .with_max_tokens(max_tokens),
                )
                .await
                .unwrap_or_else(|e| panic!("limit {max_tokens}: {e}"));
            assert!(reply.generated_tokens.unwrap() <= max_tokens);
            let objects = TaskObjects::from_model_text(&reply.text)
                .unwrap_or_else(|e| panic!("limit {max_tokens}: {e}"));
            assert!(
                reply.text.starts_with(r#"{"task_objects":["#),
                "{}",
                reply.text
            );
            if max_tokens == 64 {
                assert_eq!(reply.text, long);
            } else {
                assert!(objects.task_objects.len() <= 1, "{objects:?}");
            }
        }
    }

    #[tokio::test]
    async fn stop_strings_end_the_reply_and_are_left_out() {
        let reply = vlm("one. two. three.")
            .chat(request().with_stop([". t", "zzz"]))
            .await
            .unwrap();
        assert_eq!(reply.text, "one");
        assert_eq!(reply.finish, FinishReason::StopString);
        assert_eq!(reply.generated_tokens, Some(6));
    }

    #[tokio::test]
    async fn top_logprobs_are_of_the_raw_distribution() {
        let reply = vlm("ab")
            .chat(request().with_top_logprobs(3))
            .await
            .unwrap();
        let steps = reply.logprobs.unwrap();
        assert_eq!(steps.len(), 2);
        assert_eq!(steps[0].chosen.token, "a");
        assert_eq!(steps[0].top.len(), 3);
        assert_eq!(steps[0].top[0].token, "a");
        assert_eq!(steps[0].chosen.logprob, steps[0].top[0].logprob);
        // The other two are tied at 0 and ordered by id (byte 0, byte 1).
        assert_eq!(steps[0].top[1].token, "\0");
        assert_eq!(steps[0].top[2].token, "\u{1}");
        // p(a) = e^10 / (e^10 + e^0 · 256) under the 257-entry vocabulary.
        let expected = 10.0 - (10f64.exp() + 256.0).ln();
        assert!((f64::from(steps[0].top[0].logprob) - expected).abs() < 1e-4);
        let total: f32 = steps[1].top.iter().map(|t| t.logprob.exp()).sum();
        assert!(total <= 1.0 + 1e-5);
        // The widest request allowed: `a`, then the ties in id order, bytes 0–18.
        let wide = vlm("ab")
            .chat(request().with_top_logprobs(ChatRequest::MAX_TOP_LOGPROBS))
            .await
            .unwrap()
            .logprobs
            .unwrap();
        assert_eq!(wide[0].top.len(), 20);
        assert_eq!(wide[0].top[..3], steps[0].top[..]);
        assert_eq!(wide[0].top[19].token, "\u{12}");
    }

    #[tokio::test]
    async fn seeded_sampling_is_reproducible() {
        let sampled = |seed| {
            request().with_sampling(Sampling::Temperature {
                temperature: 5.0,
                top_p: 1.0,
                seed,
            })
        };
        let a = vlm("abcdefgh")
            .chat(sampled(1).with_max_tokens(8))
            .await
            .unwrap();
        let b = vlm("abcdefgh")
            .chat(sampled(1).with_max_tokens(8))
            .await
            .unwrap();
        assert_eq!(a.text, b.text);
        let mut differs = false;
        for seed in 2..10 {
            let c = vlm("abcdefgh")
                .chat(sampled(seed).with_max_tokens(8))
                .await
                .unwrap();
            differs |= c.text != a.text;
        }
        assert!(
            differs,
            "different seeds give different samples at temperature 5"
        );
    }

    #[tokio::test]
    async fn capabilities_are_checked_up_front() {
        let image = Arc::new(Observation::new(image::RgbImage::new(2, 2)).unwrap());
        let mut text_only = Parrot::new("x");
        text_only.capabilities = Capabilities::default();
        let vlm = LocalVlm::new(Arc::new(text_only));
        let with_image = ChatRequest::new(vec![Message::user_with_image(image, "look")]);
        assert!(matches!(
            vlm.chat(with_image).await.unwrap_err(),
            Error::Unsupported { .. }
        ));
        assert!(matches!(
            vlm.chat(request().with_top_logprobs(1)).await.unwrap_err(),
            Error::Unsupported { .. }
        ));
        let caps = vlm.capabilities();
        assert!(caps.json_schema && caps.regex && !caps.images);
    }

    #[tokio::test]
    async fn bad_settings_are_invalid_requests() {
        let v = vlm("x");
        for bad in [
            request().with_sampling(Sampling::Temperature {
                temperature: 0.0,
                top_p: 1.0,
                seed: 0,
            }),
            request().with_sampling(Sampling::Temperature {
                temperature: 1.0,
                top_p: 0.0,
                seed: 0,
            }),
            request().with_stop([""]),
            request().with_max_tokens(0),
            request().with_top_logprobs(0),
            request().with_top_logprobs(ChatRequest::MAX_TOP_LOGPROBS + 1),
            ChatRequest::new(Vec::new()),
        ] {
            assert!(matches!(
                v.chat(bad).await.unwrap_err(),
                Error::InvalidRequest { .. }
            ));
        }
    }

    #[test]
    fn a_short_logit_vector_is_a_model_error() {
        let mut parrot = Parrot::new("x");
        parrot.logits_len = 10;
        let err = LocalVlm::new(Arc::new(parrot))
            .generate(&request())
            .unwrap_err();
        assert!(matches!(err, Error::Model { .. }), "{err}");
    }

    #[test]
    fn invalid_utf8_is_decoded_lossily_at_the_end_only() {
        let mut parrot = Parrot::new("");
        // "é" split over two tokens is fine; a lone 0xff is not UTF-8.
        parrot.reply = vec![0xc3, 0xa9, 0xff, b'a'].into();
        let reply = LocalVlm::new(Arc::new(parrot))
            .generate(&request())
            .unwrap();
        assert_eq!(reply.text, "é\u{fffd}a");
        assert_eq!(reply.generated_tokens, Some(4));
    }

    #[tokio::test]
    async fn a_crashing_model_is_a_model_error_not_a_crash() {
        let err = vlm("PANIC").chat(request()).await.unwrap_err();
        assert!(
            matches!(
                &err,
                Error::Model {
                    backend: "local",
                    source: Some(_),
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn runs_without_a_tokio_runtime() {
        let v = vlm("ok");
        let reply = v.generate(&request()).unwrap();
        assert_eq!(reply.text, "ok");
        assert_eq!(v.name(), "parrot");
        assert_eq!(v.with_name("renamed").name(), "renamed");
    }

    #[test]
    fn top_k_matches_a_full_sort() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..50 {
            // Few distinct values, so ties are common; some NaN and -inf.
            let logits: Vec<f32> = (0..300)
                .map(|_| match rng.random_range(0..12) {
                    0 => f32::NAN,
                    1 => f32::NEG_INFINITY,
                    v => v as f32,
                })
                .collect();
            for k in [0, 1, 3, 10, 64] {
                let mut small = Vec::new();
                top_k(&logits, k, &mut small);
                let mut all: Vec<u32> = (0..300u32)
                    .filter(|&i| !logits[i as usize].is_nan())
                    .collect();
                all.sort_by(|a, b| {
                    logits[*b as usize]
                        .total_cmp(&logits[*a as usize])
                        .then(a.cmp(b))
                });
                all.truncate(k);
                assert_eq!(small, all, "k = {k}");
            }
        }
    }

    #[test]
    fn log_sum_exp_ignores_masked_entries() {
        assert_eq!(log_sum_exp(&[f32::NEG_INFINITY; 3]), f32::NEG_INFINITY);
        let v = log_sum_exp(&[0.0, 0.0, f32::NEG_INFINITY, f32::NAN]);
        assert!((v - 2f32.ln()).abs() < 1e-6);
    }
}
