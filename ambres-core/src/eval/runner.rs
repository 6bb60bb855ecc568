//! Running the evaluation protocol over a split: concurrent, resumable, with progress.
//!
//! Each sample: turn 1 (ground) is scored against `task_objects`; turn 2 (classify) against
//! `ambiguity_bool`; for **every** ground-truth-ambiguous sample, whatever turn 2 said, a simulated user
//! answers "I mean the {ground-truth object}" and turn 3 (resolve) is scored against `task_objects_gt`;
//! then each meant object is located in a fresh conversation and scored against its instance mask (an
//! object with no instance mask is counted in `unscored_objects`, not dropped). A turn 3 that keeps the
//! generic name the task left open counts as still ambiguous (`still_ambiguous`). This is the paper's
//! protocol, not the agent's dialogue (which only asks when it judges the task ambiguous).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::metrics::{same_set, set_iou};
use super::report::{EvalReport, PointResult, RunInfo, SampleResult};
use crate::dataset::{InstanceMasks, Sample, SceneAnnotation, Split};
use crate::error::{Error, Result};
use crate::outputs::TaskObjects;
use crate::prompts;
use crate::roles::{AmbiguityClassifier, Dialogue, Grounder, Locator, Resolver, Segmenter};
use crate::scene::Observation;
use crate::segment::{SegmentPrompt, SegmenterExt};

/// The file of finished samples in an output folder, one JSON object per line.
pub const PROGRESS_FILE: &str = "samples.jsonl";
/// The file naming what an output folder's run evaluates.
pub const RUN_FILE: &str = "run.json";

/// The roles an evaluation runs: grounder (turn 1), classifier (turn 2), resolver (turn 3), and optionally
/// a locator.
#[derive(Clone, Debug)]
pub struct EvalRoles {
    grounder: Arc<dyn Grounder>,
    classifier: Arc<dyn AmbiguityClassifier>,
    resolver: Arc<dyn Resolver>,
    locator: Option<Arc<dyn Locator>>,
    segmenter: Option<Arc<dyn Segmenter>>,
}

impl EvalRoles {
    /// Roles from three implementations, no locator.
    pub fn new(
        grounder: Arc<dyn Grounder>,
        classifier: Arc<dyn AmbiguityClassifier>,
        resolver: Arc<dyn Resolver>,
    ) -> Self {
        EvalRoles {
            grounder,
            classifier,
            resolver,
            locator: None,
            segmenter: None,
        }
    }

    /// All four roles from one implementation (such as the VLM roles).
    pub fn from_one<R>(roles: Arc<R>) -> Self
    where
        R: Grounder + AmbiguityClassifier + Resolver + Locator + 'static,
    {
        EvalRoles {
            grounder: roles.clone(),
            classifier: roles.clone(),
            resolver: roles.clone(),
            locator: Some(roles),
            segmenter: None,
        }
    }

    /// Replaces the classifier (e.g. with KnowNo).
    pub fn with_classifier(mut self, classifier: Arc<dyn AmbiguityClassifier>) -> Self {
        self.classifier = classifier;
        self
    }

    /// Sets or removes the segmenter: each located object is then segmented from its points (and box)
    /// and scored by mask IoU against its instance mask.
    pub fn with_segmenter(mut self, segmenter: Option<Arc<dyn Segmenter>>) -> Self {
        self.segmenter = segmenter;
        self
    }

    /// Sets or removes the locator.
    pub fn with_locator(mut self, locator: Option<Arc<dyn Locator>>) -> Self {
        self.locator = locator;
        self
    }
}

/// How a run goes.
#[derive(Clone, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub struct EvalOptions {
    concurrency: usize,
    limit: Option<usize>,
    out: Option<PathBuf>,
    locate: bool,
}

impl Default for EvalOptions {
    /// One sample at a time, every sample, no output folder (nothing resumable), locating on.
    fn default() -> Self {
        EvalOptions {
            concurrency: 1,
            limit: None,
            out: None,
            locate: true,
        }
    }
}

impl EvalOptions {
    /// Evaluates up to `n` samples at once (at least 1). Results do not depend on it.
    pub fn with_concurrency(mut self, n: usize) -> Self {
        self.concurrency = n;
        self
    }

    /// Evaluates only the first `n` samples of the split.
    pub fn with_limit(mut self, n: Option<usize>) -> Self {
        self.limit = n;
        self
    }

    /// Appends each finished sample to `{dir}/samples.jsonl`; a later run with the same folder skips the
    /// samples already there.
    pub fn with_out(mut self, dir: Option<PathBuf>) -> Self {
        self.out = dir;
        self
    }

    /// Whether to run the locator and score points (when masks exist).
    pub fn with_locate(mut self, yes: bool) -> Self {
        self.locate = yes;
        self
    }
}

/// Hears how a run progresses. Called from the task driving the run.
pub trait EvalProgress: Send + Sync {
    /// The run starts: `total` samples, of which `done` were finished by an earlier run.
    fn start(&self, total: usize, done: usize) {
        let _ = (total, done);
    }
    /// One more sample finished.
    fn advance(&self) {}
    /// The run is over.
    fn finish(&self) {}
}

/// A progress listener that ignores everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoProgress;

impl EvalProgress for NoProgress {}

/// One image of a split, decoded once and shared by its samples.
#[derive(Clone, Debug)]
pub struct EvalScene {
    /// The image (with depth and intrinsics when present).
    pub observation: Arc<Observation>,
    /// The annotation, when present.
    pub annotation: Option<SceneAnnotation>,
    /// The instance masks, when present.
    pub instance_masks: Option<InstanceMasks>,
}

/// The decoded images a run needs, by image id.
pub type EvalScenes = BTreeMap<String, Arc<EvalScene>>;

/// Decodes the images of the first `limit` samples (all without a limit).
///
/// Cost: one to three PNG decodes per image.
pub fn load_scenes(split: &Split, limit: Option<usize>) -> Result<EvalScenes> {
    let n = limit.unwrap_or(usize::MAX).min(split.samples().len());
    let ids: BTreeSet<&str> = split.samples()[..n].iter().map(|s| s.id.as_str()).collect();
    let mut scenes = BTreeMap::new();
    for id in ids {
        let files = split.scene(id)?;
        scenes.insert(
            id.to_string(),
            Arc::new(EvalScene {
                observation: Arc::new(files.observation),
                annotation: files.annotation,
                instance_masks: files.instance_masks,
            }),
        );
    }
    Ok(scenes)
}

/// Runs the protocol on one sample. Failed turns are recorded in the result, not returned.
pub async fn evaluate_sample(
    index: usize,
    sample: &Sample,
    kind: crate::dataset::AmbiguityKind,
    scene: &EvalScene,
    roles: &EvalRoles,
    locate: bool,
) -> SampleResult {
    let mut errors = Vec::new();
    let mut dialogue = Dialogue::new(scene.observation.clone(), &sample.task_description)
        .with_object_list(sample.obj_list.clone());
    let predicted_objects = match roles.grounder.ground(&mut dialogue).await {
        Ok(objects) => Some(objects.task_objects),
        Err(e) => {
            errors.push(format!("turn 1: {e}"));
            None
        }
    };
    let iou = set_iou(
        predicted_objects.as_deref().unwrap_or_default(),
        &sample.task_objects,
    );
    let grounded = TaskObjects {
        task_objects: predicted_objects.clone().unwrap_or_default(),
    };
    let (predicted_ambiguous, explanation, question) =
        match roles.classifier.classify(&mut dialogue, &grounded).await {
            Ok(v) => (
                Some(v.task_ambiguous),
                Some(v.explanation),
                Some(v.clarifying_question),
            ),
            Err(e) => {
                errors.push(format!("turn 2: {e}"));
                (None, None, None)
            }
        };
    let (mut answer, mut resolved_objects, mut resolution_success) = (None, None, None);
    let mut still_ambiguous = false;
    if sample.ambiguity_bool {
        resolution_success = Some(false);
        match sample.intended() {
            Some((generic, meant)) => {
                let text = prompts::answer_text(meant);
                match roles.resolver.resolve(&mut dialogue, &text).await {
                    Ok(objects) => {
                        resolution_success = Some(same_set(&objects.task_objects, &sample.task_objects_gt));
                        still_ambiguous = objects.task_objects.iter().any(|o| o == generic);
                        resolved_objects = Some(objects.task_objects);
                    }
                    Err(e) => errors.push(format!("turn 3: {e}")),
                }
                answer = Some(text);
            }
            None => errors.push(
                "turn 3: the sample is labelled ambiguous but names no generic object to answer about".into(),
            ),
        }
    }
    let mut points = Vec::new();
    let mut unscored_objects = Vec::new();
    if let (true, Some(locator)) = (locate, roles.locator.as_ref()) {
        for object in &sample.task_objects_gt {
            let id = scene
                .annotation
                .as_ref()
                .and_then(|a| a.object(object))
                .and_then(|o| o.instance_id);
            let (Some(id), Some(masks)) = (id, scene.instance_masks.as_ref()) else {
                // No instance mask to score against: counted, not silently dropped.
                unscored_objects.push(object.clone());
                continue;
            };
            match locator.locate(&scene.observation, object).await {
                Ok(found) => {
                    let point = found.points.first().copied();
                    let mask_iou = match &roles.segmenter {
                        None => None,
                        Some(_) if found.points.is_empty() => Some(0.0),
                        Some(segmenter) => {
                            let (w, h) = (scene.observation.width(), scene.observation.height());
                            let mut prompt = SegmentPrompt::from_points(&found.points);
                            if let Some(b) = found.bbox {
                                prompt = prompt.with_box(b.clamped(w, h));
                            }
                            match segmenter.segment_best(&scene.observation, &prompt).await {
                                Ok(best) => {
                                    Some(best.map_or(Ok(0.0), |m| m.mask().iou(&masks.mask(id))))
                                }
                                Err(e) => Some(Err(e)),
                            }
                            .map(|r| {
                                r.unwrap_or_else(|e| {
                                    errors.push(format!("segment {object}: {e}"));
                                    0.0
                                })
                            })
                        }
                    };
                    points.push(PointResult {
                        object: object.clone(),
                        point,
                        inside: point.is_some_and(|p| masks.id_at(p) == Some(id)),
                        mask_iou,
                    });
                }
                Err(e) => {
                    errors.push(format!("locate {object}: {e}"));
                    points.push(PointResult {
                        object: object.clone(),
                        point: None,
                        inside: false,
                        mask_iou: roles.segmenter.as_ref().map(|_| 0.0),
                    });
                }
            }
        }
    }
    SampleResult {
        index,
        id: sample.id.clone(),
        task: sample.task_description.clone(),
        kind,
        ambiguous: sample.ambiguity_bool,
        task_objects: sample.task_objects.clone(),
        task_objects_gt: sample.task_objects_gt.clone(),
        predicted_objects,
        predicted_ambiguous,
        explanation,
        question,
        answer,
        resolved_objects,
        iou,
        resolution_success,
        still_ambiguous,
        points,
        unscored_objects,
        errors,
    }
}

/// Reads the finished samples of an earlier run in `dir` (checking it evaluated the same thing), and
/// drops a last line cut off by an interruption.
fn resume(
    dir: &Path,
    run: &RunInfo,
    split: &Split,
    n: usize,
) -> Result<BTreeMap<usize, SampleResult>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let run_path = dir.join(RUN_FILE);
    if run_path.is_file() {
        let text = std::fs::read_to_string(&run_path).map_err(|e| Error::io(&run_path, e))?;
        let earlier: RunInfo = serde_json::from_str(&text).map_err(|e| Error::Dataset {
            path: run_path.clone(),
            reason: format!("bad JSON: {e}"),
        })?;
        if &earlier != run {
            return Err(Error::config(format!(
                "{} holds a run of {} ({}) on `{}`, not of {} ({}) on `{}`; use another --out folder",
                dir.display(),
                earlier.backend,
                earlier.classifier,
                earlier.split,
                run.backend,
                run.classifier,
                run.split
            )));
        }
    } else {
        let text = serde_json::to_string_pretty(run).map_err(|e| Error::config(e.to_string()))?;
        std::fs::write(&run_path, text + "\n").map_err(|e| Error::io(&run_path, e))?;
    }
    let path = dir.join(PROGRESS_FILE);
    let mut done = BTreeMap::new();
    for (line_no, result) in crate::jsonl::read::<SampleResult>(&path)? {
        let matches = split
            .samples()
            .get(result.index)
            .is_some_and(|s| s.id == result.id && s.task_description == result.task);
        if !matches {
            return Err(Error::Dataset {
                path: path.clone(),
                reason: format!(
                    "line {line_no}: sample {} ({:?}) is not in this split; use another --out folder",
                    result.index, result.task
                ),
            });
        }
        if result.index < n {
            done.insert(result.index, result);
        }
    }
    Ok(done)
}

/// Evaluates the first `limit` samples of `split` with `roles`, up to `concurrency` at a time.
///
/// With an output folder, every finished sample is appended to `samples.jsonl` there as soon as it is
/// done, and a re-run skips them; the report is built from both. `scenes` must hold every image the
/// evaluated samples use ([`load_scenes`]).
pub async fn evaluate(
    split: &Split,
    scenes: &EvalScenes,
    roles: &EvalRoles,
    run: RunInfo,
    options: &EvalOptions,
    progress: &dyn EvalProgress,
) -> Result<EvalReport> {
    if options.concurrency == 0 {
        return Err(Error::config("concurrency must be at least 1"));
    }
    let n = options
        .limit
        .unwrap_or(usize::MAX)
        .min(split.samples().len());
    let mut done = match &options.out {
        Some(dir) => resume(dir, &run, split, n)?,
        None => BTreeMap::new(),
    };
    let mut writer = match &options.out {
        Some(dir) => Some(crate::jsonl::Appender::open(&dir.join(PROGRESS_FILE))?),
        None => None,
    };
    let todo: Vec<usize> = (0..n).filter(|i| !done.contains_key(i)).collect();
    for &i in &todo {
        let id = &split.samples()[i].id;
        if !scenes.contains_key(id) {
            return Err(Error::config(format!(
                "no decoded image for `{id}`; load it with load_scenes"
            )));
        }
    }
    progress.start(n, done.len());
    let mut pending = todo.into_iter();
    let mut running = tokio::task::JoinSet::new();
    loop {
        while running.len() < options.concurrency {
            let Some(i) = pending.next() else { break };
            let sample = split.samples()[i].clone();
            let kind = split.kind(&sample);
            let scene = scenes[&sample.id].clone();
            let roles = roles.clone();
            let locate = options.locate;
            running.spawn(async move {
                evaluate_sample(i, &sample, kind, &scene, &roles, locate).await
            });
        }
        let Some(joined) = running.join_next().await else {
            break;
        };
        let result =
            joined.map_err(|e| Error::model("eval", format!("a sample task failed: {e}")))?;
        if let Some(writer) = writer.as_mut() {
            writer.append(&result)?;
        }
        done.insert(result.index, result);
        progress.advance();
    }
    progress.finish();
    Ok(EvalReport::new(run, done.into_values().collect()))
}

/// A progress listener for tests that records what it heard.
#[cfg(test)]
pub(crate) mod testing {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    use super::EvalProgress;

    /// Records `start`'s arguments, counts `advance` calls and notes `finish`.
    #[derive(Default)]
    pub(crate) struct Counting {
        pub(crate) started: Mutex<Option<(usize, usize)>>,
        pub(crate) advanced: AtomicUsize,
        pub(crate) finished: AtomicBool,
    }

    impl EvalProgress for Counting {
        fn start(&self, total: usize, done: usize) {
            *self.started.lock().unwrap() = Some((total, done));
        }
        fn advance(&self) {
            self.advanced.fetch_add(1, Ordering::SeqCst);
        }
        fn finish(&self) {
            self.finished.store(true, Ordering::SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::sync::atomic::Ordering;

    use async_trait::async_trait;

    use super::*;
    use crate::dataset::{Dataset, GeneratorConfig, TabletopConfig, generate_dataset};
    use crate::outputs::AmbiguityVerdict;

    /// The key of an observation in the truth fixtures' maps: the `Arc`'s pointer, not
    /// `Observation::id()`, because two scenes may hold the same pixels (the generator does not reject a
    /// repeated layout and a loaded dataset may list one image twice) and the runner hands each dialogue
    /// its scene's own `Arc`.
    fn observation_key(observation: &Arc<Observation>) -> usize {
        Arc::as_ptr(observation) as usize
    }

    /// `value` of every scene, by [`observation_key`] of its observation.
    fn by_observation<T>(
        scenes: &EvalScenes,
        value: impl Fn(&EvalScene) -> T,
    ) -> HashMap<usize, T> {
        scenes
            .values()
            .map(|s| (observation_key(&s.observation), value(s)))
            .collect()
    }

    /// Roles that answer from the ground truth (looked up by task and image), optionally wrong.
    #[derive(Debug)]
    struct TruthRoles {
        /// By `id|task`: samples sharing an image and a task differ only in the object meant.
        samples: HashMap<String, Vec<Sample>>,
        images: HashMap<usize, SceneAnnotation>,
        always_clear: bool,
    }

    impl TruthRoles {
        fn new(split: &Split, scenes: &EvalScenes, always_clear: bool) -> Arc<Self> {
            let mut samples: HashMap<String, Vec<Sample>> = HashMap::new();
            for s in split.samples() {
                samples
                    .entry(format!("{}|{}", s.id, s.task_description))
                    .or_default()
                    .push(s.clone());
            }
            Arc::new(TruthRoles {
                samples,
                images: by_observation(scenes, |s| s.annotation.clone().unwrap()),
                always_clear,
            })
        }
        fn samples(&self, d: &Dialogue) -> &[Sample] {
            let id = &self.images[&observation_key(d.observation())].id;
            &self.samples[&format!("{id}|{}", d.task())]
        }
        fn sample(&self, d: &Dialogue) -> &Sample {
            &self.samples(d)[0]
        }
    }

    #[async_trait]
    impl Grounder for TruthRoles {
        async fn ground(&self, d: &mut Dialogue) -> Result<TaskObjects> {
            Ok(TaskObjects {
                task_objects: self.sample(d).task_objects.clone(),
            })
        }
    }
    #[async_trait]
    impl AmbiguityClassifier for TruthRoles {
        async fn classify(&self, d: &mut Dialogue, _: &TaskObjects) -> Result<AmbiguityVerdict> {
            Ok(AmbiguityVerdict {
                task_ambiguous: !self.always_clear && self.sample(d).ambiguity_bool,
                explanation: String::new(),
                clarifying_question: String::new(),
            })
        }
    }
    #[async_trait]
    impl Resolver for TruthRoles {
        async fn resolve(&self, d: &mut Dialogue, answer: &str) -> Result<TaskObjects> {
            let s = self
                .samples(d)
                .iter()
                .find(|s| answer == prompts::answer_text(s.intended().unwrap().1))
                .expect("the answer is about one of the samples of this task");
            Ok(TaskObjects {
                task_objects: s.task_objects_gt.clone(),
            })
        }
    }
    #[async_trait]
    impl Locator for TruthRoles {
        async fn locate(
            &self,
            o: &Arc<Observation>,
            object: &str,
        ) -> Result<crate::pointing::Location> {
            let ann = &self.images[&observation_key(o)];
            Ok(crate::pointing::Location::from_points(
                ann.object(object).map(|o| o.center).into_iter().collect(),
            ))
        }
    }

    /// Segments from the scenes' instance masks (looked up by image); `spoiled` drops the mask's top half.
    #[derive(Debug)]
    struct TruthSegmenter {
        masks: HashMap<usize, InstanceMasks>,
        spoiled: bool,
    }

    impl TruthSegmenter {
        fn new(scenes: &EvalScenes, spoiled: bool) -> Arc<Self> {
            Arc::new(TruthSegmenter {
                masks: by_observation(scenes, |s| s.instance_masks.clone().unwrap()),
                spoiled,
            })
        }
    }

    #[async_trait]
    impl Segmenter for TruthSegmenter {
        fn name(&self) -> String {
            "truth".into()
        }

        async fn segment(
            &self,
            o: &Arc<Observation>,
            prompt: &SegmentPrompt,
        ) -> Result<Vec<crate::segment::ScoredMask>> {
            let masks = &self.masks[&observation_key(o)];
            let Some(id) = prompt.foreground().find_map(|p| masks.id_at(p)) else {
                return Ok(Vec::new());
            };
            let mask = masks.mask(id);
            let mask = if self.spoiled {
                let b = mask.bounding_box().unwrap();
                let middle = (b.y0() + b.y1()) / 2.0;
                let w = mask.width() as usize;
                let bits = mask
                    .bits()
                    .iter()
                    .enumerate()
                    .map(|(i, &bit)| bit && (i / w) as f32 >= middle)
                    .collect();
                crate::scene::Mask::new(mask.width(), mask.height(), bits)?
            } else {
                mask
            };
            Ok(vec![crate::segment::ScoredMask::new(mask, 0.9)?])
        }
    }

    #[tokio::test]
    async fn a_truthful_segmenter_scores_mask_iou_one_and_a_spoiled_one_falls() {
        let (_dir, data) = dataset();
        let split = data.split("test").unwrap();
        let scenes = load_scenes(split, None).unwrap();
        let truth = TruthRoles::new(split, &scenes, false);
        let without = evaluate(
            split,
            &scenes,
            &EvalRoles::from_one(Arc::clone(&truth)),
            run(),
            &EvalOptions::default(),
            &NoProgress,
        )
        .await
        .unwrap();
        assert_eq!((without.metrics.mask_iou, without.metrics.masks), (None, 0));
        let mut ious = Vec::new();
        for spoiled in [false, true] {
            let roles = EvalRoles::from_one(Arc::clone(&truth))
                .with_segmenter(Some(TruthSegmenter::new(&scenes, spoiled)));
            let report = evaluate(
                split,
                &scenes,
                &roles,
                run(),
                &EvalOptions::default(),
                &NoProgress,
            )
            .await
            .unwrap();
            assert_eq!(report.metrics.masks, report.metrics.points);
            assert!(report.samples.iter().all(|s| s.errors.is_empty()));
            ious.push(report.metrics.mask_iou.unwrap());
            if !spoiled {
                for k in &report.by_kind {
                    assert!(k.mask_iou.is_none_or(|v| v == 1.0), "{k:?}");
                }
            }
        }
        assert_eq!(ious[0], 1.0);
        // Half of each mask is gone: IoU near 0.5, and below 1 for certain.
        assert!(ious[1] > 0.3 && ious[1] < 0.7, "{ious:?}");
    }

    use super::testing::Counting;

    fn dataset() -> (tempfile::TempDir, Dataset) {
        let dir = tempfile::tempdir().unwrap();
        let config = GeneratorConfig::default()
            .with_images(2)
            .with_tasks_per_image(10)
            .with_test_fraction(1.0)
            .with_seed(5)
            .with_tabletop(TabletopConfig::default().with_size(160, 120));
        generate_dataset(&dir.path().join("data"), &config, &|| {}).unwrap();
        let data = Dataset::load(dir.path().join("data")).unwrap();
        (dir, data)
    }

    fn run() -> RunInfo {
        RunInfo::new("test", "truth", "vlm", "RGB")
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn truthful_roles_score_one_everywhere_and_concurrency_changes_nothing() {
        let (_dir, data) = dataset();
        let split = data.split("test").unwrap();
        let scenes = load_scenes(split, None).unwrap();
        let roles = EvalRoles::from_one(TruthRoles::new(split, &scenes, false));
        let one = evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &EvalOptions::default(),
            &NoProgress,
        )
        .await
        .unwrap();
        let m = &one.metrics;
        assert_eq!(m.samples, 20);
        assert_eq!(
            (
                m.iou,
                m.precision,
                m.recall,
                m.f1,
                m.resolution_success,
                m.point_accuracy
            ),
            (Some(1.0), 1.0, 1.0, 1.0, Some(1.0), Some(1.0))
        );
        assert!(m.points >= 20 && m.resolution_samples > 0);
        let four = evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &EvalOptions::default().with_concurrency(4),
            &NoProgress,
        )
        .await
        .unwrap();
        assert_eq!(one, four);

        let wrong = EvalRoles::from_one(TruthRoles::new(split, &scenes, true));
        let bad = evaluate(
            split,
            &scenes,
            &wrong,
            run(),
            &EvalOptions::default(),
            &NoProgress,
        )
        .await
        .unwrap();
        assert_eq!((bad.metrics.recall, bad.metrics.f1), (0.0, 0.0));
        // Resolution is scored whatever turn 2 said.
        assert_eq!(bad.metrics.resolution_success, Some(1.0));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_interrupted_run_resumes_where_it_stopped() {
        let (dir, data) = dataset();
        let split = data.split("test").unwrap();
        let scenes = load_scenes(split, None).unwrap();
        let roles = EvalRoles::from_one(TruthRoles::new(split, &scenes, false));
        let out = dir.path().join("out");
        let options = EvalOptions::default().with_out(Some(out.clone()));
        // First run stops after 7 samples; simulate a cut-off write after them.
        evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &options.clone().with_limit(Some(7)),
            &NoProgress,
        )
        .await
        .unwrap();
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(out.join(PROGRESS_FILE))
            .unwrap();
        std::io::Write::write_all(&mut f, b"{\"index\": 9, \"id\"").unwrap();
        drop(f);
        let progress = Counting::default();
        let resumed = evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &options.clone().with_concurrency(3),
            &progress,
        )
        .await
        .unwrap();
        assert_eq!(*progress.started.lock().unwrap(), Some((20, 7)));
        assert_eq!(progress.advanced.load(Ordering::SeqCst), 13);
        let fresh = evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &EvalOptions::default(),
            &NoProgress,
        )
        .await
        .unwrap();
        assert_eq!(resumed, fresh);
        let lines = std::fs::read_to_string(out.join(PROGRESS_FILE)).unwrap();
        assert_eq!(lines.lines().count(), 20);

        // A folder of another run is refused.
        let other = RunInfo::new("test", "other", "vlm", "RGB");
        let err = evaluate(split, &scenes, &roles, other, &options, &NoProgress)
            .await
            .unwrap_err();
        assert!(
            matches!(err, Error::Config { .. }) && err.to_string().contains("another --out"),
            "{err}"
        );
        let err = evaluate(
            split,
            &scenes,
            &roles,
            run(),
            &EvalOptions::default().with_concurrency(0),
            &NoProgress,
        )
        .await
        .unwrap_err();
        assert!(matches!(err, Error::Config { .. }));
    }
}
