//! The `ambres` binary with the ONNX Runtime backend: `ask` and `eval --backend ort --model DIR` on the tiny
//! seeded VLM (scripts/make_tiny_onnx_vlm.py: random weights, so its answers are noise but schema-valid),
//! `demo --segmenter sam2|dinov2` (the tiny SAM2 graphs, the real DINOv2 weights), and the refusals of
//! incomplete or misplaced options (exit code 2, before any model is loaded); and `examples/ort.rs`.

mod common;

use std::path::{Path, PathBuf};

use ambres_test_support::require_fixture;
use common::{Refusal, ambres, assert_random_dialogue_ran, assert_refused, demo_masks, stderr};

#[path = "../examples/ort.rs"]
#[allow(dead_code)]
mod ort_example;

const TINY_VLM: &str = "onnx/tiny-vlm/reference.json";
const SAM2_ENCODER: &str = "onnx/tiny-sam2/encoder.onnx";
const SAM2_DECODER: &str = "onnx/tiny-sam2/decoder.onnx";
const DINOV2: &str = "onnx/dinov2/vit_s_focus_tokens.onnx";

fn vlm_dir(reference: PathBuf) -> PathBuf {
    reference.parent().unwrap().to_path_buf()
}

#[test]
fn ask_runs_the_dialogue_through_the_onnx_vlm() {
    let dir = vlm_dir(require_fixture!(TINY_VLM));
    let out_dir = tempfile::tempdir().unwrap();
    let out = ambres(
        &[
            "ask",
            "--backend",
            "ort",
            "--threads",
            "1",
            "--task",
            "Put the red block in the bowl.",
            "--answer",
            "I mean the red block",
        ],
        &[
            ("--model", &dir),
            ("--image", &dir.join("image.png")),
            ("--out", out_dir.path()),
        ],
    );
    assert_random_dialogue_ran(&out);
}

#[test]
fn eval_runs_through_the_onnx_vlm() {
    let dir = vlm_dir(require_fixture!(TINY_VLM));
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    let out = ambres(
        &[
            "dataset",
            "generate",
            "--images",
            "2",
            "--tasks-per-image",
            "2",
        ],
        &[("--out", &data)],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let report = work.path().join("report");
    let out = ambres(
        &[
            "eval",
            "--backend",
            "ort",
            "--threads",
            "1",
            "--split",
            "test",
            "--limit",
            "2",
        ],
        &[("--model", &dir), ("--data", &data), ("--out", &report)],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["run"]["backend"], "ort:tiny-vlm");
    assert_eq!(json["metrics"]["samples"], 2);
}

#[test]
fn demo_segments_with_sam2_and_dinov2() {
    let encoder = require_fixture!(SAM2_ENCODER);
    let decoder = require_fixture!(SAM2_DECODER);
    let dinov2 = require_fixture!(DINOV2);
    demo_masks(
        "sam2",
        &[("--sam2-encoder", &encoder), ("--sam2-decoder", &decoder)],
    );
    // Real weights: a mask of some area with a similarity score below the mock's 1.0.
    for object in demo_masks("dinov2", &[("--dinov2-model", &dinov2)]) {
        assert!(object["area"].as_u64().unwrap() > 100, "{object}");
        assert!(object["score"].as_f64().unwrap() < 1.0, "{object}");
    }
}

#[test]
fn incomplete_or_misplaced_ort_options_are_refused() {
    let image = vlm_dir(require_fixture!(TINY_VLM)).join("image.png");
    let missing = Path::new("/nonexistent/graph.onnx");
    let cases: [Refusal; 7] = [
        (
            &["demo", "--segmenter", "sam2"],
            vec![("--sam2-encoder", missing)],
            "--sam2-decoder",
        ),
        (
            &["demo", "--segmenter", "sam2"],
            vec![("--sam2-encoder", missing), ("--sam2-decoder", missing)],
            "no such ONNX file",
        ),
        (
            &["demo", "--segmenter", "dinov2"],
            vec![("--sam2-encoder", missing)],
            "--sam2-encoder is read by --segmenter sam2",
        ),
        (
            &["ask", "--backend", "ort", "--task", "Pick up the cube."],
            vec![("--image", &image)],
            "needs --model DIR",
        ),
        (
            &["ask", "--backend", "mock", "--task", "Pick up the cube."],
            vec![("--image", &image), ("--model", missing)],
            "--model is an option of",
        ),
        (
            &[
                "ask",
                "--backend",
                "mock",
                "--ctx",
                "512",
                "--task",
                "Pick up the cube.",
            ],
            vec![("--image", &image)],
            "--ctx is an option of",
        ),
        (
            &[
                "ask",
                "--backend",
                "ort",
                "--ctx",
                "0",
                "--task",
                "Pick up the cube.",
            ],
            vec![("--image", &image), ("--model", missing)],
            "--ctx",
        ),
    ];
    assert_refused(&cases);
}

#[test]
fn ctx_sets_the_onnx_vlm_context() {
    let dir = vlm_dir(require_fixture!(TINY_VLM));
    let out_dir = tempfile::tempdir().unwrap();
    let ask = |ctx: &str| {
        ambres(
            &[
                "ask",
                "--backend",
                "ort",
                "--threads",
                "1",
                "--ctx",
                ctx,
                "--task",
                "Put the red block in the bowl.",
                "--answer",
                "I mean the red block",
            ],
            &[
                ("--model", &dir),
                ("--image", &dir.join("image.png")),
                ("--out", out_dir.path()),
            ],
        )
    };
    // The image alone takes 16 positions: a context of 20 leaves no room for the prompt.
    let out = ask("20");
    assert!(!out.status.success(), "{:?}", out.status);
    assert!(stderr(&out).contains("context of 20"), "{}", stderr(&out));
    assert_random_dialogue_ran(&ask("1024"));
}

#[tokio::test]
async fn the_ort_example_runs_the_dialogue_with_a_dinov2_segmenter() {
    let dir = vlm_dir(require_fixture!(TINY_VLM));
    let dinov2 = require_fixture!(DINOV2);
    let lines = ort_example::run(&dir, None, Some(&dinov2)).await.unwrap();
    assert!(lines[0].starts_with("model: ort:tiny-vlm"), "{lines:?}");
    assert!(lines[1].starts_with("objects: ["), "{lines:?}");
    // Every located object with a point has a DINOv2 mask.
    for line in lines.iter().filter(|l| l.contains(" px, mask area ")) {
        assert!(
            line.contains("[Point") == line.contains("mask area Some("),
            "{line}"
        );
    }
}
