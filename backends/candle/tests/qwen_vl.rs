//! Qwen3-VL from Hugging Face safetensors through candle, on the tiny random-weight Qwen3-VL that
//! scripts/make_tiny_qwen3_vl.py writes (real architecture and vocabulary, random numbers).
//!
//! What is compared with what:
//! - the pixel values and grids with those numpy and PIL computed by `Qwen2VLImageProcessor`'s steps in the
//!   generator (an independent implementation of smart_resize, resampling, normalization and flattening);
//! - the logits, image features and rotary positions with those of a second implementation (the forward pass
//!   written again in numpy, float64, in the generator) on one image and prompt;
//! - the prompt layout: the image's merged patches at the `<|image_pad|>` between `<|vision_start|>` and
//!   `<|vision_end|>`, and Qwen3-VL's 3-D rotary positions;
//! - a prompt evaluated one position at a time (the cache, the causal mask, rotary offsets and the DeepStack
//!   rows cut across batches) with the same prompt evaluated in one pass, and a later turn continued from
//!   the kept cache with a fresh evaluation;
//! - the whole AmbRes dialogue through core's agent to a typed outcome;
//! - bad folders as typed errors.

use std::path::Path;
use std::sync::Arc;

use ambres_candle::{QwenVlBuilder, VlmFamily, vlm_family};
use ambres_core::Error;
use ambres_core::agent::Agent;
use ambres_core::model::{ChatRequest, Message, PrefixItem, TokenModel, TokenSession, Vlm};
use ambres_core::outputs::{SchemaOutput, TaskObjects};
use ambres_core::pointing::PointingFormat;
use ambres_core::prompts;
use ambres_core::scene::Observation;
use ambres_core::user::ScriptedUser;
use ambres_test_support::require_fixture;

const FOLDER: &str = "models/tiny-qwen3-vl/tiny-qwen3-vl";
const EXPECTED: &str = "models/tiny-qwen3-vl/qwen-preprocess-expected.safetensors";
const SMALL: &str = "models/tiny-qwen3-vl/qwen-preprocess-small.png";
const LARGE: &str = "models/tiny-qwen3-vl/qwen-preprocess-large.png";
const LLAVA: &str = "models/tiny-llava/tiny-llava-hf";
const LOGITS: &str = "models/tiny-qwen3-vl/qwen-logits-expected.safetensors";

const VISION_START: u32 = 151_652;
const VISION_END: u32 = 151_653;

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .filter(|(x, y)| x.is_finite() || y.is_finite())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

fn observation(path: &Path) -> Arc<Observation> {
    let image = image::open(path).unwrap().to_rgb8();
    Arc::new(Observation::new(image).unwrap())
}

/// A tabletop-like picture: two coloured blocks on a plain background.
fn scene(width: u32, height: u32) -> Arc<Observation> {
    let mut img = image::RgbImage::from_pixel(width, height, image::Rgb([186, 176, 172]));
    for y in height / 4..height / 2 {
        for x in width / 8..width / 3 {
            img.put_pixel(x, y, image::Rgb([220, 40, 40]));
            img.put_pixel(x + width / 2, y + height / 4, image::Rgb([40, 60, 200]));
        }
    }
    Arc::new(Observation::new(img).unwrap())
}

#[test]
fn pixel_values_and_grids_match_the_reference_preprocessing() {
    let dir = require_fixture!(FOLDER);
    let expected_path = require_fixture!(EXPECTED);
    let model = QwenVlBuilder::new(&dir).build().unwrap();
    let expected =
        candle_core::safetensors::load(&expected_path, &candle_core::Device::Cpu).unwrap();
    for (name, file, grid) in [("small", SMALL, [1, 4, 6]), ("large", LARGE, [1, 6, 8])] {
        let image = image::open(require_fixture!(file)).unwrap().to_rgb8();
        let (values, have_grid) = model.pixel_values(&image).unwrap();
        let want = &expected[&format!("{name}.pixel_values")];
        let want_grid: Vec<f32> = expected[&format!("{name}.grid_thw")].to_vec1().unwrap();
        assert_eq!(
            have_grid.map(|g| g as f32).to_vec(),
            want_grid,
            "{name}: grid_thw"
        );
        assert_eq!(
            have_grid, grid,
            "{name}: the rounded size / 8-pixel patches"
        );
        assert_eq!(
            want.dims(),
            [grid[1] * grid[2], 3 * 2 * 8 * 8],
            "{name}: shape"
        );
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(values.len(), want.len(), "{name}: value count");
        let diff = largest_difference(&values, &want);
        assert_eq!(diff, 0.0, "{name}: pixel values differ by up to {diff}");
    }
}

#[test]
fn logits_features_and_positions_match_the_numpy_implementation() {
    let dir = require_fixture!(FOLDER);
    let expected_path = require_fixture!(LOGITS);
    let expected =
        candle_core::safetensors::load(&expected_path, &candle_core::Device::Cpu).unwrap();
    let read =
        |name: &str| -> Vec<f32> { expected[name].flatten_all().unwrap().to_vec1().unwrap() };
    let model = QwenVlBuilder::new(&dir).build().unwrap();
    let image = observation(&require_fixture!(LARGE));
    let messages = [Message::user_with_image(
        Arc::clone(&image),
        "TASK DESCRIPTION: Pick up the red block.",
    )];
    // The prompt the reference tokenized.
    assert_eq!(
        model.render_prompt(&messages).unwrap(),
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>TASK DESCRIPTION: Pick up the red \
         block.<|im_end|>\n<|im_start|>assistant\n"
    );
    let positions: Vec<f32> = model
        .rotary_positions(&messages)
        .unwrap()
        .iter()
        .flat_map(|p| p.map(|v| v as f32))
        .collect();
    assert_eq!(positions, read("positions"), "3-D rotary positions");
    let features = model.image_features(&image).unwrap();
    let want = read("features");
    assert_eq!(features.len(), want.len(), "12 merged patches of width 64");
    let diff = largest_difference(&features, &want);
    eprintln!("largest image-feature difference from the numpy implementation: {diff}");
    assert!(diff < 1e-4, "image features differ by {diff}");
    let mut session = model.start(&messages).unwrap();
    let logits = session.logits().unwrap();
    let want = read("logits");
    // The head has padding rows past the tokenizer's ids, which the session leaves out.
    assert_eq!(logits.len(), 151_669);
    let diff = largest_difference(logits, &want[..logits.len()]);
    eprintln!("largest logit difference from the numpy implementation: {diff}");
    assert!(
        diff < 2e-3,
        "logits differ by {diff} (spread {})",
        want.iter().fold(0f32, |m, v| m.max(v.abs()))
    );
}

#[test]
fn the_image_takes_its_merged_patches_at_the_image_pad_with_3d_rotary_positions() {
    let dir = require_fixture!(FOLDER);
    let model = QwenVlBuilder::new(&dir).build().unwrap();
    let image = observation(&require_fixture!(SMALL));
    let messages = [prompts::task_turn(Arc::clone(&image), "Pick up the cube.")];
    let text = model.render_prompt(&messages).unwrap();
    assert_eq!(
        text.matches("<|vision_start|><|image_pad|><|vision_end|>")
            .count(),
        1,
        "{text}"
    );
    assert!(text.starts_with("<|im_start|>") && text.ends_with("<|im_start|>assistant\n"));

    let items = model.prompt_items(&messages).unwrap();
    let at = items
        .iter()
        .position(|i| matches!(i, PrefixItem::Image { .. }))
        .expect("an image item");
    assert_eq!(items[at - 1], PrefixItem::Token(VISION_START));
    assert_eq!(items[at + 1], PrefixItem::Token(VISION_END));
    // 45x37 -> 48x32 -> 6x4 patches -> 3x2 merged: six positions.
    assert_eq!(
        items[at],
        PrefixItem::Image {
            id: image.id(),
            positions: 6
        }
    );
    assert_eq!(
        items
            .iter()
            .filter(|i| matches!(i, PrefixItem::Image { .. }))
            .count(),
        1
    );

    let rotary = model.rotary_positions(&messages).unwrap();
    assert_eq!(rotary.len(), items.len() - 1 + 6);
    let p = at as u32;
    for (k, &position) in rotary[at..at + 6].iter().enumerate() {
        let (r, c) = (k as u32 / 3, k as u32 % 3);
        assert_eq!(position, [p, p + r, p + c], "merged patch {k}");
    }
    // After the image the text goes on from p + max(rows, columns) = p + 3.
    assert_eq!(rotary[at + 6], [p + 3; 3]);
    assert_eq!(rotary[at - 1], [p - 1; 3]);

    assert_eq!(model.image_features(&image).unwrap().len(), 6 * 64);
    assert_eq!(
        model.image_encodings(),
        1,
        "one tower run for the prompt and the features"
    );
}

#[test]
fn one_position_at_a_time_matches_one_pass_and_a_later_turn_continues_the_cache() {
    let dir = require_fixture!(FOLDER);
    let image = scene(70, 50);
    let turn = [prompts::task_turn(
        Arc::clone(&image),
        "Pick up the red block.",
    )];
    let whole = QwenVlBuilder::new(&dir)
        .with_reuse_kv_cache(false)
        .build()
        .unwrap();
    let single = QwenVlBuilder::new(&dir)
        .with_reuse_kv_cache(false)
        .with_batch_size(1)
        .build()
        .unwrap();
    let mut a = whole.start(&turn).unwrap();
    let mut b = single.start(&turn).unwrap();
    assert_eq!(a.positions(), b.positions());
    let diff = largest_difference(a.logits().unwrap(), b.logits().unwrap());
    assert!(
        diff < 1e-3,
        "batched and one-by-one logits differ by {diff}"
    );
    // The image changes what the model computes (its features and DeepStack rows reach the logits).
    let other = [prompts::task_turn(
        scene(70, 50).with_flipped(),
        "Pick up the red block.",
    )];
    let mut c = whole.start(&other).unwrap();
    let moved = largest_difference(a.logits().unwrap(), c.logits().unwrap());
    assert!(
        moved > 1e-3,
        "another image left the logits unchanged ({moved})"
    );

    let reusing = QwenVlBuilder::new(&dir).build().unwrap();
    let mut dialogue = turn.to_vec();
    let first = reusing
        .clone()
        .into_vlm()
        .generate(
            &ChatRequest::new(dialogue.clone())
                .with_constraint(TaskObjects::constraint())
                .with_max_tokens(32),
        )
        .unwrap();
    dialogue.push(Message::assistant(first.text()));
    dialogue.push(prompts::ambiguity_turn());
    let mut continued = reusing.start(&dialogue).unwrap();
    let mut recomputed = whole.start(&dialogue).unwrap();
    assert!(
        continued.reused_positions() >= 20,
        "turn 2 keeps turn 1's image and text ({} of {} positions reused)",
        continued.reused_positions(),
        continued.positions()
    );
    assert_eq!(recomputed.reused_positions(), 0);
    assert_eq!(continued.positions(), recomputed.positions());
    let diff = largest_difference(continued.logits().unwrap(), recomputed.logits().unwrap());
    assert!(diff < 1e-3, "continued and fresh logits differ by {diff}");
    assert_eq!(reusing.image_encodings(), 1, "the image was encoded once");
}

trait Flipped {
    fn with_flipped(self) -> Arc<Observation>;
}

impl Flipped for Arc<Observation> {
    /// The same picture mirrored left to right (another observation, same colours).
    fn with_flipped(self) -> Arc<Observation> {
        let flipped = image::imageops::flip_horizontal(self.image());
        Arc::new(Observation::new(flipped).unwrap())
    }
}

#[tokio::test]
async fn the_whole_dialogue_runs_to_a_typed_outcome_with_qwen3_vl_pointing() {
    let dir = require_fixture!(FOLDER);
    let model = QwenVlBuilder::new(&dir).build().unwrap();
    assert!(model.name().contains("qwen3-vl"), "{}", model.name());
    let vlm: Arc<dyn Vlm> = Arc::new(model.clone().into_vlm());
    assert_eq!(
        PointingFormat::for_model(&vlm.name()),
        PointingFormat::Qwen3Vl
    );
    let agent = Agent::from_vlm(vlm);
    let user = ScriptedUser::new(["The red one.", "The one on the left.", "That one."]);
    let resolution = agent
        .run(scene(96, 64), "Pick up the block.", &user)
        .await
        .expect("the dialogue runs");
    assert!(!resolution.turns.is_empty(), "{resolution:?}");
    // Random weights: which outcome is noise, but every turn is schema-valid and the outcome typed.
    let _ = resolution.outcome.is_resolved();
    assert_eq!(
        model.image_encodings(),
        1,
        "one image, encoded once for every turn"
    );
}

#[test]
fn the_family_comes_from_model_type() {
    let dir = require_fixture!(FOLDER);
    assert_eq!(vlm_family(&dir).unwrap(), VlmFamily::Qwen3Vl);
    if let Some(llava) = ambres_test_support::fixture(LLAVA) {
        assert_eq!(vlm_family(&llava).unwrap(), VlmFamily::Llava);
    }
    let other = edited_copy(&dir, |d| {
        edit_json(d, "config.json", |j| j["model_type"] = "qwen2_5_vl".into())
    });
    let err = vlm_family(other.path()).unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
    assert!(
        err.to_string().contains("qwen3_vl") && err.to_string().contains("llava"),
        "{err}"
    );
}

/// A copy of the tiny folder in a temporary directory, with `edit` applied to it.
fn edited_copy(dir: &Path, edit: impl FnOnce(&Path)) -> tempfile::TempDir {
    let copy = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        let to = copy.path().join(entry.file_name());
        // The weights are only linked (78 MB); an edit that rewrites them replaces the link.
        if entry.file_name() == "model.safetensors" {
            std::os::unix::fs::symlink(entry.path(), &to).unwrap();
        } else {
            std::fs::copy(entry.path(), &to).unwrap();
        }
    }
    edit(copy.path());
    copy
}

fn edit_json(dir: &Path, name: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join(name);
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
}

fn build_error(dir: &Path) -> Error {
    QwenVlBuilder::new(dir)
        .build()
        .expect_err("the folder is refused")
}

#[test]
fn bad_folders_are_typed_errors_that_name_the_problem() {
    let dir = require_fixture!(FOLDER);
    let check = |err: Error, is_kind: fn(&Error) -> bool, needle: &str| {
        assert!(is_kind(&err), "wrong kind: {err:?}");
        assert!(err.to_string().contains(needle), "{needle:?} not in: {err}");
    };
    let model_file: fn(&Error) -> bool = |e| matches!(e, Error::ModelFile { .. });
    let unsupported: fn(&Error) -> bool = |e| matches!(e, Error::Unsupported { .. });
    let config: fn(&Error) -> bool = |e| matches!(e, Error::Config { .. });

    check(build_error(&dir.join("absent")), model_file, "not a folder");
    for (file, needle) in [
        ("config.json", "config.json"),
        ("preprocessor_config.json", "preprocessor_config.json"),
        ("tokenizer.json", "tokenizer"),
        ("model.safetensors", "model.safetensors"),
    ] {
        let copy = edited_copy(&dir, |d| std::fs::remove_file(d.join(file)).unwrap());
        check(build_error(copy.path()), model_file, needle);
    }
    let not_json = edited_copy(&dir, |d| {
        std::fs::write(d.join("config.json"), "{").unwrap()
    });
    check(build_error(not_json.path()), model_file, "not JSON");
    let not_safetensors = edited_copy(&dir, |d| {
        std::fs::remove_file(d.join("model.safetensors")).unwrap();
        std::fs::write(d.join("model.safetensors"), b"\x08\0\0\0\0\0\0\0{}").unwrap();
    });
    let err = build_error(not_safetensors.path());
    assert!(model_file(&err), "{err:?}");

    type Edit = fn(&mut serde_json::Value);
    type Kind = fn(&Error) -> bool;
    let cases: [(Edit, Kind, &str); 11] = [
        (
            |j| j["model_type"] = "llava".into(),
            unsupported,
            "qwen3_vl",
        ),
        (
            |j| j["text_config"] = serde_json::Value::Null,
            model_file,
            "text_config",
        ),
        (
            |j| j["text_config"]["head_dim"] = 31.into(),
            model_file,
            "head_dim",
        ),
        (
            |j| j["text_config"]["num_key_value_heads"] = 3.into(),
            model_file,
            "num_key_value_heads",
        ),
        (
            |j| j["text_config"]["hidden_size"] = "wide".into(),
            model_file,
            "text_config.hidden_size",
        ),
        (
            |j| j["text_config"]["rope_scaling"]["mrope_section"] = serde_json::json!([6, 5, 4]),
            model_file,
            "mrope_section",
        ),
        (
            |j| j["text_config"]["rope_scaling"]["rope_type"] = "yarn".into(),
            unsupported,
            "rope_type",
        ),
        (
            |j| j["text_config"]["hidden_act"] = "relu2".into(),
            unsupported,
            "hidden_act",
        ),
        (
            |j| j["vision_config"]["num_position_embeddings"] = 15.into(),
            model_file,
            "square",
        ),
        (
            |j| j["vision_config"]["deepstack_visual_indexes"] = serde_json::json!([5]),
            model_file,
            "deepstack",
        ),
        // A deeper tower than the file holds: its third block is missing.
        (
            |j| j["vision_config"]["depth"] = 3.into(),
            model_file,
            "missing tensor `model.visual.blocks.2",
        ),
    ];
    for (edit, kind, needle) in cases {
        let copy = edited_copy(&dir, |d| edit_json(d, "config.json", edit));
        check(build_error(copy.path()), kind, needle);
    }
    let wide = edited_copy(&dir, |d| {
        edit_json(d, "config.json", |j| {
            j["text_config"]["intermediate_size"] = 96.into()
        })
    });
    check(build_error(wide.path()), model_file, "has shape");
    let patch = edited_copy(&dir, |d| {
        edit_json(d, "preprocessor_config.json", |j| {
            j["patch_size"] = 14.into()
        })
    });
    check(build_error(patch.path()), model_file, "patch_size");
    let limits = edited_copy(&dir, |d| {
        edit_json(d, "preprocessor_config.json", |j| {
            j["size"]["longest_edge"] = 10.into()
        })
    });
    check(build_error(limits.path()), model_file, "pixel limits");
    let token = edited_copy(&dir, |d| {
        edit_json(d, "config.json", |j| j["image_token_id"] = 999_999.into())
    });
    check(build_error(token.path()), model_file, "image_token_id");

    check(
        QwenVlBuilder::new(&dir)
            .with_batch_size(0)
            .build()
            .unwrap_err(),
        config,
        "batch_size",
    );
}

#[test]
fn bad_requests_are_typed_errors() {
    let dir = require_fixture!(FOLDER);
    let model = QwenVlBuilder::new(&dir)
        .with_context_size(16)
        .build()
        .unwrap();
    let image = scene(64, 48);
    let err = model
        .start(&[prompts::task_turn(Arc::clone(&image), "Pick up the cube.")])
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err:?}");
    assert!(err.to_string().contains("context"), "{err}");

    let model = QwenVlBuilder::new(&dir).build().unwrap();
    let err = model
        .start(&[Message::user("look: <|image_pad|>")])
        .unwrap_err();
    assert!(matches!(err, Error::Config { .. }), "{err:?}");
    let mut session = model.start(&[Message::user("Hi")]).unwrap();
    assert!(
        session.accept(151_655).is_err(),
        "the image pad is not text"
    );
    assert!(session.accept(10_000_000).is_err());
}
