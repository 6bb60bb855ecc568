//! The `ambres` binary with the candle backend's vision parts: `ask --backend candle --model DIR` on the tiny
//! llava-hf folder (random weights: its answers are noise but schema-valid) with `--segmenter sam
//! --sam-weights` (the tiny SAM checkpoint), `demo --segmenter sam`, and the refusals of incomplete or
//! misplaced options (exit code 2, before any model is loaded); `ask` on the tiny Qwen3-VL folder, and a
//! folder of an unknown family refused.

mod common;

use std::path::Path;

use ambres_test_support::require_fixture;
use common::{Refusal, ambres, assert_random_dialogue_ran, assert_refused, demo_masks, stderr};

const LLAVA: &str = "models/tiny-llava/tiny-llava-hf";
const IMAGE: &str = "models/tiny-llava/preprocess-input.png";
const SAM: &str = "models/tiny-sam/tiny-sam-vit.safetensors";
const QWEN_VL: &str = "models/tiny-qwen3-vl/tiny-qwen3-vl";

#[test]
fn ask_runs_the_dialogue_through_llava_and_segments_with_sam() {
    let (llava, image, sam) = (
        require_fixture!(LLAVA),
        require_fixture!(IMAGE),
        require_fixture!(SAM),
    );
    let out_dir = tempfile::tempdir().unwrap();
    let out = ambres(
        &[
            "ask",
            "--backend",
            "candle",
            "--segmenter",
            "sam",
            "--task",
            "Put the red block in the bowl.",
            "--answer",
            "I mean the red block",
        ],
        &[
            ("--model", &llava),
            ("--image", &image),
            ("--sam-weights", &sam),
            ("--out", out_dir.path()),
        ],
    );
    assert_random_dialogue_ran(&out);
}

#[test]
fn ask_runs_the_dialogue_through_qwen3_vl() {
    let (qwen, image) = (require_fixture!(QWEN_VL), require_fixture!(IMAGE));
    let out_dir = tempfile::tempdir().unwrap();
    let out = ambres(
        &[
            "ask",
            "--backend",
            "candle",
            "--task",
            "Put the red block in the bowl.",
            "--answer",
            "I mean the red block",
        ],
        &[
            ("--model", &qwen),
            ("--image", &image),
            ("--out", out_dir.path()),
        ],
    );
    // Resolved (0), unresolved (4) or nothing in the scene (5): the random model decides which.
    assert!(
        matches!(out.status.code(), Some(0 | 4 | 5)),
        "{:?}: {}",
        out.status,
        stderr(&out)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["turns"][0]["turn"], "ground", "{json}");
    assert!(
        json["turns"][0]["reply"]["task_objects"].is_array(),
        "{json}"
    );

    // A folder of another family is refused before anything runs, naming the families it could be.
    let other = tempfile::tempdir().unwrap();
    std::fs::write(
        other.path().join("config.json"),
        r#"{"model_type": "qwen2_5_vl"}"#,
    )
    .unwrap();
    let out = ambres(
        &["ask", "--backend", "candle", "--task", "Pick up the cube."],
        &[
            ("--model", other.path()),
            ("--image", &image),
            ("--out", out_dir.path()),
        ],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("qwen3_vl") && stderr(&out).contains("llava"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn demo_segments_with_sam() {
    let sam = require_fixture!(SAM);
    demo_masks("sam", &[("--sam-weights", &sam)]);
}

#[test]
fn incomplete_or_misplaced_candle_vision_options_are_refused() {
    let llava = require_fixture!(LLAVA);
    let image = require_fixture!(IMAGE);
    let missing = Path::new("/nonexistent/sam.safetensors");
    let tokenizer = llava.join("tokenizer.json");
    let task = ["ask", "--backend", "candle", "--task", "Pick up the cube."];
    let cases: [Refusal; 4] = [
        (&["demo", "--segmenter", "sam"], vec![], "--sam-weights"),
        (
            &["demo", "--segmenter", "sam"],
            vec![("--sam-weights", missing)],
            "no such checkpoint",
        ),
        (
            &["demo", "--segmenter", "none"],
            vec![("--sam-weights", missing)],
            "--sam-weights is read by --segmenter sam",
        ),
        (
            &task,
            vec![
                ("--image", &image),
                ("--model", &llava),
                ("--tokenizer", &tokenizer),
            ],
            "--tokenizer is for GGUF models",
        ),
    ];
    assert_refused(&cases);
}
