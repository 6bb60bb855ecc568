//! The AmbRes dialogue against an OpenAI-compatible server (feature `http`): vLLM, llama.cpp's
//! `llama-server`, Ollama or OpenAI. The server does the constrained decoding from the JSON Schema the
//! client sends; the client validates every reply. Settings come from the environment, as in the CLI.
//!
//! Run:
//!   export AMBRES_HTTP_BASE_URL=http://localhost:8080/v1   # the server's OpenAI API root
//!   export AMBRES_HTTP_MODEL=...                          # optional: default is the first model it lists
//!   cargo run --features http --example http -- [IMAGE.png] ["TASK"]

use std::sync::Arc;

use ambres::agent::Agent;
use ambres::http::HttpVlmBuilder;
use ambres::model::Vlm;
use ambres::scene::Observation;
use ambres::vlm_roles::VlmRoles;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let image = args.next();
    let task = args
        .next()
        .unwrap_or_else(|| "Put the block in the green bowl.".into());
    // `connect` detects what was not configured (kind, model, log-probabilities) before the first
    // request, so the capabilities the roles read are the server's own.
    let vlm: Arc<dyn Vlm> = Arc::new(HttpVlmBuilder::from_env()?.connect().await?);
    println!("server model: {}", vlm.name());

    let observation = match image {
        Some(path) => Observation::from_path(path)?,
        None => Observation::new(image::RgbImage::from_pixel(
            64,
            64,
            image::Rgb([200, 200, 200]),
        ))?,
    };
    // A text-only server model gets the task without the image instead of an `Unsupported` error.
    let roles = VlmRoles::new(Arc::clone(&vlm)).with_text_only_fallback(true);
    let agent = Agent::builder().with_roles(Arc::new(roles)).build()?;
    let mut episode = agent.assess(Arc::new(observation), &task).await?;
    println!("objects: {:?}", episode.objects());
    if let Some(question) = episode.pending_question().map(str::to_owned) {
        println!("the model asks: {question}");
        episode.resolve("I mean the first one").await?;
        println!("resolved: {:?}", episode.objects());
    }
    for object in episode.locate().await? {
        println!("{}: {:?} px", object.name, object.points);
    }
    Ok(())
}
