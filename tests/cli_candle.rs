//! The `ambres` binary with the candle backend's vision parts: `ask --backend candle --model DIR` on the tiny
//! llava-hf folder (random weights: its answers are noise but schema-valid) with `--segmenter sam
//! --sam-weights` (the tiny SAM checkpoint), `demo --segmenter sam`, and the refusals of incomplete or
//! misplaced options (exit code 2, before any model is loaded).

use std::path::Path;
use std::process::{Command, Output, Stdio};

use ambres_test_support::require_fixture;

const LLAVA: &str = "models/tiny-llava/tiny-llava-hf";
const IMAGE: &str = "models/tiny-llava/preprocess-input.png";
const SAM: &str = "models/tiny-sam/tiny-sam-vit.safetensors";

fn ambres(args: &[&str], paths: &[(&str, &Path)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_ambres"));
    command.args(args).stdin(Stdio::null());
    for (flag, path) in paths {
        command.arg(flag).arg(path);
    }
    command.output().expect("the ambres binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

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
}

#[test]
fn demo_segments_with_sam() {
    let sam = require_fixture!(SAM);
    let out_dir = tempfile::tempdir().unwrap();
    let out = ambres(
        &["demo", "--segmenter", "sam"],
        &[("--sam-weights", &sam), ("--out", out_dir.path())],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let resolution: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.path().join("resolution.json")).unwrap())
            .unwrap();
    let located = resolution["located"].as_array().unwrap();
    assert!(!located.is_empty(), "{resolution}");
    for object in located {
        assert_eq!(
            object["mask"]["size"],
            serde_json::json!([480, 640]),
            "{object}"
        );
        let score = object["score"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&score), "{object}");
    }
}

/// Arguments, path options, and a piece of the expected error.
type Refusal<'a> = (&'a [&'a str], Vec<(&'a str, &'a Path)>, &'a str);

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
    for (args, paths, needle) in cases {
        let out = ambres(args, &paths);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(needle), "{args:?}: {}", stderr(&out));
    }
}
