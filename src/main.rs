//! The `ambres` command line: `demo`, `ask`, `dataset`, `eval`, `schema`.

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Notice when a robot task is ambiguous, ask, understand the answer, point at the objects.
#[derive(Debug, Parser)]
#[command(name = "ambres", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    // Each subcommand lives in its own module under src/cli/.
}

fn main() -> ExitCode {
    cli::init_tracing();
    let cli = Cli::parse();
    let result: Result<ExitCode, cli::CliError> = match cli.command {};
    match result {
        Ok(code) => code,
        Err(err) => err.report(),
    }
}
