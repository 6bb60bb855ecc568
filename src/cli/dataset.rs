//! `ambres dataset generate` and `ambres dataset stats`.

use std::path::PathBuf;
use std::process::ExitCode;

use ambres::dataset::{Dataset, GeneratorConfig, StatsTable, dataset_stats, generate_dataset};
use indicatif::{ProgressBar, ProgressStyle};

use super::CliError;

/// Simulated image–task pairs: generate a dataset, or count one.
#[derive(Debug, clap::Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    command: DatasetCommand,
}

#[derive(Debug, clap::Subcommand)]
enum DatasetCommand {
    /// Render tabletop scenes and expand their tasks into image–task pairs, split by image into
    /// train/ and test/ (the released AmbRes layout plus masks, depth and intrinsics).
    Generate(GenerateArgs),
    /// Print the counts of a dataset folder per split, ambiguity kind and label.
    Stats(StatsArgs),
}

#[derive(Debug, clap::Args)]
struct GenerateArgs {
    /// The folder to write (created; must be empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Number of images (scenes).
    #[arg(long, default_value_t = 40)]
    images: usize,
    /// Image–task pairs per image.
    #[arg(long, default_value_t = 20)]
    tasks_per_image: usize,
    /// Fraction of the images that go to the test split.
    #[arg(long, default_value_t = 0.5)]
    test_fraction: f64,
    /// Seed: the same arguments write byte-identical files.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Debug, clap::Args)]
struct StatsArgs {
    /// The dataset folder (one sub-folder per split, each with a data.json).
    dir: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// Runs `ambres dataset …`.
pub fn run(args: DatasetArgs) -> Result<ExitCode, CliError> {
    match args.command {
        DatasetCommand::Generate(a) => generate(a),
        DatasetCommand::Stats(a) => stats(a),
    }
}

fn generate(args: GenerateArgs) -> Result<ExitCode, CliError> {
    let config = GeneratorConfig::default()
        .with_images(args.images)
        .with_tasks_per_image(args.tasks_per_image)
        .with_test_fraction(args.test_fraction)
        .with_seed(args.seed);
    config.validate().map_err(CliError::refused)?;
    let bar = ProgressBar::new(args.images as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {per_sec}  ETA {eta}")
            .map_err(|e| CliError::from(anyhow::anyhow!("progress bar template: {e}")))?,
    );
    let started = std::time::Instant::now();
    let summary = generate_dataset(&args.out, &config, &|| bar.inc(1)).map_err(|e| match e {
        ambres::Error::Config { .. } => CliError::refused(e),
        other => CliError::from(other),
    })?;
    bar.finish_and_clear();
    let total: usize = summary.samples.iter().map(|(_, n)| n).sum();
    println!(
        "wrote {total} image–task pairs to {} in {:.2} s",
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    for ((split, images), (_, samples)) in summary.images.iter().zip(&summary.samples) {
        println!("  {split}: {images} images, {samples} pairs");
    }
    Ok(ExitCode::SUCCESS)
}

fn stats(args: StatsArgs) -> Result<ExitCode, CliError> {
    let data = Dataset::load(&args.dir).map_err(CliError::refused)?;
    let stats = dataset_stats(&data);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        print!("{}", StatsTable(&stats));
    }
    Ok(ExitCode::SUCCESS)
}
