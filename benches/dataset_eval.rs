//! Benchmark: generating the default dataset (40 images × 20 tasks = 800 pairs) and evaluating its 400
//! test pairs with the mock scene oracle, through the library and through the `ambres` binary. The target
//! is well under 10 s each in release builds; the ratio column compares each time with that budget.
//!
//! Run: `cargo bench -p ambres --bench dataset_eval`

use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ambres::dataset::{Dataset, GeneratorConfig, generate_dataset};
use ambres::eval::{EvalOptions, EvalRoles, NoProgress, RunInfo, evaluate, load_scenes};
use ambres::mock::SceneOracle;
use ambres::model::Vlm;
use ambres::vlm_roles::VlmRoles;

const BUDGET: Duration = Duration::from_secs(10);

fn row(what: &str, took: Duration) {
    println!(
        "| {what:<58} | {:>8.3} s | {:>5.3} |",
        took.as_secs_f64(),
        took.as_secs_f64() / BUDGET.as_secs_f64()
    );
}

fn cli(args: &[&str]) -> Duration {
    let start = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_ambres"))
        .args(args)
        .output()
        .expect("runs the ambres binary");
    let took = start.elapsed();
    assert!(
        out.status.success(),
        "ambres {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    took
}

fn main() {
    // `cargo bench` passes `--bench`; nothing to parse.
    let tmp = tempfile::tempdir().expect("temporary folder");
    println!("| step | time | ratio to 10 s |");
    println!("|---|---:|---:|");

    let data = tmp.path().join("lib-data");
    let start = Instant::now();
    generate_dataset(&data, &GeneratorConfig::default(), &|| {}).expect("generates");
    row("library: generate_dataset, 800 pairs", start.elapsed());

    let dataset = Dataset::load(&data).expect("loads");
    let test = dataset.split("test").expect("test split");
    let start = Instant::now();
    let scenes = load_scenes(test, None).expect("decodes");
    row("library: load_scenes, 20 test images", start.elapsed());
    let oracle = SceneOracle::with_scenes(scenes.values().map(|s| {
        (
            s.observation.image(),
            s.annotation.clone().expect("annotated"),
        )
    }));
    let vlm: Arc<dyn Vlm> = Arc::new(oracle.into_model().into_vlm());
    let roles = EvalRoles::from_one(Arc::new(VlmRoles::new(vlm)));
    let runtime = tokio::runtime::Runtime::new().expect("runtime");
    for concurrency in [1, 4] {
        let run = RunInfo::new("test", "mock", "vlm", "RGB");
        let options = EvalOptions::default().with_concurrency(concurrency);
        let start = Instant::now();
        let report = runtime
            .block_on(evaluate(test, &scenes, &roles, run, &options, &NoProgress))
            .expect("evaluates");
        let took = start.elapsed();
        assert_eq!(report.metrics.samples, 400);
        row(
            &format!("library: evaluate, 400 test pairs, concurrency {concurrency}"),
            took,
        );
    }

    let cli_data = tmp.path().join("cli-data");
    let cli_data = cli_data.to_str().expect("utf-8 path");
    row(
        "ambres dataset generate --out DIR (800 pairs)",
        cli(&["dataset", "generate", "--out", cli_data]),
    );
    let out = tmp.path().join("cli-eval");
    row(
        "ambres eval --data DIR (400 test pairs, mock)",
        cli(&[
            "eval",
            "--data",
            cli_data,
            "--out",
            out.to_str().expect("utf-8 path"),
        ]),
    );
    let out = tmp.path().join("cli-eval-4");
    row(
        "ambres eval --data DIR --concurrency 4",
        cli(&[
            "eval",
            "--data",
            cli_data,
            "--concurrency",
            "4",
            "--out",
            out.to_str().expect("utf-8 path"),
        ]),
    );
    let out = tmp.path().join("cli-knowno");
    row(
        "ambres eval --classifier knowno --calibrate-on train",
        cli(&[
            "eval",
            "--data",
            cli_data,
            "--classifier",
            "knowno",
            "--calibrate-on",
            "train",
            "--out",
            out.to_str().expect("utf-8 path"),
        ]),
    );
}
