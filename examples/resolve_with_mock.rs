//! Resolves an ambiguous task with the library API and the mock backend: a generated tabletop scene,
//! the scene oracle behind core's real guided-decoding loop, one clarifying question and its answer,
//! then the objects located in pixels and in the camera frame. No downloads.
//!
//! Run: `cargo run --example resolve_with_mock`

use std::sync::Arc;

use ambres::agent::{Agent, Assessment};
use ambres::dataset::tabletop::{TabletopConfig, TabletopScene};
use ambres::mock::SceneOracle;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    // A seeded scene (three blocks of different colours and two bowls) with its annotation.
    let scene = TabletopScene::generate(&TabletopConfig::default(), 1)?;
    let observation = Arc::new(scene.observation().clone());

    // The mock model answers from the annotation, through the same decoding loop as a real model.
    let vlm = SceneOracle::new(scene.annotation().clone())
        .into_model()
        .into_vlm();
    let agent = Agent::from_vlm(Arc::new(vlm));

    // Turns 1 and 2: which objects does the task name, and is it ambiguous here?
    let mut episode = agent
        .assess(observation, "Put the block in the pink bowl.")
        .await?;
    if let Assessment::Ambiguous {
        explanation,
        question,
        ..
    } = episode.assessment()
    {
        println!("{explanation}. {question}");
        // Turn 3: the person's answer.
        episode.resolve("I mean the red one").await?;
    }
    println!("objects: {:?}", episode.objects());

    // One fresh locator conversation per object: Molmo-style points, converted to pixels.
    for object in episode.locate().await? {
        println!(
            "{}: {:?} px, {:?} m",
            object.name, object.points, object.point_3d
        );
    }
    Ok(())
}
