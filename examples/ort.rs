//! The AmbRes dialogue on a vision-language model in the ONNX export layout, run with ONNX Runtime (feature
//! `ort`): turn 1 lists the task's objects, turn 2 judges ambiguity, each reply forced into its JSON Schema by
//! core's guided decoding (the forced keys fast-forwarded in one decoder run), then every object is located
//! and, with `--dinov2`, segmented by the DINOv2 point-to-mask segmenter on its real pretrained weights.
//! ONNX Runtime itself is loaded at run time: `$ORT_DYLIB_PATH`, or the copy `scripts/fixtures.sh` installs.
//!
//! Run (the tiny seeded VLM and the DINOv2 graph from `scripts/fixtures.sh`; the tiny model's weights are
//! random, so its answers are noise, but every reply is schema-valid):
//!   cargo run --release --features ort --example ort -- ~/.cache/ambres/fixtures/onnx/tiny-vlm \
//!     [IMAGE.png] [--dinov2 ~/.cache/ambres/fixtures/onnx/dinov2/vit_s_focus_tokens.onnx]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ambres::agent::Agent;
use ambres::model::Vlm;
use ambres::ort::{DinoBuilder, OrtVlmBuilder};
use ambres::scene::Observation;
use ambres::vlm_roles::VlmRoles;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: ort MODEL_DIR [IMAGE] [--dinov2 GRAPH.onnx]"))?;
    let (mut image, mut dinov2) = (None, None);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--dinov2" => {
                let path = args
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("--dinov2 needs a path"))?;
                dinov2 = Some(PathBuf::from(path));
            }
            path => image = Some(PathBuf::from(path)),
        }
    }
    for line in run(Path::new(&dir), image.as_deref(), dinov2.as_deref()).await? {
        println!("{line}");
    }
    Ok(())
}

/// The dialogue on the model folder `dir` and `image` (default: the folder's `image.png`), segmenting with
/// the DINOv2 graph `dinov2` when given; the lines to print.
pub async fn run(
    dir: &Path,
    image: Option<&Path>,
    dinov2: Option<&Path>,
) -> anyhow::Result<Vec<String>> {
    let model = OrtVlmBuilder::new(dir).build()?;
    let vlm: Arc<dyn Vlm> = Arc::new(model.into_vlm());
    let mut lines = vec![format!("model: {} ({:?})", vlm.name(), vlm.capabilities())];
    let observation =
        Observation::from_path(image.map_or_else(|| dir.join("image.png"), Path::to_path_buf))?;
    let roles = VlmRoles::new(Arc::clone(&vlm)).with_text_only_fallback(true);
    let mut agent = Agent::builder().with_roles(Arc::new(roles));
    if let Some(graph) = dinov2 {
        agent = agent.with_segmenter(Arc::new(DinoBuilder::new(graph).build()?));
    }
    let mut episode = agent
        .build()?
        .assess(Arc::new(observation), "Put the block in the green bowl.")
        .await?;
    lines.push(format!("objects: {:?}", episode.objects()));
    if let Some(question) = episode.pending_question().map(str::to_owned) {
        lines.push(format!("ambiguous; the model asks: {question}"));
        episode.resolve("I mean the red one").await?;
        lines.push(format!("resolved: {:?}", episode.objects()));
    }
    for object in episode.locate().await? {
        lines.push(format!(
            "{}: {:?} px, mask area {:?}, score {:?}",
            object.name, object.points, object.area, object.score
        ));
    }
    Ok(lines)
}
