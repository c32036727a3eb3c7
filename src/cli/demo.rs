//! `autograsp demo`: the main job on embedded defaults, runnable on a fresh
//! clone with no file: the closed loop on a simulated hand.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use autograsp_engine::load_policy;
use autograsp_hand::control::StopFlag;
use autograsp_hand::demo::{DemoOptions, run_demo};
use autograsp_loaders::ModelConfig;
use clap::Args;

use super::common::{ConfigArg, DeviceArg, model_weights};

/// The whole loop with nothing to set up: the simulated Ability Hand on a
/// pseudo-terminal in this process, a synthetic wrist-camera scene (an
/// object approaches the camera centre, is lifted and lowered), a
/// random-weight paper-size model (or --checkpoint), 30 Hz for 10 s, then the
/// summary. Random weights make random grasps: the demo shows the engine and
/// the loop working, not a trained policy.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Use this checkpoint instead of a random-weight paper-size model.
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Where to run the decoder.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// How long the loop runs, seconds.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    duration: f64,
    /// Command rate in Hz.
    #[arg(long, default_value_t = 30.0)]
    hz: f64,
    /// Size of the simulated object between the fingers, mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = 60.0)]
    object: f32,
    /// Record every step into this new directory (layout in the README).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
}

/// A synthetic proprio history for one-off benchmarks: an open hand at rest,
/// no contact.
pub fn resting_proprio(cfg: &ModelConfig) -> Vec<f32> {
    (0..cfg.history)
        .flat_map(|_| {
            (0..cfg.proprio_width()).map(|j| match j {
                5 => -10.0,
                j if j < cfg.joints => 10.0,
                _ => 0.0,
            })
        })
        .collect()
}

/// Run `demo`.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.duration.is_finite() && a.duration > 0.0,
        "--duration must be positive, got {}",
        a.duration
    );
    anyhow::ensure!(
        a.hz.is_finite() && a.hz > 0.0,
        "--hz must be positive, got {}",
        a.hz
    );
    let t = Instant::now();
    let weights = model_weights(a.checkpoint.as_ref(), ConfigArg::Paper, 0)?;
    let policy = load_policy(&weights, &super::common::engine_options(a.device))?;
    drop(weights);
    println!(
        "decoder ready in {:.1} s on {}",
        t.elapsed().as_secs_f64(),
        policy.device()
    );
    if a.checkpoint.is_none() {
        println!(
            "random weights make random grasps: this shows the engine and the loop working, not a trained policy"
        );
    }
    let stop = StopFlag::new();
    let on_signal = stop.clone();
    ctrlc::set_handler(move || on_signal.stop()).context("installing the Ctrl-C handler")?;
    let options = DemoOptions {
        duration: Duration::from_secs_f64(a.duration),
        hz: a.hz,
        object_mm: a.object,
        record_dir: a.record.clone(),
        ..DemoOptions::default()
    };
    // The loop logs its once-a-second status line itself.
    let report = run_demo(policy, &options, &stop, &mut |_| {})?;
    println!("simulated hand on {}", report.pty.display());
    println!("{}", report.summary);
    let s = &report.sim;
    let fmt = |v: &[f32]| {
        v.iter()
            .map(|x| format!("{x:6.1}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    println!(
        "hand at the end: positions [{}] deg, status 0x{:02x}",
        fmt(&s.positions_deg),
        s.status
    );
    if let Some(dir) = &a.record {
        println!("recording in {}", dir.display());
    }
    Ok(())
}
