//! `skyfleet curves`: several runs' training curves in one chart.

use crate::curve;
use crate::error::CommandError;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct CurvesArgs {
    /// NAME=DIR pairs: each DIR holds a run's metrics.jsonl.
    #[arg(required = true)]
    pub runs: Vec<String>,
    /// The chart: PNG for a .png name, SVG otherwise.
    #[arg(long, default_value = "curves.png")]
    pub out: PathBuf,
}

pub fn run(args: &CurvesArgs) -> Result<(), CommandError> {
    let mut runs = Vec::new();
    for r in &args.runs {
        let (name, dir) = r
            .split_once('=')
            .ok_or_else(|| refused!("`{r}` is not NAME=DIR"))?;
        runs.push((
            name.to_string(),
            curve::read_metrics(&PathBuf::from(dir).join("metrics.jsonl"))?,
        ));
    }
    curve::draw(&runs, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
