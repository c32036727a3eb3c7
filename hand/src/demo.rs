//! The self-contained closed-loop demo behind `autograsp demo`: the
//! simulated hand on a pty in this process, the synthetic scene, the given
//! policy (random weights make random grasps), for a fixed duration.

use std::path::PathBuf;
use std::time::Duration;

use autograsp_engine::Policy;
use thiserror::Error;

use crate::control::{
    ControlConfig, ControlError, ControlLoop, DEFAULT_ENSEMBLE_M, DEFAULT_HZ, RunSummary,
    StatusLine, StopFlag,
};
use crate::scene::SyntheticScene;
use crate::sim::{SimConfig, SimError, SimHand, SimSnapshot, VirtualObject};
use crate::transport::{LinkError, SerialConfig, SerialLink};

/// Errors of the demo.
#[derive(Debug, Error)]
pub enum DemoError {
    /// The simulated hand could not start.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Its pty could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The control loop failed.
    #[error(transparent)]
    Control(#[from] ControlError),
}

/// Default length of the demo, seconds.
pub const DEFAULT_DEMO_SECONDS: f64 = 10.0;
/// Default size of the simulated object between the fingers, mm.
pub const DEFAULT_OBJECT_MM: f32 = 60.0;

/// Settings of the demo.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// How long the loop runs.
    pub duration: Duration,
    /// Control rate in Hz.
    pub hz: f64,
    /// Temporal ensemble decay m.
    pub ensemble_m: f32,
    /// Size of the virtual object between the fingers, mm (≤ 0: none).
    pub object_mm: f32,
    /// Recording directory, if any.
    pub record_dir: Option<PathBuf>,
    /// SHA-256 (hex) of the checkpoint file, for the recording.
    pub checkpoint_sha256: Option<String>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            duration: Duration::from_secs_f64(DEFAULT_DEMO_SECONDS),
            hz: DEFAULT_HZ,
            ensemble_m: DEFAULT_ENSEMBLE_M,
            object_mm: DEFAULT_OBJECT_MM,
            record_dir: None,
            checkpoint_sha256: None,
        }
    }
}

/// What the demo did.
#[derive(Debug, Clone)]
pub struct DemoReport {
    /// The control loop's summary.
    pub summary: RunSummary,
    /// The simulated hand's final state and counters.
    pub sim: SimSnapshot,
    /// The pty the loop talked through.
    pub pty: PathBuf,
}

/// Runs the demo: starts the simulated hand, drives it with `policy` on the
/// synthetic scene for `options.duration` (or until `stop`), commands it
/// open and returns both sides' figures. `on_status` gets each status line.
pub fn run_demo(
    policy: Box<dyn Policy>,
    options: &DemoOptions,
    stop: &StopFlag,
    on_status: &mut dyn FnMut(&StatusLine),
) -> Result<DemoReport, DemoError> {
    let model = policy.config();
    let config = ControlConfig {
        hz: options.hz,
        ensemble_m: options.ensemble_m,
        duration: Some(options.duration),
        record_dir: options.record_dir.clone(),
        checkpoint_sha256: options.checkpoint_sha256.clone(),
        ..ControlConfig::default()
    };
    // Settings first: a bad one fails before anything starts.
    config.validate()?;
    let object = (options.object_mm > 0.0).then_some(VirtualObject {
        size_mm: options.object_mm,
    });
    let sim = SimHand::spawn(SimConfig {
        object,
        ..SimConfig::default()
    })?;
    let pty = sim.path();
    let mut link = SerialLink::open(SerialConfig::new(pty.to_string_lossy()))?;
    let scene = SyntheticScene::new(model.image_width, model.image_height, options.hz);
    let summary = ControlLoop::new(config, policy, &mut link, Box::new(scene))
        .with_stop_flag(stop.clone())
        .on_status(|line| on_status(line))
        .run()?;
    // Let the open command act before reading the hand's final state.
    std::thread::sleep(Duration::from_millis(100));
    let sim = sim.shutdown()?;
    Ok(DemoReport { summary, sim, pty })
}
