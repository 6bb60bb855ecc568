//! The ONNX-export VLM on the tiny seeded graphs of scripts/make_tiny_onnx_vlm.py (Mistral tokenizer plus `<image>`, random
//! weights): greedy tokens against the Python onnxruntime loop's, KV reuse across turns, the AmbRes
//! dialogue with an image, and typed errors for bad folders.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres_core::Error;
use ambres_core::model::{ChatRequest, LocalVlm, Message, TokenModel, TokenSession};
use ambres_core::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};
use ambres_core::pointing::{parse_points, point_constraint};
use ambres_core::prompts;
use ambres_core::scene::Observation;
use ambres_ort::{OrtVlm, OrtVlmBuilder};
use serde_json::Value;

const REFERENCE: &str = "onnx/tiny-vlm/reference.json";
const TASK: &str = "Put the red block in the bowl.";

fn folder() -> Option<PathBuf> {
    Some(
        ambres_test_support::fixture(REFERENCE)?
            .parent()
            .unwrap()
            .to_path_buf(),
    )
}

fn load(dir: &Path) -> OrtVlm {
    OrtVlmBuilder::new(dir)
        .with_threads(1)
        .build()
        .expect("the tiny VLM loads")
}

fn image(dir: &Path) -> Arc<Observation> {
    Arc::new(Observation::from_path(dir.join("image.png")).unwrap())
}

/// The conversations of the reference's cases.
fn case_messages(dir: &Path, case: &str) -> Vec<Message> {
    let first = prompts::task_turn(image(dir), TASK);
    match case {
        "text" => vec![Message::user("Hello.")],
        "image" => vec![first],
        "second_turn" => vec![
            first,
            Message::assistant(r#"{"task_objects":["red block","bowl"]}"#),
            prompts::ambiguity_turn(),
        ],
        other => panic!("unknown case {other}"),
    }
}

fn ids(value: &Value) -> Vec<u32> {
    value
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect()
}

/// Greedy tokens (ties to the lowest id) until an EOS or `steps` tokens, as the Python loop does.
fn greedy(model: &OrtVlm, session: &mut impl TokenSession, steps: usize) -> Vec<u32> {
    let mut out = Vec::new();
    for _ in 0..steps {
        let logits = session.logits().unwrap();
        let best = (0..logits.len())
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]).then(b.cmp(&a)))
            .unwrap() as u32;
        out.push(best);
        if model.vocabulary().is_eos(best) || out.len() == steps {
            break;
        }
        session.accept(best).unwrap();
    }
    out
}

#[test]
fn greedy_tokens_equal_the_python_onnxruntime_loop() {
    let Some(dir) = folder() else { return };
    let reference: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
            .unwrap();
    let model = load(&dir);
    assert!(model.capabilities().images());
    // In this order: the second turn continues the image case's cache.
    for case in ["text", "image", "second_turn"] {
        let expected = &reference["cases"][case];
        let messages = case_messages(&dir, case);
        assert_eq!(
            model.prompt_tokens(&messages).unwrap(),
            ids(&expected["prompt"]),
            "{case}: the rendered prompt's tokens"
        );
        let want = ids(&expected["tokens"]);
        let mut session = model.start(&messages).unwrap();
        if case == "second_turn" {
            // The image and the first user turn come from the image case's cache.
            assert!(
                session.reused_positions() > 16,
                "{case}: {} positions reused",
                session.reused_positions()
            );
        }
        assert_eq!(greedy(&model, &mut session, want.len()), want, "{case}");
    }
}

#[test]
fn accepting_the_reference_tokens_at_once_gives_the_python_loop_next_token() {
    let Some(dir) = folder() else { return };
    let reference: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
            .unwrap();
    let model = OrtVlmBuilder::new(&dir)
        .with_threads(1)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap();
    for case in ["text", "image", "second_turn"] {
        let want = ids(&reference["cases"][case]["tokens"]);
        let messages = case_messages(&dir, case);
        // All but the last reference token in one decoder run, against one run per token.
        let (given, last) = (&want[..want.len() - 1], want[want.len() - 1]);
        let mut batched = model.start(&messages).unwrap();
        let runs = model.decoder_runs();
        batched.accept_many(given).unwrap();
        assert_eq!(model.decoder_runs(), runs + 1, "{case}: one decoder run");
        let mut single = model.start(&messages).unwrap();
        for &t in given {
            single.accept(t).unwrap();
        }
        let a = batched.logits().unwrap().to_vec();
        let b = single.logits().unwrap();
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "{case}: logits differ by {worst}");
        let best = (0..a.len())
            .max_by(|&x, &y| a[x].total_cmp(&a[y]).then(y.cmp(&x)))
            .unwrap() as u32;
        assert_eq!(best, last, "{case}: the token after the batch");
        // Nothing at all is no run; a token outside the logits is refused before any run.
        let runs = model.decoder_runs();
        batched.accept_many(&[]).unwrap();
        let err = batched.accept_many(&[want[0], u32::MAX]).unwrap_err();
        assert!(matches!(err, Error::Model { .. }), "{err}");
        assert_eq!(model.decoder_runs(), runs);
        batched.logits().unwrap();
    }
}

#[test]
fn forced_text_is_tokenized_as_a_continuation_and_fast_forwarded() {
    let Some(dir) = folder() else { return };
    let model = load(&dir);
    // The Mistral tokenizer puts `▁` before a text's first word; inside a reply it must not.
    let text = r#"{"task_objects":["#;
    let tokens = model.encode(text).expect("plain JSON text tokenizes");
    assert_eq!(model.vocabulary().decode(&tokens), text.as_bytes());
    assert_ne!(
        model.vocabulary().token_bytes(tokens[0]).unwrap().first(),
        Some(&b' ')
    );
    let spaced = model.encode(" red block").unwrap();
    assert_eq!(
        spaced
            .iter()
            .flat_map(|&t| model.vocabulary().token_bytes(t).unwrap().to_vec())
            .collect::<Vec<u8>>(),
        b" red block"
    );
    // Special tokens are not plain text: no tokens that would spell something else.
    assert_eq!(model.encode("<image>"), None);
    // The guided loop fast-forwards the forced text in one decoder run: the reply is the one it gives when
    // the same tokens go in one decoder run each (fast-forward may part from the reply without it, which
    // tokenizes the forced text as the model picks it), in fewer runs.
    let request = ChatRequest::new(vec![prompts::task_turn(image(&dir), TASK)])
        .with_constraint(TaskObjects::constraint())
        .with_max_tokens(64);
    let fresh = || {
        OrtVlmBuilder::new(&dir)
            .with_threads(1)
            .with_reuse_kv_cache(false)
            .build()
            .unwrap()
    };
    let batched = fresh();
    let fast = LocalVlm::new(Arc::new(batched.clone()))
        .generate(&request)
        .unwrap();
    let single = fresh();
    let slow = LocalVlm::new(Arc::new(OneByOne(single.clone())))
        .generate(&request)
        .unwrap();
    assert_eq!(fast.text(), slow.text());
    TaskObjects::from_model_text(fast.text()).unwrap();
    assert!(
        batched.decoder_runs() < single.decoder_runs(),
        "{} runs against {}",
        batched.decoder_runs(),
        single.decoder_runs()
    );
}

/// An [`OrtVlm`] whose sessions take a batch of tokens one decoder run per token (the trait's default
/// `accept_many`).
#[derive(Debug)]
struct OneByOne(OrtVlm);

struct OneByOneSession(ambres_ort::OrtVlmSession);

impl TokenSession for OneByOneSession {
    fn logits(&mut self) -> ambres_core::Result<&[f32]> {
        self.0.logits()
    }

    fn accept(&mut self, token: u32) -> ambres_core::Result<()> {
        self.0.accept(token)
    }
}

impl TokenModel for OneByOne {
    type Session = OneByOneSession;

    fn name(&self) -> String {
        self.0.name()
    }

    fn capabilities(&self) -> ambres_core::model::Capabilities {
        self.0.capabilities()
    }

    fn vocabulary(&self) -> &Arc<ambres_core::decoding::Vocabulary> {
        self.0.vocabulary()
    }

    fn start(&self, messages: &[Message]) -> ambres_core::Result<OneByOneSession> {
        self.0.start(messages).map(OneByOneSession)
    }

    fn encode(&self, text: &str) -> Option<Vec<u32>> {
        self.0.encode(text)
    }
}

#[test]
fn a_reused_cache_gives_the_logits_of_a_fresh_evaluation() {
    let Some(dir) = folder() else { return };
    let reusing = load(&dir);
    let fresh = OrtVlmBuilder::new(&dir)
        .with_threads(1)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap();
    let turn1 = case_messages(&dir, "image");
    let turn2 = case_messages(&dir, "second_turn");
    drop(reusing.start(&turn1).unwrap());
    let mut cached = reusing.start(&turn2).unwrap();
    let mut scratch = fresh.start(&turn2).unwrap();
    assert_eq!(scratch.reused_positions(), 0);
    assert_eq!(
        cached.reused_positions() + cached.evaluated_positions(),
        scratch.evaluated_positions()
    );
    for step in 0..4 {
        let a = cached.logits().unwrap().to_vec();
        let b = scratch.logits().unwrap();
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "step {step}: logits differ by {worst}");
        cached.accept(step + 100).unwrap();
        scratch.accept(step + 100).unwrap();
    }
    // A diverging prompt (another image) keeps nothing.
    drop(cached);
    let other = Arc::new(
        Observation::new(image::RgbImage::from_pixel(32, 32, image::Rgb([9, 9, 9]))).unwrap(),
    );
    let session = reusing.start(&[prompts::task_turn(other, TASK)]).unwrap();
    // Only the text before the image is kept; the image is evaluated again.
    assert!(
        session.reused_positions() < 16,
        "{}",
        session.reused_positions()
    );
    assert!(session.evaluated_positions() > 16);
}

#[test]
fn the_dialogue_runs_with_an_image() {
    let Some(dir) = folder() else { return };
    let model = load(&dir);
    let vlm = model.clone().into_vlm();
    let scene = image(&dir);
    let mut dialogue = vec![prompts::task_turn(Arc::clone(&scene), TASK)];
    let ground = vlm
        .generate(
            &ChatRequest::new(dialogue.clone())
                .with_constraint(TaskObjects::constraint())
                .with_max_tokens(64),
        )
        .unwrap();
    TaskObjects::from_model_text(ground.text()).unwrap();
    dialogue.push(Message::assistant(ground.text()));
    dialogue.push(prompts::ambiguity_turn());
    let verdict = vlm
        .generate(
            &ChatRequest::new(dialogue.clone())
                .with_constraint(AmbiguityVerdict::constraint())
                .with_sampling(ambres_core::model::Sampling::Temperature {
                    temperature: 0.7,
                    top_p: 0.95,
                    seed: 3,
                })
                .with_max_tokens(96),
        )
        .unwrap();
    AmbiguityVerdict::from_model_text(verdict.text()).unwrap();
    dialogue.push(Message::assistant(verdict.text()));
    dialogue.push(prompts::answer_turn("I mean the red block."));
    let resolved = vlm
        .generate(
            &ChatRequest::new(dialogue)
                .with_constraint(TaskObjects::constraint())
                .with_max_tokens(64),
        )
        .unwrap();
    TaskObjects::from_model_text(resolved.text()).unwrap();
    let located = vlm
        .generate(
            &ChatRequest::new(vec![prompts::locate_turn(Arc::clone(&scene), "red block")])
                .with_constraint(point_constraint())
                .with_max_tokens(160),
        )
        .unwrap();
    let points = parse_points(located.text())
        .unwrap_or_else(|e| panic!("the point reply {:?} does not parse: {e}", located.text()));
    for p in points.to_pixels(scene.width(), scene.height()) {
        assert!((0.0..=scene.width() as f32).contains(&p.x), "{p:?}");
        assert!((0.0..=scene.height() as f32).contains(&p.y), "{p:?}");
    }
}

/// A file of a folder variant and what it becomes: another fixture file, or nothing.
type Replace<'a> = (&'a str, Option<&'a str>);

/// A copy of the fixture folder (links to its files) with `replace` applied: `(name, Some(source))` puts
/// `source` at `name`, `(name, None)` leaves `name` out.
fn variant(dir: &Path, replace: &[Replace]) -> tempfile::TempDir {
    let out = tempfile::tempdir().unwrap();
    std::fs::create_dir(out.path().join("onnx")).unwrap();
    let files = [
        "onnx/vision_encoder.onnx",
        "onnx/embed_tokens.onnx",
        "onnx/decoder_model_merged.onnx",
        "tokenizer.json",
        "tokenizer_config.json",
        "config.json",
        "preprocessor_config.json",
    ];
    for name in files {
        let source = match replace.iter().find(|(n, _)| *n == name) {
            Some((_, None)) => continue,
            Some((_, Some(source))) => dir.join(source),
            None => dir.join(name),
        };
        std::os::unix::fs::symlink(
            std::fs::canonicalize(source).unwrap(),
            out.path().join(name),
        )
        .unwrap();
    }
    out
}

fn build_error(dir: &Path) -> Error {
    OrtVlmBuilder::new(dir).with_threads(1).build().unwrap_err()
}

#[test]
fn bad_folders_are_typed_errors() {
    let Some(dir) = folder() else { return };
    let cases: [(&[Replace], &str); 5] = [
        (
            &[("onnx/decoder_model_merged.onnx", None)],
            "decoder_model_merged.onnx",
        ),
        (
            &[("onnx/embed_tokens.onnx", Some("bad/embed-dim.onnx"))],
            "width 6",
        ),
        (
            &[("onnx/decoder_model_merged.onnx", Some("bad/past-rank.onnx"))],
            "past_key_values.0.key",
        ),
        (&[("preprocessor_config.json", None)], "preprocessor config"),
        (&[("tokenizer.json", None)], "tokenizer"),
    ];
    for (replace, needle) in cases {
        let folder = variant(&dir, replace);
        let err = build_error(folder.path());
        assert!(
            matches!(&err, Error::ModelFile { .. }) && err.to_string().contains(needle),
            "{replace:?}: {err}"
        );
    }
    // SmolVLM-style vision encoders are refused when the model is built, not when an image comes.
    for (graph, needle) in [
        ("bad/vision-mask.onnx", "pixel_attention_mask"),
        ("bad/vision-5d.onnx", "image tiles"),
    ] {
        let folder = variant(&dir, &[("onnx/vision_encoder.onnx", Some(graph))]);
        let err = build_error(folder.path());
        assert!(
            matches!(&err, Error::Unsupported { .. }) && err.to_string().contains(needle),
            "{graph}: {err}"
        );
    }
    let not_a_folder = build_error(&dir.join("nothing-here"));
    assert!(
        matches!(not_a_folder, Error::ModelFile { .. }),
        "{not_a_folder}"
    );
    let err = OrtVlmBuilder::new(&dir)
        .with_context_size(0)
        .build()
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err}");
}

#[test]
fn a_folder_without_a_vision_encoder_is_text_only() {
    let Some(dir) = folder() else { return };
    let text_only = variant(&dir, &[("onnx/vision_encoder.onnx", None)]);
    let model = load(text_only.path());
    assert!(!model.capabilities().images());
    let err = model.start(&case_messages(&dir, "image")).unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err}");
    // Text still works.
    model.start(&case_messages(&dir, "text")).unwrap();
}

#[test]
fn prompts_that_do_not_fit_are_refused_before_any_run() {
    let Some(dir) = folder() else { return };
    let small = OrtVlmBuilder::new(&dir)
        .with_threads(1)
        .with_context_size(20)
        .build()
        .unwrap();
    // The image alone takes 16 positions, the template and task more.
    let err = small.start(&case_messages(&dir, "image")).unwrap_err();
    assert!(
        matches!(&err, Error::Config { reason, .. } if reason.contains("positions")),
        "{err}"
    );
    // A text holding the image marker is refused (it would stand for an image that is not there).
    let model = load(&dir);
    let err = model.start(&[Message::user("look: <image>")]).unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err}");
    // A token outside the logits is a model error, not a panic.
    let mut session = model.start(&case_messages(&dir, "text")).unwrap();
    let err = session.accept(u32::MAX).unwrap_err();
    assert!(matches!(err, Error::Model { .. }), "{err}");
}
