//! `autograsp infer`: one forward pass on files.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::{PolicyInput, load_policy};
use autograsp_loaders::{ModelWeights, csv, frame};
use clap::Args;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use super::common::{DeviceArg, format_row};

/// Predict the next k joint targets (degrees) from one frame and a proprio
/// history.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// The decoder checkpoint (safetensors, see MODEL.md).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// The wrist-camera frame (PNG or JPEG; resized bilinearly to the model size).
    #[arg(long, value_name = "FILE")]
    image: PathBuf,
    /// Proprioception history: p rows (oldest first) × 36 columns (6 joint
    /// degrees, then 30 force readings).
    #[arg(long, value_name = "CSV")]
    proprio: PathBuf,
    /// The latent z: one CSV row of Z values (default: zeros).
    #[arg(long, value_name = "CSV", conflicts_with = "sample_latent")]
    latent: Option<PathBuf>,
    /// Sample z ~ N(0, I) with this seed instead of using zeros.
    #[arg(long, value_name = "SEED")]
    sample_latent: Option<u64>,
    /// Where to run.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Print one JSON object `{"actions", "device", "elapsed_ms"}` instead of a table.
    #[arg(long)]
    json: bool,
}

/// Run `infer`.
pub fn run(a: InferArgs) -> anyhow::Result<()> {
    let weights = ModelWeights::load(&a.checkpoint)?;
    let cfg = weights.config.clone();
    let frame = frame::load_frame(&a.image, cfg.image_width, cfg.image_height)?;
    let proprio = csv::read_proprio(&a.proprio, cfg.history, cfg.proprio_width())?;
    let latent = match (&a.latent, a.sample_latent) {
        (Some(path), _) => csv::read_latent(path, cfg.latent_dim)?,
        (None, Some(seed)) => {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            (0..cfg.latent_dim)
                .map(|_| StandardNormal.sample(&mut rng))
                .collect()
        }
        (None, None) => vec![0.0; cfg.latent_dim],
    };
    let mut policy = load_policy(&weights, &super::common::engine_options(a.device)?)?;
    let input = PolicyInput {
        frame: &frame.data,
        proprio: &proprio,
        latent: &latent,
    };
    let start = Instant::now();
    let actions = policy.infer(&input)?;
    let elapsed_ms = start.elapsed().as_secs_f64() * 1e3;
    if a.json {
        let rows: Vec<&[f32]> = (0..actions.chunk).map(|i| actions.row(i)).collect();
        let out = serde_json::json!({
            "actions": rows,
            "device": policy.device(),
            "elapsed_ms": elapsed_ms,
        });
        println!("{out}");
    } else {
        println!(
            "device: {}   inference: {elapsed_ms:.1} ms",
            policy.device()
        );
        println!("step    index   middle     ring    pinky  thumb-f  thumb-r   (degrees)");
        for i in 0..actions.chunk {
            println!("{i:>4} {}", format_row(actions.row(i)));
        }
    }
    Ok(())
}
