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
/// pseudo-terminal in this process, a simulated wrist camera, the shipped
/// policy (train/policies/sim-grasp.safetensors, trained on `collect`'s
/// scripted demonstrations in the simulated scene), 30 Hz for 30 s, then
/// the summary. The scene is the trials of `autograsp eval`: objects that
/// vary are brought to the hand, waited with, lifted, held, lowered and
/// left; the policy grasps, holds and lets go. `--random` runs the old
/// random-weight paper-size model on the synthetic scene instead (random
/// weights make random grasps: it shows the engine and the loop working).
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Use this checkpoint instead of the shipped policy.
    #[arg(long, value_name = "FILE", conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// A random-weight paper-size model instead of the shipped policy.
    #[arg(long)]
    random: bool,
    /// The scene: `trials` (eval's trials, the shipped policy's training
    /// scene; the default with a policy) or `synthetic` (one fixed object
    /// in a 10 s cycle; the default with --random).
    #[arg(long, value_enum)]
    scene: Option<DemoScene>,
    /// Seed of the trials (with `--scene trials`).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where to run the decoder.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// How long the loop runs, seconds (at most 30 days; default 30 with
    /// the trials, 10 with the synthetic scene).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Command rate in Hz, 5 to 200 (the hand's 300 ms keep-alive needs at
    /// least 5 Hz).
    #[arg(long, default_value_t = DEFAULT_HZ, allow_negative_numbers = true)]
    hz: f64,
    /// Size of the simulated object between the fingers with `--scene
    /// synthetic`, 0 to 1000 mm (0: none).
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

/// `--scene`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemoScene {
    /// The trials of `autograsp eval`, one after another.
    Trials,
    /// The synthetic scene with one fixed object.
    Synthetic,
}

/// Length of the demo on the trials, seconds (about three of them).
const TRIALS_DEMO_SECONDS: f64 = 30.0;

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
    let scene = a.scene.unwrap_or(if a.random {
        DemoScene::Synthetic
    } else {
        DemoScene::Trials
    });
    let seconds = a.duration.unwrap_or(match scene {
        DemoScene::Trials => TRIALS_DEMO_SECONDS,
        DemoScene::Synthetic => DEFAULT_DEMO_SECONDS,
    });
    let duration = run_duration("--duration", seconds)?;
    let defaults = DemoOptions::default();
    let mut options = DemoOptions {
        control: a.realtime.apply(ControlConfig {
            hz: a.hz,
            duration: Some(duration),
            record_dir: a.record.clone(),
            ..defaults.control
        }),
        object_mm: a.object,
        trials: (scene == DemoScene::Trials && a.eyes.camera.is_none()).then_some(a.seed),
    };
    options.validate()?;
    let stop = StopFlag::new();
    crate::exit::install_stop_signals(stop.clone())?;
    // Before the model: the watchdog's copy of the process stays small.
    let watchdog = a.realtime.start()?;
    let t = Instant::now();
    let path = match (&a.checkpoint, a.random) {
        (Some(p), _) => Some(p.clone()),
        (None, true) => None,
        (None, false) => Some(super::shipped::shipped_policy()?),
    };
    if let (Some(p), None) = (&path, &a.checkpoint) {
        println!("policy: the shipped policy {}", p.display());
        println!("  {}", super::shipped::SHIPPED_NOTE);
    }
    let weights = model_weights(path.as_ref(), ConfigArg::Paper, 0)?;
    let options_engine = a.realtime.engine(super::common::engine_options(a.device)?);
    let policy = load_policy(&weights, &options_engine)?;
    drop(weights);
    println!(
        "decoder ready in {:.1} s on {}",
        t.elapsed().as_secs_f64(),
        policy.device()
    );
    if a.random {
        println!(
            "random weights make random grasps: this shows the engine and the loop working, not a trained policy"
        );
    }
    options.control.checkpoint_sha256 =
        super::recording::digest_for_record(path.as_ref(), &a.record)?;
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
    if !report.trials.is_empty() {
        let n = report.trials.len();
        let c = |f: fn(&autograsp_hand::eval::live::LiveTrial) -> bool| {
            report.trials.iter().filter(|t| f(t)).count()
        };
        println!(
            "trials: {n} (the last may be cut short by --duration): {} grasped, {} kept through lift, hold and lower, {} released",
            c(|t| t.grasped),
            c(|t| t.kept),
            c(|t| t.released)
        );
    }
    if let Some(dir) = &a.record {
        println!("recording in {}", dir.display());
    }
    ended
}
