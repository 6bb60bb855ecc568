//! The evaluation protocol end to end through the facade, with the mock scene oracle behind the real
//! guided-decoding loop: every metric is 1.0 on a generated test split, and deliberately wrong oracles make
//! the metrics fall where they should.

use std::sync::Arc;

use ambres::dataset::{Dataset, GeneratorConfig, Split, TabletopConfig, generate_dataset};
use ambres::eval::{
    EvalOptions, EvalReport, EvalRoles, EvalScenes, NoProgress, RunInfo, evaluate, load_scenes,
};
use ambres::mock::{IntendedReply, MockModel, ReplyPolicy, SceneOracle};
use ambres::model::{Message, Vlm};
use ambres::outputs::{AmbiguityVerdict, TaskObjects};
use ambres::vlm_roles::VlmRoles;

fn dataset() -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    let config = GeneratorConfig::default()
        .with_images(4)
        .with_tasks_per_image(12)
        .with_seed(21)
        .with_tabletop(
            TabletopConfig::default()
                .with_size(320, 240)
                .with_duplicate_probability(0.9),
        );
    generate_dataset(&dir.path().join("data"), &config, &|| {}).unwrap();
    let data = Dataset::load(dir.path().join("data")).unwrap();
    (dir, data)
}

fn oracle(scenes: &EvalScenes) -> SceneOracle {
    SceneOracle::with_scenes(
        scenes
            .values()
            .map(|s| (s.observation.image(), s.annotation.clone().unwrap())),
    )
}

async fn run_with(policy: impl ReplyPolicy, split: &Split, scenes: &EvalScenes) -> EvalReport {
    let vlm: Arc<dyn Vlm> = Arc::new(MockModel::new(policy).into_vlm());
    let roles = EvalRoles::from_one(Arc::new(VlmRoles::new(vlm)));
    let run = RunInfo::new(split.name(), "mock", "vlm", "RGB");
    let options = EvalOptions::default().with_concurrency(3);
    evaluate(split, scenes, &roles, run, &options, &NoProgress)
        .await
        .unwrap()
}

/// Wraps the oracle and spoils one turn.
#[derive(Debug)]
struct Spoiled {
    inner: SceneOracle,
    spoil: Spoil,
}

#[derive(Debug, Clone, Copy)]
enum Spoil {
    /// Turn 2 says the opposite.
    FlipVerdict,
    /// Turn 3 answers with the other instance of the generic name.
    WrongResolution,
    /// The locator points at the image corner.
    MissPoints,
}

impl ReplyPolicy for Spoiled {
    fn name(&self) -> &str {
        "spoiled-oracle"
    }

    fn reply(&self, messages: &[Message]) -> ambres::Result<IntendedReply> {
        let reply = self.inner.reply(messages)?;
        let last = messages
            .last()
            .map(Message::joined_text)
            .unwrap_or_default();
        let text = match self.spoil {
            Spoil::FlipVerdict if last.trim() == "Is the task ambiguous?" => {
                let mut v: AmbiguityVerdict = serde_json::from_str(&reply.text).unwrap();
                v.task_ambiguous = !v.task_ambiguous;
                serde_json::to_string(&v).unwrap()
            }
            Spoil::WrongResolution if last.starts_with("I mean the ") => {
                let mut objects: TaskObjects = serde_json::from_str(&reply.text).unwrap();
                objects.task_objects.reverse();
                objects.task_objects.push("no such object".into());
                serde_json::to_string(&objects).unwrap()
            }
            Spoil::MissPoints if last.starts_with("Find the ") => {
                r#"<point x="0.1" y="0.1" alt="x">x</point>"#.to_string()
            }
            _ => reply.text,
        };
        Ok(IntendedReply::new(text))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_scene_oracle_scores_one_on_every_metric() {
    let (_dir, data) = dataset();
    let split = data.split("test").unwrap();
    let scenes = load_scenes(split, None).unwrap();
    let report = run_with(oracle(&scenes), split, &scenes).await;
    let m = &report.metrics;
    assert_eq!(m.samples, split.samples().len());
    assert!(m.resolution_samples > 0 && m.points > 0, "{m:?}");
    assert_eq!(
        m.failed_samples,
        0,
        "{:?}",
        report.samples.iter().find(|s| !s.errors.is_empty())
    );
    assert_eq!(m.iou, Some(1.0));
    assert_eq!((m.precision, m.recall, m.f1), (1.0, 1.0, 1.0));
    assert_eq!(m.resolution_success, Some(1.0));
    assert_eq!(m.point_accuracy, Some(1.0));
    for k in &report.by_kind {
        assert!(k.samples > 0, "kind {:?} missing from the split", k.kind);
        assert_eq!(k.classification_accuracy, Some(1.0));
    }
    assert!(
        report
            .to_markdown()
            .contains("| 1.00 | 1.00 | 1.00 | 1.00 | 1.00 |")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_oracles_make_the_metrics_fall() {
    let (_dir, data) = dataset();
    let split = data.split("test").unwrap();
    let scenes = load_scenes(split, None).unwrap();

    let flipped = run_with(
        Spoiled {
            inner: oracle(&scenes),
            spoil: Spoil::FlipVerdict,
        },
        split,
        &scenes,
    )
    .await;
    let m = &flipped.metrics;
    assert_eq!((m.precision, m.recall, m.f1), (0.0, 0.0, 0.0), "{m:?}");
    assert_eq!(m.iou, Some(1.0), "grounding is untouched");
    // Resolution is scored on every ground-truth-ambiguous sample, whatever turn 2 said.
    assert_eq!(m.resolution_success, Some(1.0));

    let wrong = run_with(
        Spoiled {
            inner: oracle(&scenes),
            spoil: Spoil::WrongResolution,
        },
        split,
        &scenes,
    )
    .await;
    assert_eq!(wrong.metrics.resolution_success, Some(0.0));
    assert_eq!(wrong.metrics.f1, 1.0);

    let missed = run_with(
        Spoiled {
            inner: oracle(&scenes),
            spoil: Spoil::MissPoints,
        },
        split,
        &scenes,
    )
    .await;
    assert_eq!(missed.metrics.point_accuracy, Some(0.0));
}
