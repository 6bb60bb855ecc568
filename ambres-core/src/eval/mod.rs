//! Evaluation: the paper's metrics, a concurrent and resumable runner over a dataset split, and the
//! report (`report.json`, `report.md` in the layout of the paper's Table I).
//!
//! ```no_run
//! # async fn run(roles: ambres_core::eval::EvalRoles) -> ambres_core::Result<()> {
//! use ambres_core::dataset::Dataset;
//! use ambres_core::eval::{EvalOptions, NoProgress, RunInfo, evaluate, load_scenes};
//!
//! let data = Dataset::load("data")?;
//! let test = data.split("test")?;
//! let scenes = load_scenes(test, None)?;
//! let run = RunInfo::new("test", "mock", "vlm", "RGB");
//! let options = EvalOptions::default().with_concurrency(4);
//! let report = evaluate(test, &scenes, &roles, run, &options, &NoProgress).await?;
//! println!("{}", report.to_markdown());
//! # Ok(()) }
//! ```

mod metrics;
mod report;
mod runner;
#[cfg(test)]
pub(crate) use runner::testing;

pub use metrics::{Confusion, Mean, same_set, set_iou};
pub use report::{
    CalibrationSummary, EvalReport, KindMetrics, Metrics, PointResult, RunInfo, SampleResult,
};
pub use runner::{
    EvalOptions, EvalProgress, EvalRoles, EvalScene, EvalScenes, NoProgress, PROGRESS_FILE,
    RUN_FILE, evaluate, evaluate_sample, load_scenes,
};
