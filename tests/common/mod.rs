//! Helpers shared by the `ambres` binary's tests of the model backends (`cli_candle.rs`, `cli_ort.rs`): run
//! the binary, check what a random-weight dialogue and `demo` with a segmenter leave, check refusals.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output, Stdio};

/// Runs the `ambres` binary with `args`, then each `(flag, path)` pair, and no stdin.
pub fn ambres(args: &[&str], paths: &[(&str, &Path)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_ambres"));
    command.args(args).stdin(Stdio::null());
    for (flag, path) in paths {
        command.arg(flag).arg(path);
    }
    command.output().expect("the ambres binary runs")
}

/// The run's stderr as text.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// An `ask` through a random-weight model ran the dialogue: its answers are noise but schema-valid, so it
/// exits resolved (0), unresolved (4) or with nothing in the scene (5), and turn 1 on stdout is `ground`
/// with a `task_objects` array.
pub fn assert_random_dialogue_ran(out: &Output) {
    assert!(
        matches!(out.status.code(), Some(0 | 4 | 5)),
        "{:?}: {}",
        out.status,
        stderr(out)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["turns"][0]["turn"], "ground", "{json}");
    assert!(
        json["turns"][0]["reply"]["task_objects"].is_array(),
        "{json}"
    );
}

/// `demo --segmenter SEGMENTER` with `paths` (`--out` added): it succeeds and every located object has a
/// mask of the scene's size and a score in [0, 1]. Returns the located objects.
pub fn demo_masks(segmenter: &str, paths: &[(&str, &Path)]) -> Vec<serde_json::Value> {
    let out_dir = tempfile::tempdir().unwrap();
    let mut paths = paths.to_vec();
    paths.push(("--out", out_dir.path()));
    let out = ambres(&["demo", "--segmenter", segmenter], &paths);
    assert!(out.status.success(), "{}", stderr(&out));
    let resolution: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.path().join("resolution.json")).unwrap())
            .unwrap();
    let located = resolution["located"].as_array().unwrap().clone();
    assert!(!located.is_empty(), "{resolution}");
    for object in &located {
        assert_eq!(
            object["mask"]["size"],
            serde_json::json!([480, 640]),
            "{object}"
        );
        let score = object["score"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&score), "{object}");
    }
    located
}

/// Arguments, path options, and a piece of the expected error.
pub type Refusal<'a> = (&'a [&'a str], Vec<(&'a str, &'a Path)>, &'a str);

/// Each case is refused: exit code 2 (before any model is loaded), its piece of text on stderr.
pub fn assert_refused(cases: &[Refusal]) {
    for (args, paths, needle) in cases {
        let out = ambres(args, paths);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(needle), "{args:?}: {}", stderr(&out));
    }
}
