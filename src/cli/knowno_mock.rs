//! A mock policy that answers KnowNo's two prompts by rule, so `ambres eval --backend mock --classifier
//! knowno` runs the whole KnowNo pipeline (options, letter log-probabilities, calibration) offline.
//!
//! It finds the scene by the prompt's object list, grounds the task with the scene oracle's turn-1 rule,
//! and reads the task as meaning each member of an ambiguous generic name (up to four), or itself when
//! nothing is ambiguous. Options prompt → those readings as `A) …` lines. Scoring prompt → first-token
//! log-probabilities that share 97% of the mass among the letters of the readings and 3% among the rest.

use ambres::dataset::SceneAnnotation;
use ambres::knowno::{self, LETTERS, OPTIONS_CUE, SCORING_QUESTION};
use ambres::mock::{IntendedReply, ReplyPolicy, SceneOracle};
use ambres::model::Message;
use ambres::outputs::TaskObjects;
use ambres::{Error, Result};

/// Answers KnowNo prompts about the scenes it knows.
#[derive(Debug)]
pub struct KnowNoOracle {
    scenes: Vec<SceneAnnotation>,
}

impl KnowNoOracle {
    /// An oracle for `scenes` (found by their object lists).
    pub fn new(scenes: Vec<SceneAnnotation>) -> Self {
        KnowNoOracle { scenes }
    }

    fn readings(&self, objects: &[String], task: &str) -> Result<Vec<String>> {
        let scene = self
            .scenes
            .iter()
            .find(|s| s.object_names() == objects)
            .ok_or_else(|| Error::config("the KnowNo mock knows no scene with this object list"))?;
        let turn = Message::user(ambres::prompts::task_text(task));
        let grounded = SceneOracle::new(scene.clone()).reply(&[turn])?.text;
        let grounded: TaskObjects = serde_json::from_str(&grounded)
            .map_err(|e| Error::malformed(grounded.clone(), e.to_string()))?;
        let task = task.trim().trim_end_matches('.');
        let generic = grounded
            .task_objects
            .iter()
            .find_map(|o| scene.ambiguity_map.get(o).map(|members| (o, members)));
        Ok(match generic {
            Some((g, members)) => members
                .iter()
                .take(4)
                .map(|m| task.replacen(&format!("the {g}"), &format!("the {m}"), 1))
                .collect(),
            None => vec![task.to_string()],
        })
    }
}

impl ReplyPolicy for KnowNoOracle {
    fn name(&self) -> &str {
        "knowno-oracle"
    }

    fn reply(&self, messages: &[Message]) -> Result<IntendedReply> {
        let text = messages
            .last()
            .map(Message::joined_text)
            .unwrap_or_default();
        let (objects, task) = knowno::read_scene_header(&text).ok_or_else(|| {
            Error::unsupported("the KnowNo mock answers only KnowNo's options and scoring prompts")
        })?;
        let readings = self.readings(&objects, &task)?;
        if text.trim_end().ends_with(OPTIONS_CUE) {
            let lines: Vec<String> = LETTERS
                .iter()
                .zip(&readings)
                .map(|(l, r)| format!("{l}) {r}"))
                .collect();
            return Ok(IntendedReply::new(lines.join("\n")));
        }
        if !text.contains(SCORING_QUESTION) {
            return Err(Error::unsupported(
                "the KnowNo mock answers only KnowNo's options and scoring prompts",
            ));
        }
        let options = knowno::parse_options(&text);
        let is_reading = |o: &String| readings.iter().any(|r| r.eq_ignore_ascii_case(o));
        let k = options.iter().filter(|o| is_reading(o)).count();
        let rest = LETTERS.len() - k;
        let logprobs: Vec<(String, f32)> = LETTERS
            .iter()
            .zip(&options)
            .map(|(l, o)| {
                let p = if is_reading(o) {
                    0.97 / k as f32
                } else {
                    0.03 / rest.max(1) as f32
                };
                (l.to_string(), p.ln())
            })
            .collect();
        let best = LETTERS
            .iter()
            .zip(&options)
            .find(|(_, o)| is_reading(o))
            .map_or('E', |(l, _)| *l);
        Ok(IntendedReply::new(best.to_string()).with_first_token_logprobs(logprobs))
    }
}
