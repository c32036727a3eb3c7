//! `autograsp demo`: the main job on embedded defaults, runnable on a fresh
//! clone with no file: the closed loop on a simulated hand.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::load_policy;
use autograsp_hand::control::{ControlConfig, DEFAULT_HZ, StopFlag, run_duration};
use autograsp_hand::demo::{DEFAULT_DEMO_SECONDS, DEFAULT_OBJECT_MM, DemoOptions, run_demo};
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
    /// How long the loop runs, seconds (at most 30 days).
    #[arg(long, value_name = "S", default_value_t = DEFAULT_DEMO_SECONDS)]
    duration: f64,
    /// Command rate in Hz, 5 to 200 (the hand's 300 ms keep-alive needs at
    /// least 5 Hz).
    #[arg(long, default_value_t = DEFAULT_HZ)]
    hz: f64,
    /// Size of the simulated object between the fingers, 0 to 1000 mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = DEFAULT_OBJECT_MM)]
    object: f32,
    /// Record every step into this directory, which must not exist or be
    /// empty (layout in the README).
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
    // Every setting is checked before the model is built.
    let duration = run_duration("--duration", a.duration)?;
    let defaults = DemoOptions::default();
    let mut options = DemoOptions {
        control: ControlConfig {
            hz: a.hz,
            duration: Some(duration),
            record_dir: a.record.clone(),
            ..defaults.control
        },
        object_mm: a.object,
    };
    options.validate()?;
    let stop = StopFlag::new();
    crate::exit::install_stop_signals(stop.clone())?;
    let t = Instant::now();
    let weights = model_weights(a.checkpoint.as_ref(), ConfigArg::Paper, 0)?;
    let policy = load_policy(&weights, &super::common::engine_options(a.device)?)?;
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
    options.control.checkpoint_sha256 =
        super::recording::digest_for_record(a.checkpoint.as_ref(), &a.record)?;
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
