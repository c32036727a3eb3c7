//! `autograsp demo`: the main job on embedded defaults, runnable on a fresh
//! clone with no file: the closed loop on a simulated hand.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::load_policy;
use autograsp_hand::control::{ControlConfig, DEFAULT_HZ, StopFlag, run_duration};
use autograsp_hand::demo::{DEFAULT_DEMO_SECONDS, DEFAULT_OBJECT_MM, DemoError, DemoOptions};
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
    #[arg(long, value_name = "S", default_value_t = DEFAULT_DEMO_SECONDS, allow_negative_numbers = true)]
    duration: f64,
    /// Command rate in Hz, 5 to 200 (the hand's 300 ms keep-alive needs at
    /// least 5 Hz).
    #[arg(long, default_value_t = DEFAULT_HZ, allow_negative_numbers = true)]
    hz: f64,
    /// Size of the simulated object between the fingers, 0 to 1000 mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = DEFAULT_OBJECT_MM, allow_negative_numbers = true)]
    object: f32,
    /// Record every step into this directory, which must not exist or be
    /// empty (layout in the README).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    #[command(flatten)]
    realtime: super::realtime::RealtimeArgs,
    #[command(flatten)]
    eyes: super::collect::EyesArgs,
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
        control: a.realtime.apply(ControlConfig {
            hz: a.hz,
            duration: Some(duration),
            record_dir: a.record.clone(),
            ..defaults.control
        }),
        object_mm: a.object,
    };
    options.validate()?;
    let stop = StopFlag::new();
    crate::exit::install_stop_signals(stop.clone())?;
    // Before the model: the watchdog's copy of the process stays small.
    let watchdog = a.realtime.start()?;
    let t = Instant::now();
    let weights = model_weights(a.checkpoint.as_ref(), ConfigArg::Paper, 0)?;
    let options_engine = a.realtime.engine(super::common::engine_options(a.device)?);
    let policy = load_policy(&weights, &options_engine)?;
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
    let (w, h) = (policy.config().image_width, policy.config().image_height);
    let camera = a.eyes.open_camera(w, h)?;
    let camera_counts = camera.as_ref().map(|c| c.counts());
    let frames = camera.map(|c| Box::new(c) as Box<dyn autograsp_hand::scene::FrameSource>);
    let mut overrides = a.eyes.open_override(&stop)?;
    let mut steering = autograsp_hand::teleop::Steering::new(
        None,
        overrides
            .as_deref_mut()
            .map(|o| -> &mut dyn autograsp_hand::teleop::ModeSource { o }),
        None,
    );
    let hook = a
        .eyes
        .override_source
        .is_some()
        .then_some(&mut steering as &mut dyn autograsp_hand::teleop::StepHook);
    let mut on_status = |_: &autograsp_hand::control::StatusLine| {
        if let Some(c) = &camera_counts {
            tracing::info!("{c}");
        }
    };
    let demo = autograsp_hand::demo::run_demo_with(
        policy,
        &options,
        &stop,
        Some(watchdog),
        &mut on_status,
        frames,
        hook,
    );
    if let Some(c) = &camera_counts {
        println!("{c}");
    }
    let report = match demo {
        Ok(r) => r,
        Err(DemoError::Control(e)) => return crate::exit::after_run(Err(e)),
        Err(e) => return Err(e.into()),
    };
    println!("simulated hand on {}", report.pty.display());
    let ended = crate::exit::after_run(Ok(report.summary.clone()));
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
    ended
}
