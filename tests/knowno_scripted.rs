//! KnowNo through the real guided-decoding loop: the mock's scripted next-token log-probabilities come
//! back as the option probabilities `softmax(logprob / T)`, and the verdict follows the prediction set.

use std::sync::Arc;

use ambres::knowno::{KnowNo, KnowNoConfig, NOT_LISTED, softmax_with_temperature};
use ambres::mock::{IntendedReply, ScriptedModel, ScriptedPolicy};
use ambres::model::Vlm;
use ambres::outputs::TaskObjects;
use ambres::roles::{AmbiguityClassifier, Dialogue};
use ambres::scene::Observation;

fn knowno(letters: [(&str, f32); 5]) -> KnowNo {
    let policy = ScriptedPolicy::new([
        IntendedReply::new("A) pick up the red block\nB) pick up the blue block"),
        IntendedReply::new("A").with_first_token_logprobs(letters),
    ]);
    let vlm: Arc<dyn Vlm> = Arc::new(ScriptedModel::new(policy).into_vlm());
    KnowNo::new(vlm, KnowNoConfig::default()).unwrap()
}

fn objects() -> Vec<String> {
    vec!["red block".into(), "blue block".into(), "green bowl".into()]
}

#[tokio::test]
async fn scripted_letter_logprobs_become_the_option_probabilities() {
    let letters = [
        ("A", -0.2f32),
        ("B", -1.9),
        ("C", -4.0),
        ("D", -6.0),
        ("E", -8.0),
    ];
    let k = knowno(letters);
    let scored = k.score("Pick up the block.", &objects()).await.unwrap();
    assert_eq!(scored.options.len(), 5);
    assert!(scored.options.iter().any(|o| o == NOT_LISTED));
    assert!(scored.options.iter().any(|o| o == "pick up the red block"));
    let expected = softmax_with_temperature(&letters.map(|(_, l)| f64::from(l)), 5.0);
    for (p, e) in scored.probabilities.iter().zip(&expected) {
        assert!(
            (p - e).abs() < 1e-5,
            "{:?} vs {expected:?}",
            scored.probabilities
        );
    }
}

#[tokio::test]
async fn the_verdict_follows_the_prediction_set() {
    let obs = Arc::new(Observation::new(image::RgbImage::new(8, 8)).unwrap());
    let objects_grounded = TaskObjects {
        task_objects: vec![],
    };
    // The same scores under two thresholds.
    let letters = [
        ("A", -0.2),
        ("B", -0.6),
        ("C", -1.8),
        ("D", -2.0),
        ("E", -2.0),
    ];
    // p ≈ 0.25, 0.23, 0.18, 0.17, 0.17 at T = 5: threshold 1 − 0.8 = 0.2 keeps two → ambiguous.
    let k = knowno(letters).with_qhat(0.8);
    let mut d = Dialogue::new(obs.clone(), "Pick up the block.").with_object_list(objects());
    let v = k.classify(&mut d, &objects_grounded).await.unwrap();
    assert!(v.task_ambiguous, "{v:?}");
    assert!(
        v.clarifying_question
            .starts_with("Which of these do you mean: ")
    );
    // A tighter threshold (qhat 0.76 → 0.24) keeps only A → clear.
    let k = knowno(letters).with_qhat(0.76);
    let mut d = Dialogue::new(obs, "Pick up the block.").with_object_list(objects());
    let v = k.classify(&mut d, &objects_grounded).await.unwrap();
    assert!(!v.task_ambiguous, "{v:?}");
}
