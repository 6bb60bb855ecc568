//! The AmbRes dialogue on a local GGUF model through candle, pure Rust (feature `candle`): turn 1 lists the
//! task's objects, turn 2 judges ambiguity, each reply forced into its JSON Schema by core's guided decoding
//! (the fixed keys fast-forwarded with `accept_many`). The text model gets the task as text. The model
//! module is chosen from the GGUF's `general.architecture` (llama, qwen3, gemma3); a SentencePiece GGUF
//! (Gemma) needs its `tokenizer.json`, whose `tokenizer_config.json` beside it gives the chat template.
//!
//! Run (models from `scripts/fixtures.sh`):
//!   cargo run --release --features candle --example candle -- \
//!     ~/.cache/ambres/fixtures/models/SmolLM2-135M-Instruct.Q4_1.gguf
//!   cargo run --release --features candle --example candle -- \
//!     ~/.cache/ambres/fixtures/models/gemma-3-270m-q4_k_m.gguf \
//!     --tokenizer ~/.cache/ambres/fixtures/tokenizers/gemma3/tokenizer.json

use std::sync::Arc;

use ambres::agent::Agent;
use ambres::candle::CandleBuilder;
use ambres::model::Vlm;
use ambres::scene::Observation;
use ambres::vlm_roles::VlmRoles;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let model = args.next().ok_or_else(|| {
        anyhow::anyhow!("usage: candle MODEL.gguf [--tokenizer tokenizer.json] [TASK]")
    })?;
    let mut builder = CandleBuilder::new(model);
    let mut task = "Put the block in the green bowl.".to_owned();
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--tokenizer" => {
                let path = args
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("--tokenizer needs a path"))?;
                builder = builder.with_tokenizer(path);
            }
            text => task = text.to_owned(),
        }
    }
    let model = builder.build()?;
    let vlm: Arc<dyn Vlm> = Arc::new(model.into_vlm());
    println!("model: {} ({:?})", vlm.name(), vlm.capabilities());

    // A text model does not see the image; a blank one stands in for the observation.
    let observation = Observation::new(image::RgbImage::from_pixel(
        64,
        64,
        image::Rgb([200, 200, 200]),
    ))?;
    let roles = VlmRoles::new(Arc::clone(&vlm)).with_text_only_fallback(true);
    let agent = Agent::builder().with_roles(Arc::new(roles)).build()?;
    let episode = agent.assess(Arc::new(observation), &task).await?;
    println!("objects: {:?}", episode.objects());
    match episode.pending_question() {
        Some(question) => println!("ambiguous; the model asks: {question}"),
        None => println!("clear"),
    }
    Ok(())
}
