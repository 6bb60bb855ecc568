//! The candle backend on a second real model: Gemma 3 270M (base; Q4_K_M GGUF from PyPI, SentencePiece
//! `tokenizer.json` and the Gemma 3 chat template from its `tokenizer_config.json`, both from npm), the AmbRes
//! dialogue on it in both backends, and its parity with the llama.cpp backend on the same file.

use std::sync::OnceLock;

use ambres_candle::{CandleBuilder, CandleModel};
use ambres_core::Error;
use ambres_core::model::{ChatRequest, LocalVlm, Message, TokenModel, TokenSession};
use ambres_core::outputs::{
    AMBIGUITY_SCHEMA, AmbiguityVerdict, SchemaOutput, TASK_OBJECTS_SCHEMA, TaskObjects,
};
use ambres_core::prompts;
use ambres_llama_cpp::{FlashAttention, KvCache, LlamaCppBuilder, LlamaCppModel};
use ambres_test_support::require_fixture;
use ambres_test_support::tabletop;

mod common;

const GEMMA3: &str = "models/gemma-3-270m-q4_k_m.gguf";
const TOKENIZER: &str = "tokenizers/gemma3/tokenizer.json";

/// One candle model per test process (loading is the slow part).
fn candle() -> Option<CandleModel> {
    static MODEL: OnceLock<CandleModel> = OnceLock::new();
    fixtures()?;
    Some(MODEL.get_or_init(|| new_candle().unwrap()).clone())
}

/// The same file through llama.cpp, with its built-in `gemma` template (the GGUF has none), which renders
/// what the Hugging Face template renders for these conversations.
fn llama() -> Option<LlamaCppModel> {
    static MODEL: OnceLock<LlamaCppModel> = OnceLock::new();
    fixtures()?;
    Some(MODEL.get_or_init(|| new_llama().unwrap()).clone())
}

/// The model and tokenizer files, when present.
fn fixtures() -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    Some((
        ambres_test_support::fixture(GEMMA3)?,
        ambres_test_support::fixture(TOKENIZER)?,
    ))
}

/// A candle model of its own (what its cache keeps depends on this test only), cutting kept sequences
/// as llama.cpp does, so that both evaluate the same positions in the same batches.
fn new_candle() -> Option<CandleModel> {
    let (model, tokenizer) = fixtures()?;
    Some(
        CandleBuilder::new(model)
            .with_tokenizer(tokenizer)
            .with_cut_kv_cache(true)
            .build()
            .expect("Gemma 3 loads with candle"),
    )
}

/// A llama.cpp model of its own, as [`llama`]'s.
fn new_llama() -> Option<LlamaCppModel> {
    let (model, _) = fixtures()?;
    Some(
        LlamaCppBuilder::new(model)
            .with_chat_template("gemma")
            .with_threads(1)
            .with_context_size(1024)
            .with_kv_cache(KvCache::F32)
            .with_flash_attention(FlashAttention::Disabled)
            .build()
            .expect("Gemma 3 loads with llama.cpp"),
    )
}

fn both() -> Option<(CandleModel, LlamaCppModel)> {
    Some((candle()?, llama()?))
}

fn assert_schema_valid(schema: &str, text: &str) {
    let schema: serde_json::Value = serde_json::from_str(schema).unwrap();
    let instance: serde_json::Value =
        serde_json::from_str(text).unwrap_or_else(|e| panic!("reply is not JSON ({e}): {text:?}"));
    assert!(
        jsonschema::is_valid(&schema, &instance),
        "{text:?} violates its schema"
    );
}

fn top_k(values: &[f32], k: usize) -> Vec<usize> {
    let mut ids: Vec<usize> = (0..values.len()).collect();
    ids.sort_by(|&a, &b| values[b].total_cmp(&values[a]).then(a.cmp(&b)));
    ids.truncate(k);
    ids
}

fn turn1(scene: &str, task: &str) -> Vec<Message> {
    vec![tabletop::first_message(scene, task)]
}

#[test]
fn loads_with_the_tokenizer_json_and_its_chat_template() {
    let Some(model) = candle() else { return };
    assert_eq!(model.name(), "candle:Gemma 3 270m");
    assert_eq!(
        model.context_size(),
        4096,
        "the default, inside the GGUF's 32,768"
    );
    assert_eq!(
        model
            .render_prompt(&[
                Message::user("  Hi  "),
                Message::assistant("Hello."),
                Message::user("Bye")
            ])
            .unwrap(),
        "<bos><start_of_turn>user\nHi<end_of_turn>\n<start_of_turn>model\nHello.<end_of_turn>\n\
         <start_of_turn>user\nBye<end_of_turn>\n<start_of_turn>model\n",
        "the Gemma 3 template from tokenizer_config.json: `model` for the assistant, trimmed contents"
    );
    let vocab = model.vocabulary();
    assert_eq!(
        vocab.len(),
        262_145,
        "tokenizer.json lists one id more than the GGUF"
    );
    assert!(vocab.is_eos(106), "<end_of_turn> ends replies");
    assert!(vocab.is_eos(1), "<eos> ends replies");
    assert_eq!(vocab.token_bytes(105), None, "<start_of_turn> is special");
    let prompt = model.tokenize("<bos><start_of_turn>user\n").unwrap();
    assert_eq!(prompt[..2], [2, 105], "special texts become their ids");
    let plain = model.encode("<start_of_turn>").unwrap();
    assert!(
        !plain.contains(&105) && vocab.decode(&plain) == b"<start_of_turn>",
        "encode reads special texts as plain text: {plain:?}"
    );
}

#[test]
fn without_a_tokenizer_json_the_sentencepiece_gguf_is_unsupported() {
    let path = require_fixture!(GEMMA3);
    let error = CandleBuilder::new(path).build().unwrap_err();
    assert!(matches!(error, Error::Unsupported { .. }), "{error:?}");
    assert!(error.to_string().contains("tokenizer.json"), "{error}");
}

#[test]
fn tokenizer_and_vocabulary_agree_with_llama_cpp() {
    let Some((candle, llama)) = both() else {
        return;
    };
    let (cv, lv) = (candle.vocabulary(), llama.vocabulary());
    assert_eq!(lv.len(), 262_144);
    // Where both give a token text it is the same; llama.cpp gives none for the 6,244 `<unusedN>` and
    // other reserved pieces that tokenizer.json lists as ordinary added tokens (candle's guide may spell
    // such a text, which tokenizes back to the same id).
    let (mut only_candle, mut only_llama, mut differ) = (0, 0, Vec::new());
    for id in 0..lv.len() as u32 {
        match (cv.token_bytes(id), lv.token_bytes(id)) {
            (Some(a), Some(b)) if a != b => differ.push(id),
            (Some(_), None) => only_candle += 1,
            (None, Some(_)) => only_llama += 1,
            _ => {}
        }
    }
    eprintln!(
        "token texts only in candle's vocabulary: {only_candle}, only in llama.cpp's: {only_llama}"
    );
    assert!(differ.is_empty(), "ids whose texts differ: {differ:?}");
    assert!(
        only_candle <= 6_300 && only_llama <= 2,
        "{only_candle} / {only_llama}"
    );
    assert_eq!(cv.eos_ids(), [1, 106]);
    assert!(cv.eos_ids().iter().all(|&id| lv.is_eos(id)));
    let texts = [
        "Put the red block in the blue bowl.",
        "  leading spaces, trailing spaces  ",
        "naïve café — “quotes” and emoji 🤖🧱",
        "{\"task_objects\": [\"red block\", \"blue bowl\"]}",
        "\", \"explanation\": \"",
        "<point x=\"61.5\" y=\"40.6\" alt=\"cup\">cup</point>",
        "tabs\tand\nnewlines\r\n\n  indented",
        "数字 12345 と日本語 1000000",
        "I'm sure you'll DON'T   it's",
        "<end_of_turn> as text",
    ];
    for text in texts {
        let ours = candle.encode(text).unwrap();
        assert_eq!(ours, llama.tokenize(text), "{text:?}");
        assert_eq!(cv.decode(&ours), text.as_bytes(), "{text:?}");
    }
}

/// Turns 1–3 of the AmbRes dialogue (ground, classify, and when ambiguous the answer and the resolution),
/// greedy, on one backend: every reply valid for its schema.
fn dialogue<M: TokenModel>(
    vlm: &LocalVlm<M>,
    scene: &str,
    task: &str,
    answer: &str,
) -> Vec<String> {
    let mut messages = turn1(scene, task);
    let ground = ChatRequest::new(messages.clone())
        .with_constraint(TaskObjects::constraint())
        .with_max_tokens(32);
    let objects = vlm.generate(&ground).unwrap().into_text();
    assert_schema_valid(TASK_OBJECTS_SCHEMA, &objects);
    messages.push(Message::assistant(objects.clone()));
    messages.push(prompts::ambiguity_turn());
    let classify = ChatRequest::new(messages.clone())
        .with_constraint(AmbiguityVerdict::constraint())
        .with_max_tokens(48);
    let verdict = vlm.generate(&classify).unwrap().into_text();
    assert_schema_valid(AMBIGUITY_SCHEMA, &verdict);
    let mut replies = vec![objects, verdict.clone()];
    let value: serde_json::Value = serde_json::from_str(&verdict).unwrap();
    if value["task_ambiguous"] == serde_json::Value::Bool(true) {
        messages.push(Message::assistant(verdict));
        messages.push(prompts::answer_turn(answer));
        let resolve = ChatRequest::new(messages)
            .with_constraint(TaskObjects::constraint())
            .with_max_tokens(32);
        let resolved = vlm.generate(&resolve).unwrap().into_text();
        assert_schema_valid(TASK_OBJECTS_SCHEMA, &resolved);
        replies.push(resolved);
    }
    replies
}

#[test]
fn the_ambres_dialogue_runs_on_both_backends() {
    let Some((candle, llama)) = both() else {
        return;
    };
    let (cv, lv) = (candle.into_vlm(), llama.into_vlm());
    let (scene, task, answer) = (
        "red block, blue block, green bowl",
        "Put the block in the green bowl.",
        &prompts::answer_text("red block"),
    );
    let a = dialogue(&cv, scene, task, answer);
    let b = dialogue(&lv, scene, task, answer);
    eprintln!("candle:    {a:?}\nllama.cpp: {b:?}");
    assert_eq!(a[0], b[0], "turn 1 agrees");
}

/// Both backends on an F32 copy of the file (llama.cpp: F32 KV cache, no flash attention), so nothing is
/// rounded to 8 bits: the logits agree to float32 rounding plus llama.cpp's GELU, which reads an F16 table
/// (GGML_GELU_FP16) where candle computes the tanh approximation. See `smollm2.rs` for why the quantized
/// file cannot show this.
#[test]
fn logits_match_llama_cpp_on_an_f32_copy() {
    let (model, tokenizer) = (require_fixture!(GEMMA3), require_fixture!(TOKENIZER));
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("gemma3-f32.gguf");
    common::rewrite_gguf(&model, &copy, &|_, t| Some(t));
    let candle = CandleBuilder::new(&copy)
        .with_tokenizer(tokenizer)
        .build()
        .unwrap();
    let llama = LlamaCppBuilder::new(&copy)
        .with_chat_template("gemma")
        .with_threads(1)
        .with_context_size(1024)
        .with_kv_cache(KvCache::F32)
        .with_flash_attention(FlashAttention::Disabled)
        .build()
        .unwrap();
    let mut worst = 0.0f32;
    for (scene, task) in tabletop::tasks().into_iter().step_by(22) {
        let messages = turn1(&scene, &task);
        let (diff, spread) = common::largest_step_difference(&candle, &llama, &messages, 8);
        eprintln!(
            "{task:?}: largest logit difference over 8 steps {diff} (largest |logit| {spread})"
        );
        worst = worst.max(diff);
    }
    // Measured: at most 0.0079 (largest |logit| about 21); SmolLM2, which has no GELU: 4.6e-5.
    assert!(worst < 0.03, "logits differ by {worst}");
}

/// Parity with llama.cpp on the same file over three of the 50 tasks (three scenes and templates):
/// greedy turns 1 and 2 (turn 2 on candle's turn-1 reply, so both see one prompt), and the first-step
/// logits' top-1, top-10 sets and largest difference. Prints the figures and checks the robust ones; where
/// both backends run ggml's arithmetic ([`common::same_arithmetic`]), every figure must be exact. Models of
/// their own, so that both caches keep what this test evaluated, in the same order: then both evaluate
/// the same positions in the same batches.
#[test]
fn greedy_turns_and_first_step_logits_against_llama_cpp() {
    let (Some(candle), Some(llama)) = (new_candle(), new_llama()) else {
        return;
    };
    let tasks: Vec<(String, String)> = tabletop::tasks().into_iter().step_by(22).collect();
    assert_eq!(tasks.len(), 3);
    let (cv, lv) = (candle.clone().into_vlm(), llama.clone().into_vlm());
    let (mut same, mut same1, mut top1, mut top10, mut worst) = (0, 0, 0, 0, 0.0f32);
    for (scene, task) in &tasks {
        let mut messages = turn1(scene, task);
        {
            let mut a = candle.start(&messages).unwrap();
            let mut b = llama.start(&messages).unwrap();
            let n = llama.vocabulary().len();
            let (x, y) = (&a.logits().unwrap()[..n], &b.logits().unwrap()[..n]);
            let (mut tx, mut ty) = (top_k(x, 10), top_k(y, 10));
            top1 += usize::from(tx[0] == ty[0]);
            tx.sort_unstable();
            ty.sort_unstable();
            top10 += usize::from(tx == ty);
            let diff = x
                .iter()
                .zip(y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0f32, f32::max);
            worst = worst.max(diff);
        }
        let ground = ChatRequest::new(messages.clone())
            .with_constraint(TaskObjects::constraint())
            .with_max_tokens(32);
        let a1 = cv.generate(&ground).unwrap().into_text();
        let b1 = lv.generate(&ground).unwrap().into_text();
        messages.push(Message::assistant(a1.clone()));
        messages.push(prompts::ambiguity_turn());
        let verdict = ChatRequest::new(messages)
            .with_constraint(AmbiguityVerdict::constraint())
            .with_max_tokens(48);
        let a2 = cv.generate(&verdict).unwrap().into_text();
        let b2 = lv.generate(&verdict).unwrap().into_text();
        same1 += usize::from(a1 == b1);
        same += usize::from(a1 == b1 && a2 == b2);
        if a1 != b1 || a2 != b2 {
            eprintln!("{task:?} differs:\n  candle    {a1} | {a2}\n  llama.cpp {b1} | {b2}");
        }
    }
    eprintln!(
        "Gemma 3 parity candle vs llama.cpp: {same}/3 tasks with identical greedy turns 1 and 2 (turn 1 \
         alone {same1}/3); first-step top-1 equal {top1}/3, top-10 sets equal {top10}/3; largest first-step \
         logit difference {worst:.4}"
    );
    // Measured: 2/3, top-1 3/3, 1.30 (candle against itself, batch 512 against batch 1: up to 1.05).
    // candle-transformers' own Gemma 3 module (SiLU gate) gave a 9.0 difference and another top-1.
    if common::same_arithmetic() {
        // Measured with the attention, the K-quant products and the last layer's single row as ggml's:
        // 0, 3/3 (and 50/50 tasks in the bench's parity mode).
        assert_eq!(
            worst, 0.0,
            "every float operation is ggml's: the logits are the same"
        );
        assert_eq!(same, 3, "identical greedy turns 1 and 2");
    }
    assert_eq!(top1, 3, "the first greedy token agrees on every task");
    assert!(worst < 2.0, "first-step logits differ by {worst}");
    assert!(same1 >= 2, "turn 1 agrees on {same1} of 3 tasks");
}
