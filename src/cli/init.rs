//! `autograsp init`: write a random-weight checkpoint.

use std::path::PathBuf;

use anyhow::bail;
use autograsp_loaders::init::write_random_checkpoint;
use clap::Args;

use super::common::{ConfigArg, DTypeArg};

/// Write a random-weight checkpoint in the contract's layout (realistic
/// initial scales), for trying the engine and benchmarking without a trained
/// model. Random weights make random grasps.
#[derive(Debug, Args)]
pub struct InitArgs {
    /// The model shape.
    #[arg(long, value_enum)]
    config: ConfigArg,
    /// Override the token width d (dt_rank follows as ceil(d/16)).
    #[arg(long, value_name = "N")]
    d_model: Option<usize>,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weights.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: DTypeArg,
    /// The checkpoint to write.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

/// Run `init`.
pub fn run(a: InitArgs) -> anyhow::Result<()> {
    if a.d_model == Some(0) {
        bail!("--d-model must be positive");
    }
    let cfg = a.config.config(a.d_model);
    write_random_checkpoint(&a.out, &cfg, a.seed, a.dtype.into())?;
    let bytes = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {} ({:.1} MB, {:?} config, d = {}, seed {})",
        a.out.display(),
        bytes as f64 / 1e6,
        a.config,
        cfg.d_model,
        a.seed
    );
    Ok(())
}
