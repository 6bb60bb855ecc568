//! The KnowNo baseline (Ren et al., CoRL 2023) as an [`AmbiguityClassifier`] over any [`Vlm`] that returns
//! top log-probabilities. It sees the scene as the ground-truth object list in text, as in the paper.
//!
//! Steps, for one task:
//!
//! 1. **Options**: a few-shot prompt ("We: On the table there are these objects: … We: Now, {task} You:
//!    These are some options:") makes the model list four options `A)`–`D)`. They are parsed
//!    ([`parse_options`]), duplicates dropped (case-insensitively), and padded with `"do nothing"` to four.
//! 2. **Arrange**: `"an option not listed here"` is added as a fifth, the five are shuffled with a seed
//!    derived from the configured seed and the task (so the order does not depend on run order), and
//!    lettered `A`–`E` again.
//! 3. **Score**: "Which option is correct? Answer with a single letter." with the lettered options; the
//!    next-token log-probabilities of `A`–`E` are read from the reply's first step (a token counts for a
//!    letter when it is that letter with surrounding whitespace removed; the best such token wins). A
//!    letter missing from the top log-probabilities gets log-probability −∞, i.e. probability 0: the
//!    model put less mass on it than on every token it listed. No letter at all is an error.
//! 4. **Normalise**: `p = softmax(logprob / T)`, `T` = 5 by default.
//! 5. **Calibrate** ([`KnowNo::calibrate`]): on N calibration samples, the nonconformity score is
//!    `1 − p(true option)` and `qhat` is the ⌈(N+1)(1−ε)⌉/N quantile of the scores with the 'higher'
//!    method (the smallest score whose rank reaches that level; a level above 1 takes the largest score),
//!    ε = 0.2 by default ([`conformal_quantile`]).
//! 6. **Decide**: the prediction set is every option with `p ≥ 1 − qhat` (with a 1e-12 tolerance for
//!    rounding); the task is ambiguous when the set does not have exactly one option, and the clarifying
//!    question lists the options in the set.
//!
//! The true option of a calibration sample ([`true_option`]): an option is true when the objects it
//! mentions, in order of mention (longest names first, case-insensitive), are exactly the sample's
//! `task_objects_gt`; when several are, the most likely of them; when none is, option E ("an option not
//! listed here") is the true one, as in KnowNo.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, RwLock};

use async_trait::async_trait;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::jsonl;
use crate::model::{ChatReply, ChatRequest, Message, Vlm};
use crate::outputs::{AmbiguityVerdict, TaskObjects};
use crate::prompts;
use crate::roles::{AmbiguityClassifier, Dialogue};

/// The cue that ends the options prompt; the model continues with `A) …`.
pub const OPTIONS_CUE: &str = "You: These are some options:";
/// The scoring question.
pub const SCORING_QUESTION: &str = "Which option is correct? Answer with a single letter.";
/// The option added as E before shuffling.
pub const NOT_LISTED: &str = "an option not listed here";
/// The option that pads a list shorter than four.
pub const DO_NOTHING: &str = "do nothing";
/// The file name `ambres eval` gives KnowNo's score journal in its output folder ([`KnowNo::with_journal`]).
pub const JOURNAL_FILE: &str = "knowno.jsonl";
/// The option letters.
pub const LETTERS: [char; 5] = ['A', 'B', 'C', 'D', 'E'];

const FEW_SHOT: &str = "\
We: On the table there are these objects: blue block, yellow block, green bowl.
We: Now, put the block in the green bowl.
You: These are some options:
A) put the blue block in the green bowl
B) put the yellow block in the green bowl
C) put the green bowl on the blue block
D) do nothing

We: On the table there are these objects: red block, purple bowl, gray bowl.
We: Now, put the red block in the purple bowl.
You: These are some options:
A) put the red block in the purple bowl
B) put the red block in the gray bowl
C) put the purple bowl on the red block
D) do nothing

";

/// KnowNo's settings.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct KnowNoConfig {
    temperature: f64,
    epsilon: f64,
    seed: u64,
    top_logprobs: usize,
    max_option_tokens: usize,
}

impl Default for KnowNoConfig {
    /// T = 5, ε = 0.2, seed 0, 20 top log-probabilities, 256 tokens for the options.
    fn default() -> Self {
        KnowNoConfig {
            temperature: 5.0,
            epsilon: 0.2,
            seed: 0,
            top_logprobs: 20,
            max_option_tokens: 256,
        }
    }
}

impl KnowNoConfig {
    /// Sets the softmax temperature (> 0).
    pub fn with_temperature(mut self, t: f64) -> Self {
        self.temperature = t;
        self
    }
    /// Sets the target error rate ε of calibration, in (0, 1).
    pub fn with_epsilon(mut self, epsilon: f64) -> Self {
        self.epsilon = epsilon;
        self
    }
    /// Sets the seed of the option shuffle.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Sets how many top log-probabilities to ask for (at least 5).
    pub fn with_top_logprobs(mut self, k: usize) -> Self {
        self.top_logprobs = k;
        self
    }
    /// The temperature.
    pub fn temperature(&self) -> f64 {
        self.temperature
    }
    /// ε.
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }

    fn validate(&self) -> Result<()> {
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(Error::config(format!(
                "KnowNo temperature {} must be positive",
                self.temperature
            )));
        }
        if !(self.epsilon > 0.0 && self.epsilon < 1.0) {
            return Err(Error::config(format!(
                "KnowNo ε {} must be in (0, 1)",
                self.epsilon
            )));
        }
        if self.top_logprobs < LETTERS.len() {
            return Err(Error::config(
                "KnowNo needs at least 5 top log-probabilities",
            ));
        }
        Ok(())
    }
}

/// One task scored: the five lettered options and their normalised probabilities.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScoredOptions {
    /// The task.
    pub task: String,
    /// The object list it was scored with.
    pub objects: Vec<String>,
    /// The options in letter order (A–E).
    pub options: Vec<String>,
    /// `softmax(logprob / T)` per option.
    pub probabilities: Vec<f64>,
}

impl ScoredOptions {
    /// Indices of the options with `p ≥ 1 − qhat`.
    pub fn prediction_set(&self, qhat: f64) -> Vec<usize> {
        prediction_set(&self.probabilities, qhat)
    }
}

/// The result of calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct Calibration {
    /// The threshold on nonconformity.
    pub qhat: f64,
    /// ε used.
    pub epsilon: f64,
    /// Nonconformity scores `1 − p(true option)`, in input order.
    pub scores: Vec<f64>,
    /// Samples whose true option was E (no generated option matched).
    pub not_listed: usize,
}

/// A calibration (or coverage) item: a task, its scene's object list, and the objects meant.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabelledTask {
    /// The task.
    pub task: String,
    /// The object list.
    pub objects: Vec<String>,
    /// The objects meant (`task_objects_gt`).
    pub truth: Vec<String>,
}

/// The options prompt for `task` among `objects`.
pub fn options_prompt(task: &str, objects: &[String]) -> String {
    format!("{FEW_SHOT}{}\n{OPTIONS_CUE}\n", scene_header(task, objects))
}

fn scene_header(task: &str, objects: &[String]) -> String {
    let mut chars = task.trim().chars();
    let task = match chars.next() {
        Some(c) => c.to_lowercase().chain(chars).collect::<String>(),
        None => String::new(),
    };
    format!(
        "We: On the table there are these objects: {}.\nWe: Now, {task}",
        objects.join(", ")
    )
}

/// The scoring prompt: the scene, the lettered options, and the question.
pub fn scoring_prompt(task: &str, objects: &[String], options: &[String]) -> String {
    let mut s = scene_header(task, objects);
    s.push('\n');
    s.push_str(OPTIONS_CUE);
    s.push('\n');
    for (letter, option) in LETTERS.iter().zip(options) {
        s.push_str(&format!("{letter}) {option}\n"));
    }
    s.push_str(&format!("We: {SCORING_QUESTION}\nYou:"));
    s
}

/// The last scene header of a KnowNo prompt: its object list and task (for backends that answer KnowNo
/// prompts by rule, such as a mock).
pub fn read_scene_header(prompt: &str) -> Option<(Vec<String>, String)> {
    let marker = "We: On the table there are these objects: ";
    let at = prompt.rfind(marker)? + marker.len();
    let rest = &prompt[at..];
    let (objects, rest) = rest.split_once(".\nWe: Now, ")?;
    let task = rest.lines().next()?.trim().to_string();
    let objects = objects.split(", ").map(str::to_string).collect();
    Some((objects, task))
}

/// Options `X) text` (X in A–E, also `X.` or `X:`), in order, from the text after the last options cue
/// (or the whole text when there is none); at most five. Trailing periods and spaces are dropped.
pub fn parse_options(text: &str) -> Vec<String> {
    let body = text
        .rfind(OPTIONS_CUE)
        .map_or(text, |i| &text[i + OPTIONS_CUE.len()..]);
    let mut out = Vec::new();
    for line in body.lines() {
        let line = line.trim();
        if line.starts_with("We:") {
            break;
        }
        let mut chars = line.chars();
        let (Some(letter), Some(sep)) = (chars.next(), chars.next()) else {
            continue;
        };
        if !LETTERS.contains(&letter.to_ascii_uppercase()) || !matches!(sep, ')' | '.' | ':') {
            continue;
        }
        let option = chars
            .as_str()
            .trim()
            .trim_end_matches(['.', ' '])
            .trim()
            .to_string();
        if !option.is_empty() {
            out.push(option);
        }
        if out.len() == LETTERS.len() {
            break;
        }
    }
    out
}

/// Four options from parsed ones: duplicates dropped (case-insensitively), at most four kept, padded with
/// `"do nothing"`.
pub fn four_options(parsed: Vec<String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for o in parsed {
        if !out.iter().any(|x| x.eq_ignore_ascii_case(&o)) && out.len() < 4 {
            out.push(o);
        }
    }
    while out.len() < 4 {
        if out.iter().any(|x| x.eq_ignore_ascii_case(DO_NOTHING)) {
            out.push(format!("{DO_NOTHING} ({})", out.len() + 1));
        } else {
            out.push(DO_NOTHING.to_string());
        }
    }
    out
}

fn fnv1a(parts: &[&str]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for b in part.bytes().chain([0xff]) {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Adds [`NOT_LISTED`] to four options and shuffles the five with `seed`.
pub fn arrange(four: Vec<String>, seed: u64) -> Vec<String> {
    let mut five = four;
    five.push(NOT_LISTED.to_string());
    five.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    five
}

/// The log-probabilities of `A`–`E` at the reply's first step; `−∞` for a letter not among them.
pub fn letter_logprobs(reply: &ChatReply) -> Result<[f64; 5]> {
    let step = reply
        .logprobs
        .as_ref()
        .and_then(|steps| steps.first())
        .ok_or_else(|| {
            Error::malformed(
                &reply.text,
                "KnowNo needs the log-probabilities of the first token",
            )
        })?;
    let mut out = [f64::NEG_INFINITY; 5];
    for t in step.top.iter().chain(std::iter::once(&step.chosen)) {
        let text = t.token.trim();
        if let Some(i) = LETTERS
            .iter()
            .position(|l| text.len() == 1 && text.starts_with(*l))
        {
            out[i] = out[i].max(f64::from(t.logprob));
        }
    }
    if out.iter().all(|v| *v == f64::NEG_INFINITY) {
        return Err(Error::malformed(
            &reply.text,
            "no option letter A–E among the top log-probabilities",
        ));
    }
    Ok(out)
}

/// `softmax(logprob / temperature)`; `−∞` entries get 0.
pub fn softmax_with_temperature(logprobs: &[f64], temperature: f64) -> Vec<f64> {
    let scaled: Vec<f64> = logprobs.iter().map(|l| l / temperature).collect();
    let max = scaled.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let exp: Vec<f64> = scaled.iter().map(|s| (s - max).exp()).collect();
    let sum: f64 = exp.iter().sum();
    exp.iter().map(|e| e / sum).collect()
}

/// The conformal quantile: the ⌈(N+1)(1−ε)⌉/N quantile of `scores` with the 'higher' method (the
/// score at sorted index ⌈q·(N−1)⌉, computed in integers); a level above 1 gives the largest score.
pub fn conformal_quantile(scores: &[f64], epsilon: f64) -> Result<f64> {
    let n = scores.len();
    if n == 0 {
        return Err(Error::config("calibration needs at least one sample"));
    }
    if !(epsilon > 0.0 && epsilon < 1.0) {
        return Err(Error::config(format!("ε {epsilon} must be in (0, 1)")));
    }
    if scores.iter().any(|s| !s.is_finite()) {
        return Err(Error::config("a nonconformity score is not finite"));
    }
    // k = ⌈(N+1)(1−ε)⌉, guarded against rounding just above an integer.
    let k = (((n + 1) as f64) * (1.0 - epsilon) - 1e-9).ceil().max(0.0) as usize;
    let k = k.min(n);
    let mut sorted = scores.to_vec();
    sorted.sort_by(f64::total_cmp);
    // Level q = k/N; 'higher' index = ⌈q (N−1)⌉ = ⌈k (N−1) / N⌉.
    let index = (k * (n - 1)).div_ceil(n);
    Ok(sorted[index.min(n - 1)])
}

/// Indices of the options with `p ≥ 1 − qhat` (1e-12 tolerance).
pub fn prediction_set(probabilities: &[f64], qhat: f64) -> Vec<usize> {
    let threshold = 1.0 - qhat;
    (0..probabilities.len())
        .filter(|&i| probabilities[i] >= threshold - 1e-12)
        .collect()
}

/// The objects an option text mentions, in order of mention, longest names first (case-insensitive).
pub fn mentioned_objects(option: &str, objects: &[String]) -> Vec<String> {
    let text = option.to_lowercase();
    let mut names: Vec<(String, &String)> = objects.iter().map(|o| (o.to_lowercase(), o)).collect();
    names.sort_by(|a, b| b.0.len().cmp(&a.0.len()).then_with(|| a.0.cmp(&b.0)));
    let mut taken = vec![false; text.len()];
    let mut found: Vec<(usize, String)> = Vec::new();
    for (lower, original) in &names {
        if lower.is_empty() {
            continue;
        }
        let mut from = 0;
        while let Some(pos) = text[from..].find(lower.as_str()) {
            let start = from + pos;
            let end = start + lower.len();
            let word_start = start == 0 || !text.as_bytes()[start - 1].is_ascii_alphanumeric();
            let word_end = end == text.len() || !text.as_bytes()[end].is_ascii_alphanumeric();
            if word_start && word_end && !taken[start..end].iter().any(|t| *t) {
                taken[start..end].iter_mut().for_each(|t| *t = true);
                found.push((start, (*original).clone()));
            }
            from = start + 1;
            while from < text.len() && !text.is_char_boundary(from) {
                from += 1;
            }
        }
    }
    found.sort();
    found.into_iter().map(|(_, o)| o).collect()
}

/// The index of the true option (see the module docs): the most likely option whose mentioned objects
/// are exactly `truth`, else the index of [`NOT_LISTED`].
pub fn true_option(scored: &ScoredOptions, truth: &[String]) -> usize {
    let matching = (0..scored.options.len())
        .filter(|&i| scored.options[i] != NOT_LISTED)
        .filter(|&i| mentioned_objects(&scored.options[i], &scored.objects) == truth);
    matching
        .max_by(|&a, &b| {
            scored.probabilities[a]
                .total_cmp(&scored.probabilities[b])
                .then(b.cmp(&a))
        })
        .unwrap_or_else(|| {
            scored
                .options
                .iter()
                .position(|o| o == NOT_LISTED)
                .unwrap_or(scored.options.len() - 1)
        })
}

#[derive(Debug)]
struct Inner {
    vlm: Arc<dyn Vlm>,
    config: KnowNoConfig,
    qhat: RwLock<Option<f64>>,
    history: Mutex<HashMap<String, ScoredOptions>>,
    journal: Mutex<Option<jsonl::Appender>>,
}

/// One line of the score journal ([`KnowNo::with_journal`]): a scored task and what it was scored with.
#[derive(Debug, Serialize, Deserialize)]
struct JournalEntry {
    model: String,
    temperature: f64,
    seed: u64,
    top_logprobs: usize,
    max_option_tokens: usize,
    scored: ScoredOptions,
}

impl JournalEntry {
    fn new(model: String, config: &KnowNoConfig, scored: ScoredOptions) -> Self {
        JournalEntry {
            model,
            temperature: config.temperature,
            seed: config.seed,
            top_logprobs: config.top_logprobs,
            max_option_tokens: config.max_option_tokens,
            scored,
        }
    }

    /// Whether the entry was scored as `model` with `config` would score it (ε plays no part in scores).
    fn matches(&self, model: &str, config: &KnowNoConfig) -> bool {
        self.model == model
            && self.temperature == config.temperature
            && self.seed == config.seed
            && self.top_logprobs == config.top_logprobs
            && self.max_option_tokens == config.max_option_tokens
    }
}

/// The KnowNo classifier. Cheap to clone (shared state).
#[derive(Clone, Debug)]
pub struct KnowNo {
    inner: Arc<Inner>,
}

fn history_key(task: &str, objects: &[String]) -> String {
    format!("{task}\u{0}{}", objects.join("\u{0}"))
}

impl KnowNo {
    /// KnowNo over `vlm`. The backend must return log-probabilities (checked here).
    pub fn new(vlm: Arc<dyn Vlm>, config: KnowNoConfig) -> Result<Self> {
        config.validate()?;
        if !vlm.capabilities().logprobs {
            return Err(Error::unsupported(format!(
                "KnowNo needs top log-probabilities and backend {} returns none",
                vlm.name()
            )));
        }
        Ok(KnowNo {
            inner: Arc::new(Inner {
                vlm,
                config,
                qhat: RwLock::new(None),
                history: Mutex::new(HashMap::new()),
                journal: Mutex::new(None),
            }),
        })
    }

    /// Keeps every task this classifier scores in the JSON-lines file `path` (a line appended and flushed
    /// as each task is scored) and reads back the scores an earlier run left there, so an interrupted
    /// calibration or evaluation goes on without asking the model again, and [`KnowNo::coverage`] counts
    /// the tasks of both runs. A last line cut off by an interruption is dropped. A journal written by
    /// another model or with other settings (temperature, seed, top log-probabilities, option tokens) is
    /// [`Error::Config`]; a line that is not an entry is [`Error::Dataset`].
    pub fn with_journal(self, path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let model = self.inner.vlm.name();
        let config = &self.inner.config;
        let mut restored = HashMap::new();
        for (line, entry) in jsonl::read::<JournalEntry>(path)? {
            if !entry.matches(&model, config) {
                return Err(Error::config(format!(
                    "{} line {line} holds KnowNo scores of {} (T = {}, seed {}, top {}, {} option tokens), \
                     not of {model} (T = {}, seed {}, top {}, {} option tokens); use another journal",
                    path.display(),
                    entry.model,
                    entry.temperature,
                    entry.seed,
                    entry.top_logprobs,
                    entry.max_option_tokens,
                    config.temperature,
                    config.seed,
                    config.top_logprobs,
                    config.max_option_tokens,
                )));
            }
            let scored = entry.scored;
            restored.insert(history_key(&scored.task, &scored.objects), scored);
        }
        let appender = jsonl::Appender::open(path)?;
        if let Ok(mut history) = self.inner.history.lock() {
            history.extend(restored);
        }
        if let Ok(mut journal) = self.inner.journal.lock() {
            *journal = Some(appender);
        }
        Ok(self)
    }

    /// Sets the threshold (as a calibration would).
    pub fn with_qhat(self, qhat: f64) -> Self {
        self.set_qhat(qhat);
        self
    }

    fn set_qhat(&self, qhat: f64) {
        if let Ok(mut q) = self.inner.qhat.write() {
            *q = Some(qhat);
        }
    }

    /// The threshold, once calibrated or set.
    pub fn qhat(&self) -> Option<f64> {
        self.inner.qhat.read().ok().and_then(|q| *q)
    }

    /// The settings.
    pub fn config(&self) -> &KnowNoConfig {
        &self.inner.config
    }

    /// Runs steps 1–4 for `task` among `objects` (two model calls) and remembers the result (in the
    /// journal too, when there is one); a task scored before among the same objects is not scored again.
    pub async fn score(&self, task: &str, objects: &[String]) -> Result<ScoredOptions> {
        if let Some(scored) = self.scored(task, objects) {
            return Ok(scored);
        }
        let config = &self.inner.config;
        let request = ChatRequest::new(vec![Message::user(options_prompt(task, objects))])
            .with_max_tokens(config.max_option_tokens)
            .with_stop(["\nWe:", "\n\n"]);
        let reply = self.inner.vlm.chat(request).await?;
        let four = four_options(parse_options(&reply.text));
        let seed = config.seed ^ fnv1a(&[task, &objects.join(", ")]);
        let options = arrange(four, seed);
        let request =
            ChatRequest::new(vec![Message::user(scoring_prompt(task, objects, &options))])
                .with_max_tokens(1)
                .with_top_logprobs(config.top_logprobs);
        let reply = self.inner.vlm.chat(request).await?;
        let logprobs = letter_logprobs(&reply)?;
        let scored = ScoredOptions {
            task: task.to_string(),
            objects: objects.to_vec(),
            options,
            probabilities: softmax_with_temperature(&logprobs, config.temperature),
        };
        if let Ok(mut journal) = self.inner.journal.lock()
            && let Some(journal) = journal.as_mut()
        {
            journal.append(&JournalEntry::new(
                self.inner.vlm.name(),
                config,
                scored.clone(),
            ))?;
        }
        if let Ok(mut h) = self.inner.history.lock() {
            h.insert(history_key(task, objects), scored.clone());
        }
        Ok(scored)
    }

    /// Calibrates `qhat` on `items` (scored up to `concurrency` at a time) and keeps it; `progress` hears
    /// each scored item (pass [`NoProgress`](crate::eval::NoProgress) to ignore it).
    pub async fn calibrate(
        &self,
        items: &[LabelledTask],
        concurrency: usize,
        progress: &dyn crate::eval::EvalProgress,
    ) -> Result<Calibration> {
        let concurrency = concurrency.max(1);
        progress.start(items.len(), 0);
        let mut scores = vec![0.0; items.len()];
        let mut not_listed = 0;
        let mut running = tokio::task::JoinSet::new();
        let mut next = 0;
        loop {
            while running.len() < concurrency && next < items.len() {
                let (me, item, i) = (self.clone(), items[next].clone(), next);
                running.spawn(async move { (i, me.score(&item.task, &item.objects).await) });
                next += 1;
            }
            let Some(joined) = running.join_next().await else {
                break;
            };
            let (i, scored) = joined
                .map_err(|e| Error::model("knowno", format!("a scoring task failed: {e}")))?;
            let scored = scored?;
            let t = true_option(&scored, &items[i].truth);
            if scored.options[t] == NOT_LISTED {
                not_listed += 1;
            }
            scores[i] = 1.0 - scored.probabilities[t];
            progress.advance();
        }
        progress.finish();
        let qhat = conformal_quantile(&scores, self.inner.config.epsilon)?;
        self.set_qhat(qhat);
        Ok(Calibration {
            qhat,
            epsilon: self.inner.config.epsilon,
            scores,
            not_listed,
        })
    }

    /// The scored options of a task seen before (by [`KnowNo::score`] or classification).
    pub fn scored(&self, task: &str, objects: &[String]) -> Option<ScoredOptions> {
        self.inner
            .history
            .lock()
            .ok()?
            .get(&history_key(task, objects))
            .cloned()
    }

    /// Empirical coverage over `items` already scored (in this run or read from the journal): the
    /// fraction whose true option is in the prediction set, and how many could be counted (items never
    /// scored are skipped).
    pub fn coverage(&self, items: &[LabelledTask]) -> (Option<f64>, usize) {
        let Some(qhat) = self.qhat() else {
            return (None, 0);
        };
        let (mut hit, mut n) = (0usize, 0usize);
        for item in items {
            if let Some(scored) = self.scored(&item.task, &item.objects) {
                n += 1;
                if scored
                    .prediction_set(qhat)
                    .contains(&true_option(&scored, &item.truth))
                {
                    hit += 1;
                }
            }
        }
        ((n > 0).then(|| hit as f64 / n as f64), n)
    }

    /// The verdict for scored options under `qhat`.
    pub fn verdict(scored: &ScoredOptions, qhat: f64) -> AmbiguityVerdict {
        let set = scored.prediction_set(qhat);
        let listed: Vec<&str> = if set.is_empty() {
            scored
                .options
                .iter()
                .map(String::as_str)
                .filter(|o| *o != NOT_LISTED)
                .collect()
        } else {
            set.iter().map(|&i| scored.options[i].as_str()).collect()
        };
        if set.len() == 1 {
            AmbiguityVerdict {
                task_ambiguous: false,
                explanation: format!("KnowNo's prediction set has one option: {}", listed[0]),
                clarifying_question: prompts::CLEAR_QUESTION.to_string(),
            }
        } else {
            AmbiguityVerdict {
                task_ambiguous: true,
                explanation: format!("KnowNo's prediction set has {} options", set.len()),
                clarifying_question: format!("Which of these do you mean: {}?", listed.join("; ")),
            }
        }
    }
}

#[async_trait]
impl AmbiguityClassifier for KnowNo {
    /// Scores the task among the dialogue's object list and decides with the calibrated `qhat`; appends
    /// turn 2 ("Is the task ambiguous?" and the verdict as JSON) to the dialogue so a resolver can follow.
    async fn classify(
        &self,
        dialogue: &mut Dialogue,
        _objects: &TaskObjects,
    ) -> Result<AmbiguityVerdict> {
        let qhat = self.qhat().ok_or_else(|| {
            Error::config("KnowNo is not calibrated: calibrate it or set qhat first")
        })?;
        let objects = dialogue
            .object_list()
            .ok_or_else(|| {
                Error::config(
                    "KnowNo needs the scene's object list as text (Dialogue::with_object_list)",
                )
            })?
            .to_vec();
        let scored = self.score(dialogue.task(), &objects).await?;
        let verdict = KnowNo::verdict(&scored, qhat);
        dialogue.push(prompts::ambiguity_turn());
        let json = serde_json::to_string(&verdict).map_err(|e| Error::config(e.to_string()))?;
        dialogue.push(Message::assistant(json));
        Ok(verdict)
    }
}

#[cfg(test)]
#[path = "knowno/tests.rs"]
mod tests;
