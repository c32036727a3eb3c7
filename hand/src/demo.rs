//! The self-contained closed-loop demo behind `autograsp demo`: the
//! simulated hand on a pty in this process, the synthetic scene, the given
//! policy (random weights make random grasps), for a fixed duration.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use autograsp_engine::Policy;
use thiserror::Error;

use crate::control::{
    ControlConfig, ControlError, ControlLoop, RunSummary, StatusLine, StopFlag, Watchdog,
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

/// Settings of the demo: the control loop's own settings (the library's
/// defaults, [`ControlConfig::default`], with the demo's length as the
/// duration) and the simulated object.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// The control loop's settings; `control.duration` is how long the
    /// demo runs (None: until stopped).
    pub control: ControlConfig,
    /// Size of the virtual object between the fingers, 0 to 1000 mm (0:
    /// none).
    pub object_mm: f32,
    /// Instead of the synthetic scene and a fixed object: the trials of
    /// `autograsp eval` from this seed, one after another
    /// ([`crate::eval::live`]): objects that vary, whose weight the grip
    /// carries once lifted and that fall from a weak grip. The scene the
    /// shipped policy was trained on.
    pub trials: Option<u64>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            control: ControlConfig {
                duration: Some(Duration::from_secs_f64(DEFAULT_DEMO_SECONDS)),
                ..ControlConfig::default()
            },
            object_mm: DEFAULT_OBJECT_MM,
            trials: None,
        }
    }
}

impl DemoOptions {
    /// The simulated hand's settings: the defaults with the object.
    pub fn sim_config(&self) -> SimConfig {
        SimConfig {
            object: (self.object_mm != 0.0).then_some(VirtualObject {
                size_mm: self.object_mm,
            }),
            ..SimConfig::default()
        }
    }

    /// Checks the loop's and the simulated hand's settings; the error names
    /// the bad setting.
    pub fn validate(&self) -> Result<(), DemoError> {
        self.control.validate()?;
        self.sim_config().validate()?;
        Ok(())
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
    /// With [`DemoOptions::trials`]: how each trial went (the last one
    /// as far as it got).
    pub trials: Vec<crate::eval::live::LiveTrial>,
}

/// Runs the demo: starts the simulated hand, drives it with `policy` on the
/// synthetic scene for `options.control.duration` (or until `stop`), commands it
/// open and returns both sides' figures. `on_status` gets each status line;
/// `watchdog`, when given, watches the loop ([`ControlLoop::with_watchdog`]).
pub fn run_demo(
    policy: Box<dyn Policy>,
    options: &DemoOptions,
    stop: &StopFlag,
    watchdog: Option<Arc<Watchdog>>,
    on_status: &mut dyn FnMut(&StatusLine),
) -> Result<DemoReport, DemoError> {
    run_demo_with(policy, options, stop, watchdog, on_status, None, None)
}

/// [`run_demo`] with the frames from `frames` instead of the synthetic
/// scene (`--camera`) and every step through `hook` (`--override`).
pub fn run_demo_with(
    policy: Box<dyn Policy>,
    options: &DemoOptions,
    stop: &StopFlag,
    watchdog: Option<Arc<Watchdog>>,
    on_status: &mut dyn FnMut(&StatusLine),
    frames: Option<Box<dyn crate::scene::FrameSource>>,
    hook: Option<&mut dyn crate::teleop::StepHook>,
) -> Result<DemoReport, DemoError> {
    let model = policy.config();
    // Settings first: a bad one fails before anything starts.
    options.validate()?;
    let sim = SimHand::spawn(options.sim_config())?;
    let pty = sim.path();
    let mut link = SerialLink::open(SerialConfig::new(pty.to_string_lossy()))?;
    let (w, h, hz) = (model.image_width, model.image_height, options.control.hz);
    let frames = frames.unwrap_or_else(|| match options.trials {
        Some(seed) => Box::new(crate::eval::live::TrialFrames::new(seed, w, h, hz)),
        None => Box::new(SyntheticScene::new(w, h, hz)),
    });
    let (mut objects, mut passthrough) = (None, None);
    match options.trials {
        Some(seed) => {
            objects = Some(crate::eval::live::ObjectHook::new(
                &sim,
                options.sim_config(),
                seed,
                hz,
                hook,
            ));
        }
        None => passthrough = hook,
    }
    let mut lp = ControlLoop::new(options.control.clone(), policy, &mut link, frames)
        .with_stop_flag(stop.clone())
        .on_status(|line| on_status(line));
    if let Some(w) = watchdog {
        lp = lp.with_watchdog(w);
    }
    if let Some(o) = objects.as_mut() {
        lp = lp.with_step_hook(o);
    } else if let Some(h) = passthrough {
        lp = lp.with_step_hook(h);
    }
    let summary = lp.run()?;
    let trials = match objects {
        Some(mut o) => {
            o.finish();
            o.finished
        }
        None => Vec::new(),
    };
    // Let the open command act before reading the hand's final state.
    std::thread::sleep(Duration::from_millis(100));
    let sim = sim.shutdown()?;
    Ok(DemoReport {
        summary,
        sim,
        pty,
        trials,
    })
}
