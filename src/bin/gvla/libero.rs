//! `gvla libero-plots`: the pictures of `launch_scripts/libero_eval.sh` runs.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use gated_vla::plots::libero::{write, Evaluation};

#[derive(Args)]
pub struct LiberoPlotsArgs {
    /// libero_eval.sh output folders (table.json, episodes.jsonl, traces/), one per suite.
    #[arg(required = true)]
    evals: Vec<PathBuf>,
    /// Where the plots go (default: the first folder).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn libero_plots(args: LiberoPlotsArgs) -> Result<()> {
    let evals = args
        .evals
        .iter()
        .map(|dir| Evaluation::load(dir))
        .collect::<Result<Vec<_>>>()?;
    let out = args.out.unwrap_or_else(|| args.evals[0].clone());
    for file in write(&evals, &out)? {
        println!("{}", file.display());
    }
    Ok(())
}
