//! `autograsp demo`: the main job on embedded defaults, runnable on a fresh
//! clone with no file.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::{PolicyInput, load_policy};
use autograsp_loaders::ModelConfig;
use clap::Args;

use super::common::{ConfigArg, DeviceArg, format_row, model_weights};

/// Run the decoder on a synthetic wrist-camera frame and proprio history
/// with a random-weight paper-size model (or --checkpoint), and print the
/// predicted joint targets and the timing. Random weights make random grasps.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Use this checkpoint instead of a random-weight paper-size model.
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Where to run.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Control steps to run (the object approaches over them).
    #[arg(long, default_value_t = 5)]
    steps: usize,
}

/// A synthetic wrist-camera frame: a table top with an object whose size
/// grows with `approach` ∈ [0, 1] (0 = far, 1 = in the hand), centred.
pub fn synthetic_frame(cfg: &ModelConfig, approach: f32) -> Vec<u8> {
    let (h, w) = (cfg.image_height, cfg.image_width);
    let radius = (0.08 + 0.35 * approach.clamp(0.0, 1.0)) * h as f32;
    let (cy, cx) = (h as f32 * 0.55, w as f32 * 0.5);
    let mut data = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            let (dy, dx) = (y as f32 - cy, x as f32 - cx);
            let r = (dy * dy + dx * dx).sqrt();
            let px = if r < radius {
                let shade = 1.0 - 0.5 * r / radius;
                [
                    (200.0 * shade) as u8,
                    (60.0 * shade) as u8,
                    (40.0 * shade) as u8,
                ]
            } else {
                let grain = ((x * 7 + y * 13) % 17) as u8;
                [150 + grain, 120 + grain, 90 + grain / 2]
            };
            data.extend_from_slice(&px);
        }
    }
    data
}

/// A synthetic proprio history: an open hand at rest, no contact.
pub fn synthetic_proprio(cfg: &ModelConfig) -> Vec<f32> {
    let mut rows = Vec::with_capacity(cfg.history * cfg.proprio_width());
    for t in 0..cfg.history {
        for j in 0..cfg.proprio_width() {
            let v = if j < cfg.joints {
                let base = if j == 5 { -10.0 } else { 10.0 };
                base + 0.1 * t as f32
            } else {
                0.0
            };
            rows.push(v);
        }
    }
    rows
}

/// Run `demo`.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let t = Instant::now();
    let weights = model_weights(a.checkpoint.as_ref(), ConfigArg::Paper, 0)?;
    let cfg = weights.config.clone();
    let mut policy = load_policy(&weights, a.device.into())?;
    drop(weights);
    println!(
        "model ready in {:.1} s on {}",
        t.elapsed().as_secs_f64(),
        policy.device()
    );
    println!(
        "random weights make random grasps: the numbers show the engine works, not a trained policy"
    );
    let proprio = synthetic_proprio(&cfg);
    let latent = vec![0.0; cfg.latent_dim];
    let steps = a.steps.max(1);
    for step in 0..steps {
        let approach = step as f32 / (steps.max(2) - 1) as f32;
        let frame = synthetic_frame(&cfg, approach);
        let input = PolicyInput {
            frame: &frame,
            proprio: &proprio,
            latent: &latent,
        };
        let t = Instant::now();
        let actions = policy.infer(&input)?;
        println!(
            "step {step}: object {:>3.0}% close, inference {:6.1} ms, next target [{}]",
            approach * 100.0,
            t.elapsed().as_secs_f64() * 1e3,
            format_row(actions.row(0)).trim()
        );
    }
    Ok(())
}
