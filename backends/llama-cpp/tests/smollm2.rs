//! The llama.cpp backend on a real model: SmolLM2-135M-Instruct (Q4_1 GGUF, byte-level BPE, ChatML).

mod common;

use std::sync::{Arc, OnceLock};

use ambres_core::Error;
use ambres_core::decoding::Constraint;
use ambres_core::model::{ChatRequest, FinishReason, Message, Sampling, TokenModel, TokenSession};
use ambres_core::outputs::{
    AMBIGUITY_SCHEMA, AmbiguityVerdict, SchemaOutput, TASK_OBJECTS_SCHEMA, TaskObjects,
};
use ambres_core::prompts;
use ambres_core::scene::Observation;
use ambres_llama_cpp::{FlashAttention, KvCache, LlamaCppBuilder, LlamaCppModel};
use ambres_test_support::{require_fixture, tabletop};
use common::{SMOLLM2, assert_schema_valid, builder, load};

/// One shared model per test process (loading is the slow part).
fn smollm2() -> Option<LlamaCppModel> {
    static MODEL: OnceLock<LlamaCppModel> = OnceLock::new();
    let path = ambres_test_support::fixture(SMOLLM2)?;
    Some(MODEL.get_or_init(|| load(path)).clone())
}

fn argmax(values: &[f32]) -> usize {
    (0..values.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
        .unwrap()
}

#[test]
fn vocabulary_matches_the_models_own_tokenizer() {
    let Some(model) = smollm2() else { return };
    let vocab = model.vocabulary();
    assert_eq!(vocab.len(), 49_152);
    // SmolLM2: 0 <|endoftext|>, 1 <|im_start|>, 2 <|im_end|>: no text; the end-of-turn tokens end replies.
    assert!(vocab.is_eos(2), "<|im_end|> ends generation");
    assert!(vocab.is_eos(0), "<|endoftext|> ends generation");
    assert_eq!(
        vocab.token_bytes(1),
        None,
        "<|im_start|> is a control token"
    );
    let texts = [
        "Put the red block in the blue bowl.",
        "  leading spaces, trailing spaces  ",
        "naïve café — “quotes” and emoji 🤖🧱",
        "{\"task_objects\": [\"red block\", \"blue bowl\"]}",
        "<point x=\"61.5\" y=\"40.6\" alt=\"cup\">cup</point>",
        "tabs\tand\nnewlines\r\n\n  indented",
        "数字 12345 と日本語",
    ];
    for text in texts {
        let ids = model.tokenize(text);
        assert!(!ids.is_empty());
        let mut bytes = Vec::new();
        for &id in &ids {
            let piece = vocab
                .token_bytes(id)
                .unwrap_or_else(|| panic!("token {id} of {text:?} has no bytes in the vocabulary"));
            bytes.extend_from_slice(piece);
        }
        assert_eq!(
            String::from_utf8_lossy(&bytes),
            text,
            "the vocabulary's bytes of the tokenizer's ids must give the text back"
        );
        assert_eq!(vocab.decode(&ids), text.as_bytes());
    }
}

#[test]
fn greedy_generation_gives_a_fixed_continuation() {
    let Some(model) = smollm2() else { return };
    let vlm = model.clone().into_vlm();
    let request = ChatRequest::new(vec![Message::user(
        "What is the capital of France? Answer in one short sentence.",
    )])
    .with_max_tokens(12);
    let first = vlm.generate(&request).unwrap();
    let second = vlm.generate(&request).unwrap();
    assert_eq!(first, second, "greedy decoding is deterministic");
    assert_eq!(first.text(), "The capital of France is Paris.");
    assert_eq!(first.finish(), FinishReason::Stop);
}

#[test]
fn seeded_sampling_is_reproducible() {
    let Some(model) = smollm2() else { return };
    let vlm = model.clone().into_vlm();
    let request = |seed| {
        ChatRequest::new(vec![Message::user("Name a colour.")])
            .with_max_tokens(10)
            .with_sampling(Sampling::Temperature {
                temperature: 1.0,
                top_p: 0.95,
                seed,
            })
    };
    let a = vlm.generate(&request(7)).unwrap();
    let b = vlm.generate(&request(7)).unwrap();
    assert_eq!(a.text(), b.text(), "the same seed gives the same text");
    let others: Vec<String> = (100..106)
        .map(|seed| vlm.generate(&request(seed)).unwrap().into_text())
        .collect();
    assert!(
        others.iter().any(|t| *t != a.text()),
        "six other seeds all gave {a:?}: the seed is not used"
    );
}

/// The KV cache type and flash-attention policy reach llama.cpp: the defaults are llama.cpp's (F16 cache,
/// flash attention decided by llama.cpp, which turns it on for the CPU); without flash attention each cache
/// type computes other numbers for the same model. An F32 cache never runs with flash attention (which
/// would cast it to F16): enabled is refused, Auto turns it off.
#[test]
fn kv_cache_type_and_flash_attention_are_llama_cpps_settings() {
    let path = require_fixture!(SMOLLM2);
    let messages = [Message::user(format!(
        "Objects: red block, blue block, green bowl.\n{}",
        prompts::task_text("Put the red block in the green bowl.")
    ))];
    let logits = |b: LlamaCppBuilder| {
        let model = b.build().unwrap();
        let mut session = model.start(&messages).unwrap();
        session.logits().unwrap().to_vec()
    };
    let default = logits(builder(path.clone()));
    let with = |kv, fa| {
        logits(
            builder(path.clone())
                .with_kv_cache(kv)
                .with_flash_attention(fa),
        )
    };
    assert_eq!(
        default,
        with(KvCache::F16, FlashAttention::Auto),
        "defaults: F16, Auto"
    );
    assert_eq!(
        default,
        with(KvCache::F16, FlashAttention::Enabled),
        "Auto turns flash attention on for the CPU"
    );
    let f16_off = with(KvCache::F16, FlashAttention::Disabled);
    let f32_off = with(KvCache::F32, FlashAttention::Disabled);
    assert_eq!(
        f32_off,
        with(KvCache::F32, FlashAttention::Auto),
        "Auto turns flash attention off for an F32 cache"
    );
    assert_ne!(
        f16_off, f32_off,
        "without flash attention the cache type counts"
    );
    for (name, other) in [
        ("F16 without flash attention", &f16_off),
        ("F32 without flash attention", &f32_off),
    ] {
        assert_ne!(&default, other, "{name} computes other numbers");
        // The same model: SmolLM2 Q4_1 rounds activations to 8 bits, which turns rounding differences into
        // logit differences of up to ~1 (measured 0.61 and 0.59; its top two here are closer than that),
        // but not more.
        let diff = default
            .iter()
            .zip(other)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{name}: largest logit difference from the default {diff}");
        assert!(diff < 2.0, "{name}: logits differ by {diff}");
    }
}

/// An F32 cache with flash attention enabled is refused before any file is read (no fixture needed); the
/// same cache with flash attention off, or Auto, passes the settings check and fails only on the file.
#[test]
fn an_f32_cache_with_flash_attention_enabled_is_a_config_error() {
    let missing = std::env::temp_dir().join("ambres-no-such-model.gguf");
    let build = |kv, fa| {
        LlamaCppBuilder::new(&missing)
            .with_kv_cache(kv)
            .with_flash_attention(fa)
            .build()
            .unwrap_err()
    };
    let err = build(KvCache::F32, FlashAttention::Enabled);
    assert!(
        matches!(&err, Error::Config { reason, .. } if reason.contains("F32") && reason.contains("flash")),
        "{err}"
    );
    for (kv, fa) in [
        (KvCache::F32, FlashAttention::Auto),
        (KvCache::F32, FlashAttention::Disabled),
        (KvCache::F16, FlashAttention::Enabled),
    ] {
        let err = build(kv, fa);
        assert!(
            matches!(err, Error::ModelFile { .. }),
            "{kv:?} with {fa:?} passes the settings check: {err}"
        );
    }
}

#[test]
fn kv_cache_reuse_gives_the_same_result_as_a_fresh_evaluation() {
    let path = require_fixture!(SMOLLM2);
    let reusing = load(path.clone());
    let fresh = builder(path).with_reuse_kv_cache(false).build().unwrap();
    let task = "Put the red block in the green bowl.";
    let turn1 = vec![Message::user(format!(
        "Objects: red block, blue block, green bowl.\n{}",
        prompts::task_text(task)
    ))];
    let request = ChatRequest::new(turn1.clone())
        .with_constraint(TaskObjects::constraint())
        .with_max_tokens(40);
    let reply = reusing.clone().into_vlm().generate(&request).unwrap();
    assert_schema_valid(TASK_OBJECTS_SCHEMA, reply.text());

    let mut turn2 = turn1;
    turn2.push(Message::assistant(reply.text()));
    turn2.push(prompts::ambiguity_turn());

    let mut cached = reusing.start(&turn2).unwrap();
    let mut scratch = fresh.start(&turn2).unwrap();
    assert!(
        cached.reused_positions() > 20,
        "turn 2 reuses turn 1's prompt and reply (reused {})",
        cached.reused_positions()
    );
    assert!(cached.evaluated_positions() < scratch.evaluated_positions());
    assert_eq!(scratch.reused_positions(), 0);
    assert_eq!(
        cached.reused_positions() + cached.evaluated_positions(),
        scratch.evaluated_positions(),
        "both hold the same sequence"
    );
    // Same logits (up to float summation order between batched and one-by-one evaluation) for 8 greedy steps.
    for step in 0..8 {
        let a = cached.logits().unwrap().to_vec();
        let b = scratch.logits().unwrap().to_vec();
        assert_eq!(a.len(), b.len());
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 0.05, "step {step}: logits differ by {diff}");
        let next = argmax(&a);
        assert_eq!(next, argmax(&b), "step {step}: same greedy token");
        cached.accept(next as u32).unwrap();
        scratch.accept(next as u32).unwrap();
    }
}

#[test]
fn ambiguity_schema_replies_are_valid_for_50_tasks() {
    let Some(model) = smollm2() else { return };
    let vlm = model.clone().into_vlm();
    let tasks = tabletop::tasks();
    assert_eq!(tasks.len(), 50);
    let mut ambiguous = 0;
    for (i, (scene, task)) in tasks.iter().enumerate() {
        let messages = vec![tabletop::first_message(scene, task)];
        let ground = vlm
            .generate(&tabletop::turn1(messages.clone()))
            .unwrap_or_else(|e| panic!("task {i} {task:?}, turn 1: {e}"));
        assert_schema_valid(TASK_OBJECTS_SCHEMA, ground.text());
        let verdict = vlm
            .generate(&tabletop::turn2(messages, ground.text()).with_sampling(
                Sampling::Temperature {
                    temperature: 0.7,
                    top_p: 0.95,
                    seed: i as u64,
                },
            ))
            .unwrap_or_else(|e| panic!("task {i} {task:?}, turn 2: {e}"));
        assert_schema_valid(AMBIGUITY_SCHEMA, verdict.text());
        let value: serde_json::Value = serde_json::from_str(verdict.text()).unwrap();
        if value["task_ambiguous"] == serde_json::Value::Bool(true) {
            ambiguous += 1;
        }
    }
    eprintln!("SmolLM2 called {ambiguous} of 50 tasks ambiguous");
}

#[test]
fn knowno_letter_logprobs_come_back_for_a_to_e() {
    let Some(model) = smollm2() else { return };
    let prompt = "On the table there are these objects: red block, blue block, green bowl.\n\
        Instruction: put the block in the green bowl.\n\
        These are some options:\n\
        A) put the red block in the green bowl\n\
        B) put the blue block in the green bowl\n\
        C) put the green bowl on the red block\n\
        D) do nothing\n\
        E) an option not listed here\n\
        Which option is correct? Answer with a single letter.";
    let request = ChatRequest::new(vec![Message::user(prompt)])
        .with_constraint(Constraint::Regex("[A-E]".into()))
        .with_top_logprobs(ChatRequest::MAX_TOP_LOGPROBS)
        .with_max_tokens(1);
    let reply = model.clone().into_vlm().generate(&request).unwrap();
    assert!(
        ["A", "B", "C", "D", "E"].contains(&reply.text()),
        "{:?}",
        reply.text()
    );
    let steps = reply.logprobs().expect("log-probabilities were asked for");
    assert_eq!(steps.len(), 1);
    let top = &steps[0].top;
    assert_eq!(top.len(), ChatRequest::MAX_TOP_LOGPROBS);
    assert!(
        top.windows(2).all(|w| w[0].logprob >= w[1].logprob),
        "most likely first"
    );
    let mass: f32 = top.iter().map(|t| t.logprob.exp()).sum();
    assert!(
        mass <= 1.0 + 1e-4,
        "probabilities of distinct tokens sum to at most 1"
    );
    for letter in ["A", "B", "C", "D", "E"] {
        let entry = top
            .iter()
            .find(|t| t.token == letter)
            .unwrap_or_else(|| panic!("letter {letter} is not among the top 20: {top:?}"));
        assert!(entry.logprob.is_finite() && entry.logprob < 0.0);
    }
    // They are the log-softmax of the session's own logits (up to float summation order: the second
    // evaluation reuses the cached prompt and evaluates only its last token).
    let mut session = model.start(request.messages()).unwrap();
    let logits = session.logits().unwrap();
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let log_z = max + logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
    for letter in ["A", "B", "C", "D", "E"] {
        let id = (0..model.vocabulary().len() as u32)
            .find(|&id| model.vocabulary().token_bytes(id) == Some(letter.as_bytes()))
            .unwrap() as usize;
        let reported = top.iter().find(|t| t.token == letter).unwrap().logprob;
        let direct = logits[id] - log_z;
        assert!(
            (reported - direct).abs() < 0.15,
            "{letter}: LocalVlm says {reported}, the logits say {direct}"
        );
    }
}

#[test]
fn chat_template_comes_from_the_gguf_and_can_be_overridden() {
    let path = require_fixture!(SMOLLM2);
    let model = smollm2().unwrap();
    let messages = [Message::system("Be brief."), Message::user("Hi")];
    let rendered = model.render_prompt(&messages).unwrap();
    assert_eq!(
        rendered,
        "<|im_start|>system\nBe brief.<|im_end|>\n<|im_start|>user\nHi<|im_end|>\n<|im_start|>assistant\n"
    );
    let zephyr = builder(path).with_chat_template("zephyr").build().unwrap();
    let rendered = zephyr.render_prompt(&messages).unwrap();
    assert!(rendered.contains("<|user|>\nHi"), "{rendered:?}");
    assert!(rendered.ends_with("<|assistant|>\n"), "{rendered:?}");
}

#[test]
fn an_unknown_template_override_is_a_config_error() {
    let path = require_fixture!(SMOLLM2);
    let err = builder(path)
        .with_chat_template("no-such-template")
        .build()
        .unwrap_err();
    assert!(
        matches!(&err, Error::Config { reason, .. } if reason.contains("chat template")),
        "{err}"
    );
}

#[test]
fn images_on_a_text_only_model_are_unsupported() {
    let Some(model) = smollm2() else { return };
    assert!(!model.capabilities().images());
    let image = Arc::new(
        Observation::new(image::RgbImage::from_pixel(8, 8, image::Rgb([255, 0, 0]))).unwrap(),
    );
    let messages = [Message::user_with_image(image, "What is this?")];
    let err = model.start(&messages).unwrap_err();
    assert!(
        matches!(&err, Error::Unsupported { what, .. } if what.contains("images")),
        "{err}"
    );
    let err = model
        .clone()
        .into_vlm()
        .generate(&ChatRequest::new(messages.to_vec()))
        .unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err}");
}

#[test]
fn a_prompt_longer_than_the_context_is_a_config_error() {
    let path = require_fixture!(SMOLLM2);
    let small = builder(path).with_context_size(64).build().unwrap();
    let err = small
        .start(&[Message::user("word ".repeat(200))])
        .unwrap_err();
    assert!(
        matches!(&err, Error::Config { reason, .. } if reason.contains("context")),
        "{err}"
    );
}

#[test]
fn sessions_are_cheap_and_share_the_model() {
    let Some(model) = smollm2() else { return };
    let clone = model.clone();
    assert!(Arc::ptr_eq(model.vocabulary(), clone.vocabulary()));
    // Two sessions alive at once work independently.
    let mut a = model.start(&[Message::user("One")]).unwrap();
    let mut b = clone.start(&[Message::user("Two")]).unwrap();
    let la = a.logits().unwrap().to_vec();
    let lb = b.logits().unwrap().to_vec();
    assert_ne!(la, lb);
    a.accept(argmax(&la) as u32).unwrap();
    b.accept(argmax(&lb) as u32).unwrap();
    let err = a.accept(1_000_000).unwrap_err();
    assert!(
        matches!(
            err,
            Error::Model {
                backend: "llama-cpp",
                ..
            }
        ),
        "{err}"
    );
}

/// Whether the greedy tokens `ids` of a reply under `constraint` are the model's canonical tokens of every
/// forced run: at each token boundary where the guide forces two bytes or more, the next tokens are the
/// model's own tokens of that text, less the last (what fast-forward hands over in one batch).
fn forced_runs_are_canonical(model: &LlamaCppModel, constraint: &Constraint, ids: &[u32]) -> bool {
    let vocabulary = model.vocabulary();
    let index = ambres_core::decoding::compile(
        constraint,
        vocabulary,
        &ambres_core::decoding::CompileOptions::default(),
    )
    .unwrap();
    let mut guide = ambres_core::decoding::Guide::new(index);
    for (at, &id) in ids.iter().enumerate() {
        let forced = guide.forced();
        if forced.len() >= 2 {
            let whole = match std::str::from_utf8(&forced) {
                Ok(_) => forced.len(),
                Err(e) => e.valid_up_to(),
            };
            let mut canonical = model.tokenize(std::str::from_utf8(&forced[..whole]).unwrap());
            canonical.pop();
            if ids[at..].get(..canonical.len()) != Some(canonical.as_slice()) {
                return false;
            }
        }
        guide.advance(id).unwrap();
    }
    true
}

/// Greedy slow path (every token a step, its id from the log-probabilities) and fast-forward path of one
/// request: both schema-valid or both the same error, and the same reply where the slow path's tokens of
/// the forced text are the canonical ones. Returns the slow reply and whether that condition held.
fn compare_fast_forward(
    model: &LlamaCppModel,
    request: &ChatRequest,
    schema: Option<&str>,
) -> (String, bool) {
    let fast = model.clone().into_vlm();
    let slow = model.clone().into_vlm().with_fast_forward(false);
    assert!(fast.fast_forward() && !slow.fast_forward());
    // Log-probabilities name each greedy token; they do not change the choice.
    let slow_reply = slow
        .generate(&request.clone().with_top_logprobs(1))
        .unwrap();
    let fast_reply = fast.generate(request).unwrap();
    if let Some(schema) = schema {
        assert_schema_valid(schema, slow_reply.text());
        assert_schema_valid(schema, fast_reply.text());
    }
    let ids: Vec<u32> = slow_reply
        .logprobs()
        .unwrap()
        .iter()
        .map(|step| step.chosen.id.unwrap())
        .collect();
    let canonical = forced_runs_are_canonical(model, request.constraint().unwrap(), &ids);
    if canonical {
        assert_eq!(
            fast_reply.text(),
            slow_reply.text(),
            "the forced tokens are the model's greedy choice, so fast-forward must not change the reply"
        );
        assert_eq!(fast_reply.generated_tokens(), slow_reply.generated_tokens());
        assert_eq!(fast_reply.finish(), slow_reply.finish());
    }
    (slow_reply.into_text(), canonical)
}

#[test]
fn fast_forward_keeps_a_greedy_reply_whose_forced_text_is_the_models_choice() {
    let Some(model) = smollm2() else { return };
    // The model's greedy reply is "The capital of France is Paris." (see above); the regex forces all of it
    // but the city, so fast-forward hands "The capital of France is" over in one batch.
    let request = ChatRequest::new(vec![Message::user(
        "What is the capital of France? Answer in one short sentence.",
    )])
    .with_constraint(Constraint::Regex(
        r"The capital of France is (Paris|Lyon|Rome)\.".into(),
    ))
    .with_max_tokens(12);
    let (text, canonical) = compare_fast_forward(&model, &request, None);
    assert!(canonical, "the model's own tokens: {text:?}");
    assert_eq!(text, "The capital of France is Paris.");
}

#[test]
fn fast_forward_keeps_the_greedy_replies_of_the_ambres_turns() {
    let Some(model) = smollm2() else { return };
    let tasks = [
        (
            "red block, blue block, green bowl",
            "Put the block in the green bowl.",
        ),
        (
            "yellow cube, yellow bowl, red bowl",
            "Pick up the yellow cube.",
        ),
    ];
    let (mut canonical, mut compared) = (0, 0);
    for (scene, task) in tasks {
        // The few-shot mode (AmbRes-prompt): two example dialogues, then the task.
        let mut messages = prompts::few_shot_examples();
        messages.push(tabletop::first_message(scene, task));
        for (turn, constraint, schema) in [
            (1, TaskObjects::constraint(), TASK_OBJECTS_SCHEMA),
            (2, AmbiguityVerdict::constraint(), AMBIGUITY_SCHEMA),
        ] {
            let request = ChatRequest::new(messages.clone())
                .with_constraint(constraint)
                .with_max_tokens(if turn == 1 { 32 } else { 64 });
            let (text, same) = compare_fast_forward(&model, &request, Some(schema));
            compared += 1;
            canonical += usize::from(same);
            messages.push(Message::assistant(text));
            messages.push(prompts::ambiguity_turn());
        }
    }
    eprintln!("{canonical} of {compared} greedy replies take the canonical tokens of forced text");
    assert!(
        canonical * 2 >= compared,
        "only {canonical} of {compared} replies follow the canonical tokenization: the check is vacuous"
    );
}
