//! `skyfleet reproduce`: the paper's experiments with the shipped models.

use super::progress_bar;
use crate::error::CommandError;
use crate::reproduce;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct ReproduceArgs {
    #[arg(long)]
    pub out: PathBuf,
    /// Small budgets (one episode a point, short episodes, fewer sweep
    /// points): tests the pipeline in minutes; not the paper's figures.
    #[arg(long)]
    pub quick: bool,
    /// Where the shipped models are.
    #[arg(long, default_value = "models")]
    pub models: PathBuf,
    /// Evaluations run at once (default: one a core).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: &ReproduceArgs) -> Result<(), CommandError> {
    let bar = progress_bar(0, "evaluations", false);
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let report = reproduce::run(
        &reproduce::Options {
            out: args.out.clone(),
            models: args.models.clone(),
            quick: args.quick,
            threads,
        },
        &bar,
    );
    bar.finish_and_clear();
    println!("wrote {}", report?.display());
    Ok(())
}
