//! Test helpers for ambres backends, in this workspace and outside it: fixture lookup, golden files
//! ([`assert_golden`]), the [`conformance`] kit, one test per property of the model-layer contract,
//! that every backend runs, and the [`tabletop`] dialogue requests the real-model tests and benches share.
//!
//! Fixtures (real tokenizers, GGUF models, a llama-server binary) are downloaded by `scripts/fixtures.sh`
//! into `$AMBRES_FIXTURES` (default `~/.cache/ambres/fixtures`), never committed. A test asks for one with
//! [`fixture`]: when it is absent the test is skipped with a message, unless `AMBRES_REQUIRE_FIXTURES=1`
//! (set by `scripts/test.sh` and CI), where a missing fixture fails the test.
#![deny(missing_docs)]

pub mod conformance;
pub mod tabletop;

use std::path::{Path, PathBuf};

/// The fixture folder: `$AMBRES_FIXTURES`, else `$AMBRES_CACHE/fixtures`, else `~/.cache/ambres/fixtures`.
pub fn fixtures_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("AMBRES_FIXTURES") {
        return PathBuf::from(dir);
    }
    if let Some(cache) = std::env::var_os("AMBRES_CACHE") {
        return PathBuf::from(cache).join("fixtures");
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("."));
    home.join(".cache/ambres/fixtures")
}

/// Whether missing fixtures must fail tests (`AMBRES_REQUIRE_FIXTURES=1`).
pub fn fixtures_required() -> bool {
    std::env::var("AMBRES_REQUIRE_FIXTURES").is_ok_and(|v| v == "1")
}

/// The path of fixture `relative` (e.g. `tokenizers/qwen3/tokenizer.json`) when it exists.
///
/// When it does not: panics if fixtures are required, else prints a skip notice and returns `None`.
pub fn fixture(relative: &str) -> Option<PathBuf> {
    let path = fixtures_dir().join(relative);
    if path.exists() {
        return Some(path);
    }
    if fixtures_required() {
        panic!(
            "fixture {} is missing; run scripts/fixtures.sh (AMBRES_REQUIRE_FIXTURES=1)",
            path.display()
        );
    }
    eprintln!(
        "skipping: fixture {} is missing (run scripts/fixtures.sh)",
        path.display()
    );
    None
}

/// Compares `actual` with the golden file at `path` exactly; with `AMBRES_UPDATE_GOLDEN=1` it writes the file
/// (and its folder) instead. A missing or different file panics with the path and how to rewrite it.
pub fn assert_golden(path: &Path, actual: &str) {
    if std::env::var("AMBRES_UPDATE_GOLDEN").is_ok_and(|v| v == "1") {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        }
        std::fs::write(path, actual).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        return;
    }
    let expected = std::fs::read_to_string(path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run with AMBRES_UPDATE_GOLDEN=1 to create it",
            path.display()
        )
    });
    assert_eq!(
        actual,
        expected,
        "{} differs (AMBRES_UPDATE_GOLDEN=1 rewrites it)",
        path.display()
    );
}

/// Returns the fixture's path or ends the calling test early (skip) when it is absent and not required.
#[macro_export]
macro_rules! require_fixture {
    ($relative:expr) => {
        match $crate::fixture($relative) {
            Some(path) => path,
            None => return,
        }
    };
}
