//! `autograsp inspect`: what a checkpoint holds and whether it is valid.

use std::path::PathBuf;

use anyhow::bail;
use autograsp_loaders::{Checkpoint, ModelWeights};
use clap::Args;

/// Show a checkpoint's configuration, parameter count per part, dtypes and
/// validation result (exit code 2 when it is not a valid decoder checkpoint).
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// The checkpoint file.
    #[arg(value_name = "FILE")]
    file: PathBuf,
}

/// Run `inspect`.
pub fn run(a: InspectArgs) -> anyhow::Result<()> {
    let ckpt = Checkpoint::open(&a.file)?;
    println!(
        "file:      {} ({:.1} MB, {} tensors)",
        a.file.display(),
        ckpt.file_len() as f64 / 1e6,
        ckpt.names().len()
    );
    let weights = match ModelWeights::from_checkpoint(&ckpt) {
        Ok(w) => w,
        Err(e) => {
            println!("validation: FAILED");
            bail!(e);
        }
    };
    let c = &weights.config;
    println!("config:");
    println!(
        "  frame           {}×{} (H×W) → features {}×{}×512",
        c.image_height,
        c.image_width,
        c.feat_h(),
        c.feat_w()
    );
    println!(
        "  d_model         {}   d_inner {}   d_state {}   d_conv {}   dt_rank {}",
        c.d_model,
        c.d_inner(),
        c.d_state,
        c.d_conv,
        c.dt_rank
    );
    println!(
        "  blocks          {} encoder, {} decoder",
        c.n_encoder_layers, c.n_decoder_layers
    );
    println!(
        "  history p       {}   chunk k {}   latent Z {}   joints {}   forces {}",
        c.history, c.chunk, c.latent_dim, c.joints, c.forces
    );
    println!("  sequence        L1 = {}, L2 = {}", c.l1(), c.l2());
    println!(
        "  eps             layer norm {:e}, batch norm {:e}",
        c.layer_norm_eps, c.batch_norm_eps
    );
    println!("parameters:");
    let total: usize = weights.parameter_counts.iter().map(|(_, n)| n).sum();
    for (part, n) in &weights.parameter_counts {
        println!("  {:<14} {:>12}", part.label(), n);
    }
    println!("  {:<14} {:>12}", "total", total);
    let dtypes: Vec<String> = weights
        .dtype_counts
        .iter()
        .map(|(d, n)| format!("{d} × {n}"))
        .collect();
    println!("dtypes:    {}", dtypes.join(", "));
    println!("validation: OK");
    Ok(())
}
