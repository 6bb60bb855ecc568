//! The candle backend on a real model: SmolLM2-135M-Instruct (Q4_1 GGUF, byte-level BPE, ChatML), and its
//! parity with the llama.cpp backend on the same file.

use std::sync::OnceLock;

use ambres_candle::{CandleBuilder, CandleModel};
use ambres_core::Error;
use ambres_core::model::{ChatRequest, FinishReason, Message, TokenModel, TokenSession};
use ambres_core::outputs::{AMBIGUITY_SCHEMA, AmbiguityVerdict, SchemaOutput, TaskObjects};
use ambres_core::prompts;
use ambres_llama_cpp::{FlashAttention, KvCache, LlamaCppBuilder, LlamaCppModel};
use ambres_test_support::require_fixture;

mod common;

const SMOLLM2: &str = "models/SmolLM2-135M-Instruct.Q4_1.gguf";

/// llama.cpp's built-in ChatML rendering (what its template path produces for SmolLM2's template, which it
/// recognises as ChatML): no default system prompt. Used to give both backends the same prompt.
const LLAMA_CPP_CHATML: &str = "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>\n' }}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}";

fn candle() -> Option<CandleModel> {
    static MODEL: OnceLock<CandleModel> = OnceLock::new();
    let path = ambres_test_support::fixture(SMOLLM2)?;
    Some(
        MODEL
            .get_or_init(|| {
                CandleBuilder::new(path)
                    .with_chat_template(LLAMA_CPP_CHATML)
                    .with_cut_kv_cache(true)
                    .build()
                    .unwrap()
            })
            .clone(),
    )
}

fn llama() -> Option<LlamaCppModel> {
    static MODEL: OnceLock<LlamaCppModel> = OnceLock::new();
    let path = ambres_test_support::fixture(SMOLLM2)?;
    Some(
        MODEL
            .get_or_init(|| {
                // One thread: llama.cpp's workers spin at a barrier after every operation, and on a
                // shared machine a descheduled one stalls the rest (the parity bench measured 12x).
                LlamaCppBuilder::new(path)
                    .with_threads(1)
                    .with_context_size(2048)
                    .with_kv_cache(KvCache::F32)
                    .with_flash_attention(FlashAttention::Disabled)
                    .build()
                    .unwrap()
            })
            .clone(),
    )
}

fn argmax(values: &[f32]) -> usize {
    (0..values.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
        .unwrap()
}

fn top_k(values: &[f32], k: usize) -> Vec<usize> {
    let mut ids: Vec<usize> = (0..values.len()).collect();
    ids.sort_by(|&a, &b| values[b].total_cmp(&values[a]).then(a.cmp(&b)));
    ids.truncate(k);
    ids
}

#[test]
fn loads_with_the_ggufs_own_template_and_tokenizer() {
    let path = require_fixture!(SMOLLM2);
    let model = CandleBuilder::new(path).build().unwrap();
    assert_eq!(model.name(), "candle:Smollm2 135M 8k Lc100K Mix1 Ep2");
    assert_eq!(
        model.render_prompt(&[Message::user("Hi")]).unwrap(),
        "<|im_start|>system\nYou are a helpful AI assistant named SmolLM, trained by Hugging Face<|im_end|>\n\
         <|im_start|>user\nHi<|im_end|>\n<|im_start|>assistant\n",
        "the Jinja template from the GGUF, with its default system prompt"
    );
    let vocab = model.vocabulary();
    assert_eq!(vocab.len(), 49_152);
    assert!(vocab.is_eos(2) && vocab.is_eos(0));
    assert_eq!(
        vocab.token_bytes(1),
        None,
        "<|im_start|> is a control token"
    );
    assert_eq!(
        model.tokenize("<|im_start|>user\n").unwrap()[0],
        1,
        "special-token text becomes its id"
    );
}

#[test]
fn tokenizer_and_vocabulary_agree_with_llama_cpp() {
    let (Some(candle), Some(llama)) = (candle(), llama()) else {
        return;
    };
    let (cv, lv) = (candle.vocabulary(), llama.vocabulary());
    assert_eq!(cv.len(), lv.len());
    for id in 0..cv.len() as u32 {
        assert_eq!(cv.token_bytes(id), lv.token_bytes(id), "token {id}");
    }
    // llama.cpp also ends generation on the FIM token `<reponame>` (4); both end on the chat's end tokens.
    assert_eq!(cv.eos_ids(), [0, 2]);
    assert!(cv.eos_ids().iter().all(|id| lv.is_eos(*id)));
    let texts = [
        "Put the red block in the blue bowl.",
        "  leading spaces, trailing spaces  ",
        "naïve café — “quotes” and emoji 🤖🧱",
        "{\"task_objects\": [\"red block\", \"blue bowl\"]}",
        "<point x=\"61.5\" y=\"40.6\" alt=\"cup\">cup</point>",
        "tabs\tand\nnewlines\r\n\n  indented",
        "数字 12345 と日本語 1000000",
        "I'm sure you'll DON'T   it's",
    ];
    for text in texts {
        assert_eq!(
            candle.tokenize(text).unwrap(),
            llama.tokenize(text),
            "{text:?}"
        );
    }
}

/// The first steps of `messages` on both backends: top-10 ids agree and the largest logit difference.
fn first_step_difference(messages: &[Message]) -> f32 {
    let (candle, llama) = (candle().unwrap(), llama().unwrap());
    let mut a = candle.start(messages).unwrap();
    let mut b = llama.start(messages).unwrap();
    let (a, b) = (a.logits().unwrap().to_vec(), b.logits().unwrap().to_vec());
    assert_eq!(a.len(), b.len());
    let (mut ta, mut tb) = (top_k(&a, 10), top_k(&b, 10));
    assert_eq!(ta[0], tb[0], "same most likely token");
    ta.sort_unstable();
    tb.sort_unstable();
    assert_eq!(ta, tb, "the same ten most likely tokens");
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

#[test]
fn first_step_logits_match_llama_cpp() {
    if candle().is_none() {
        return;
    }
    let turn1 = vec![Message::user(format!(
        "Objects on the table: red block, blue block, green bowl.\n{}",
        prompts::task_text("Put the block in the green bowl.")
    ))];
    let diff = first_step_difference(&turn1);
    eprintln!("largest first-step logit difference candle vs llama.cpp: {diff}");
    if common::same_arithmetic() {
        assert_eq!(
            diff, 0.0,
            "every float operation is ggml's: the logits are the same"
        );
    } else {
        assert!(diff < 1.0, "logits differ by {diff}");
    }
}

/// Asserts that two logit vectors are equal bit for bit.
fn assert_same_logits(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: vocabulary sizes");
    if let Some(i) = (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits()) {
        panic!(
            "{what}: logit {i} differs: candle {}, llama.cpp {}",
            a[i], b[i]
        );
    }
}

#[test]
fn sessions_keep_the_prefix_llama_cpp_keeps_and_compute_its_logits() {
    let path = require_fixture!(SMOLLM2);
    // Models of their own: the shared ones' caches hold what other tests evaluated.
    let candle = CandleBuilder::new(path.clone())
        .with_chat_template(LLAMA_CPP_CHATML)
        .with_cut_kv_cache(true)
        .build()
        .unwrap();
    let llama = LlamaCppBuilder::new(path)
        .with_threads(1)
        .with_context_size(2048)
        .with_kv_cache(KvCache::F32)
        .with_flash_attention(FlashAttention::Disabled)
        .build()
        .unwrap();
    let same = common::same_arithmetic();
    let (scene, task) = ambres_test_support::tabletop::tasks().swap_remove(7);
    let turn1 = vec![ambres_test_support::tabletop::first_message(&scene, &task)];
    // A fresh prompt (one batch), then the same prompt again: both keep all but its last token and
    // evaluate that one alone.
    for round in [1, 2] {
        let mut a = candle.start(&turn1).unwrap();
        let mut b = llama.start(&turn1).unwrap();
        let positions = b.reused_positions() + b.evaluated_positions();
        let kept = if round == 1 { 0 } else { positions - 1 };
        assert_eq!(
            (a.reused_positions(), a.evaluated_positions()),
            (kept, positions - kept),
            "prompt {round}: candle's positions kept and evaluated"
        );
        assert_eq!(b.reused_positions(), kept, "prompt {round}: llama.cpp's");
        if same {
            assert_same_logits(
                a.logits().unwrap(),
                b.logits().unwrap(),
                &format!("prompt {round}"),
            );
        }
    }
    let ground = ambres_test_support::tabletop::turn1(turn1.clone());
    let (cv, lv) = (candle.clone().into_vlm(), llama.clone().into_vlm());
    let (a1, b1) = (cv.generate(&ground).unwrap(), lv.generate(&ground).unwrap());
    if same {
        assert_eq!(a1.text(), b1.text(), "turn 1");
    }
    // Turn 2 re-tokenizes the reply: both cut the cache back where the tokens part.
    let turn2 = ambres_test_support::tabletop::turn2(turn1, a1.text());
    let messages = turn2.messages();
    let mut a = candle.start(messages).unwrap();
    let mut b = llama.start(messages).unwrap();
    if a1.text() == b1.text() {
        assert_eq!(
            (a.reused_positions(), a.evaluated_positions()),
            (b.reused_positions(), b.evaluated_positions()),
            "turn 2: positions kept and evaluated"
        );
    }
    assert!(
        a.reused_positions() > a.evaluated_positions(),
        "turn 2 keeps turn 1's prompt"
    );
    if same {
        for step in 0..8 {
            let (x, y) = (a.logits().unwrap().to_vec(), b.logits().unwrap().to_vec());
            assert_same_logits(&x, &y, &format!("turn 2, step {step}"));
            let next = argmax(&x) as u32;
            a.accept(next).unwrap();
            b.accept(next).unwrap();
        }
    }
}

/// Both backends on an F32 copy of the file, llama.cpp with an F32 KV cache and no flash attention: nothing
/// is rounded to 8 bits or to F16 on either side, so the logits must agree to float32 rounding over the
/// first greedy steps of three tasks. This is the parity of the two implementations (prompt tokens,
/// positions, rotary layout, grouped-query attention, norms, cache), which the quantized file cannot show:
/// there the 8-bit rounding of activations turns float noise into differences of up to ~1 (see
/// `common/mod.rs`).
#[test]
fn logits_match_llama_cpp_on_an_f32_copy() {
    let path = require_fixture!(SMOLLM2);
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("smollm2-f32.gguf");
    common::rewrite_gguf(&path, &copy, &|_, t| Some(t));
    let candle = CandleBuilder::new(&copy)
        .with_chat_template(LLAMA_CPP_CHATML)
        .build()
        .unwrap();
    let llama = LlamaCppBuilder::new(&copy)
        .with_threads(1)
        .with_context_size(1024)
        .with_kv_cache(KvCache::F32)
        .with_flash_attention(FlashAttention::Disabled)
        .build()
        .unwrap();
    let mut worst = 0.0f32;
    for (scene, task) in ambres_test_support::tabletop::tasks()
        .into_iter()
        .step_by(22)
    {
        let messages = vec![ambres_test_support::tabletop::first_message(&scene, &task)];
        let (diff, spread) = common::largest_step_difference(&candle, &llama, &messages, 8);
        eprintln!(
            "{task:?}: largest logit difference over 8 steps {diff} (largest |logit| {spread})"
        );
        worst = worst.max(diff);
    }
    // Measured: at most 4.6e-5 (largest |logit| about 31).
    assert!(worst < 2e-4, "logits differ by {worst}");
}

#[test]
fn greedy_ambres_turns_match_llama_cpp_on_a_subset() {
    let (Some(candle), Some(llama)) = (candle(), llama()) else {
        return;
    };
    // Both on the token-by-token path: fast-forward (on by default, on both backends) hands each the
    // canonical tokens of the fixed keys in one batch, and candle's batched evaluation is not
    // batch-invariant (it differs from its own one-token path by float noise, see the parity bench) while
    // llama.cpp's is; this test compares the two models, not the two loops.
    let candle = candle.into_vlm().with_fast_forward(false);
    let llama = llama.into_vlm().with_fast_forward(false);
    let cases = [
        (
            "red block, blue block, green bowl",
            "Put the red block in the green bowl.",
        ),
        (
            "yellow cube, yellow bowl, red bowl",
            "Move the block into the red bowl.",
        ),
    ];
    for (scene, task) in cases {
        let mut messages = vec![Message::user(format!(
            "Objects on the table: {scene}.\n{}",
            prompts::task_text(task)
        ))];
        let ground = ChatRequest::new(messages.clone())
            .with_constraint(TaskObjects::constraint())
            .with_max_tokens(48);
        let a = candle.generate(&ground).unwrap();
        let b = llama.generate(&ground).unwrap();
        assert_eq!(a.text(), b.text(), "turn 1 of {task:?}");
        messages.push(Message::assistant(a.text()));
        messages.push(prompts::ambiguity_turn());
        let verdict = ChatRequest::new(messages)
            .with_constraint(AmbiguityVerdict::constraint())
            .with_max_tokens(96);
        let a = candle.generate(&verdict).unwrap();
        let b = llama.generate(&verdict).unwrap();
        // Long free-text replies may part after many tokens (float noise between the two kernels, see the
        // parity bench); the verdict itself must agree.
        let (va, vb): (serde_json::Value, serde_json::Value) = (
            serde_json::from_str(a.text()).unwrap(),
            serde_json::from_str(b.text()).unwrap(),
        );
        assert!(jsonschema::is_valid(
            &serde_json::from_str(AMBIGUITY_SCHEMA).unwrap(),
            &va
        ));
        assert_eq!(
            va["task_ambiguous"], vb["task_ambiguous"],
            "turn 2 of {task:?}"
        );
        if common::same_arithmetic() {
            assert_eq!(
                a.text(),
                b.text(),
                "turn 2 of {task:?}, the same arithmetic"
            );
        }
    }
}

#[test]
fn greedy_generation_is_deterministic_and_stops() {
    let Some(model) = candle() else { return };
    let vlm = model.into_vlm();
    let request = ChatRequest::new(vec![Message::user(
        "What is the capital of France? Answer in one short sentence.",
    )])
    .with_max_tokens(12);
    let first = vlm.generate(&request).unwrap();
    let second = vlm.generate(&request).unwrap();
    assert_eq!(first, second);
    assert_eq!(first.text(), "The capital of France is Paris.");
    assert_eq!(first.finish(), FinishReason::Stop);
}

#[test]
fn continuing_a_kept_sequence_gives_the_same_logits_as_a_fresh_evaluation() {
    let path = require_fixture!(SMOLLM2);
    let reusing = CandleBuilder::new(path.clone()).build().unwrap();
    let fresh = CandleBuilder::new(path)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap();
    let turn1 = vec![Message::user(format!(
        "Objects: red block, blue block, green bowl.\n{}",
        prompts::task_text("Put the red block in the green bowl.")
    ))];
    let request = ChatRequest::new(turn1.clone())
        .with_constraint(TaskObjects::constraint())
        .with_max_tokens(40);
    let reply = reusing.clone().into_vlm().generate(&request).unwrap();
    let mut turn2 = turn1;
    turn2.push(Message::assistant(reply.text()));
    turn2.push(prompts::ambiguity_turn());
    let mut cached = reusing.start(&turn2).unwrap();
    let mut scratch = fresh.start(&turn2).unwrap();
    assert!(
        cached.reused_positions() > 40,
        "turn 2 continues turn 1's sequence (reused {})",
        cached.reused_positions()
    );
    assert_eq!(scratch.reused_positions(), 0);
    assert_eq!(
        cached.reused_positions() + cached.evaluated_positions(),
        scratch.evaluated_positions()
    );
    // candle's batched and one-token evaluations differ by float noise (activations are quantized to 8 bits
    // per row, so a last-bit difference can flip a rounding): up to ~0.8 on single logits of magnitude ~20,
    // far less on average (measured here: max 0.50, mean 0.12 at step 0). A wrong position or cache would move
    // logits by whole units and change the greedy tokens.
    for step in 0..6 {
        let a = cached.logits().unwrap().to_vec();
        let b = scratch.logits().unwrap().to_vec();
        let diffs: Vec<f32> = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).collect();
        let max = diffs.iter().copied().fold(0.0f32, f32::max);
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        // Measured under load: mean up to 0.26 at some steps; a wrong position or cache moves the mean by
        // whole units.
        assert!(
            max < 2.0 && mean < 0.5,
            "step {step}: logits differ by {max} (mean {mean})"
        );
        // The greedy choice must agree unless the fresh logits' top two are within the noise.
        let next = argmax(&b);
        let mut sorted = b.clone();
        sorted.sort_by(|x, y| y.total_cmp(x));
        if sorted[0] - sorted[1] > 2.0 * max {
            assert_eq!(argmax(&a), next, "step {step}: greedy choices differ");
        }
        cached.accept(next as u32).unwrap();
        scratch.accept(next as u32).unwrap();
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let path = require_fixture!(SMOLLM2);
    let model = candle().unwrap();
    let mut session = model.start(&[Message::user("Hi")]).unwrap();
    assert!(matches!(session.accept(49_152), Err(Error::Model { .. })));
    let image = std::sync::Arc::new(
        ambres_core::scene::Observation::new(image::RgbImage::new(4, 4)).unwrap(),
    );
    assert!(matches!(
        model.start(&[Message::user_with_image(image, "What?")]),
        Err(Error::Unsupported { .. })
    ));
    let small = CandleBuilder::new(path.clone())
        .with_context_size(8)
        .build()
        .unwrap();
    assert!(matches!(
        small.start(&[Message::user("a long enough message to overflow")]),
        Err(Error::Config { .. })
    ));
    assert!(matches!(
        CandleBuilder::new(path.clone()).with_batch_size(0).build(),
        Err(Error::Config { .. })
    ));
    assert!(matches!(
        CandleBuilder::new(path)
            .with_chat_template("{% if %}")
            .build(),
        Err(Error::Config { .. })
    ));
}
