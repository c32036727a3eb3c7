//! `autograsp collect`: teleoperated demonstrations into a LeRobot v3.0
//! dataset. The hand runs at the control rate from a target stream
//! through the same control loop as `run` (calibration, safety clamps and
//! rate limit, link handling, the fail-safe opening), one run per
//! episode; every step goes to the dataset thread.

use std::path::PathBuf;

use anyhow::{Context, bail};
use autograsp_hand::control::{
    ControlConfig, ControlError, ControlLoop, RunSummary, StopFlag, StopReason,
};
use autograsp_hand::dataset::{
    DatasetConfig, DatasetPump, DatasetWriter, EpisodeOutcome, MAX_EPISODE_FRAMES, MAX_EPISODES,
};
use autograsp_hand::demo::DEFAULT_OBJECT_MM;
use autograsp_hand::scene::{FrameSource, SyntheticScene};
use autograsp_hand::sim::{SimConfig, SimHand, VirtualObject};
use autograsp_hand::teleop::keys::{KeyModes, KeyTargets};
use autograsp_hand::teleop::scripted::{Demonstrator, EpisodeParams, EpisodeScene};
use autograsp_hand::teleop::udp::{UdpModes, UdpTargets};
use autograsp_hand::teleop::{
    HoldPolicy, ModeSource, OverrideSpec, Steering, TargetSource, TeleopSpec,
};
use autograsp_hand::transport::{DEFAULT_BAUD, SerialConfig, SerialLink};
use autograsp_loaders::ModelConfig;
use clap::Args;

/// Default episode length for `udp` and `keys` (the scripted demonstrator
/// takes its scene's length).
const DEFAULT_EPISODE_SECONDS: f64 = 20.0;

/// Record teleoperated demonstrations as a LeRobot v3.0 dataset: the hand
/// follows the target stream at the control rate (every target through
/// the safety clamps), each step's wrist frame, proprio sample and
/// command go to DIR, one episode per run. SIGINT and friends open the
/// hand and stop; the episode in progress is dropped and reported, the
/// finished ones stay.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// The hand's serial port, or `sim` for the simulated hand on a pty.
    #[arg(long, value_name = "PORT|sim")]
    hand: String,
    /// Frames from the synthetic scene (with `--teleop scripted`: a scene
    /// that varies per episode).
    #[arg(long, required_unless_present = "camera", conflicts_with = "camera")]
    synthetic: bool,
    /// Where the targets come from: `udp:HOST:PORT` (datagrams of six
    /// little-endian f32 joint targets in degrees), `keys` (the terminal)
    /// or `scripted` (with --synthetic --hand sim only).
    #[arg(long, value_name = "SOURCE")]
    teleop: TeleopSpec,
    /// The wrist camera and the override.
    #[command(flatten)]
    eyes: EyesArgs,
    #[command(flatten)]
    realtime: super::realtime::RealtimeArgs,
    /// The dataset directory; must not exist or be empty.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Episodes to record.
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Length of an episode, seconds (default: the scripted scene's own
    /// length, 20 s otherwise).
    #[arg(long, value_name = "S")]
    episode_seconds: Option<f64>,
    /// The task, in words (meta/tasks.parquet).
    #[arg(long, default_value = "grasp the object and put it back")]
    task: String,
    /// Seed of the scripted scenes (object size, approach, timing,
    /// position per episode).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// With --teleop scripted: draw each episode's wait at the object (on
    /// the table, hand closed, before the lift) from MIN..MAX seconds
    /// instead of the scene's 0.8..1.4 (0.2 to 10 s; MIN = MAX for a fixed
    /// wait). Longer waits show the hand resting closed for longer than
    /// the policy's proprioception history.
    #[arg(long, value_name = "MIN..MAX", value_parser = parse_wait_range)]
    wait_seconds: Option<(f64, f64)>,
    /// With --teleop scripted: in 8 of 10 episodes, let the simulated
    /// grip sag for 0.3-0.9 s while the demonstrator holds the object (the
    /// fingers fall 5-18° short of the command, so the touch sensors read
    /// less, while the recorded command still says "grip"): the states a
    /// policy whose own command drifts open finds itself in, with the
    /// demonstrator's answer.
    #[arg(long)]
    grip_sag: bool,
    /// Control rate and dataset fps, 5 to 200 Hz (LeRobot takes an
    /// integer fps).
    #[arg(long, default_value_t = 30)]
    hz: u32,
    /// Baud rate of the serial port (8N1).
    #[arg(long, default_value_t = DEFAULT_BAUD)]
    baud: u32,
    /// Slave address of the hand.
    #[arg(long, default_value = "0x50", value_parser = autograsp_hand::transport::parse_address)]
    address: u8,
    /// With `--hand sim` and a source other than `scripted`: size of the
    /// virtual object, 0 to 1000 mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = DEFAULT_OBJECT_MM)]
    sim_object: f32,
}

/// The scripted demonstrator with the simulated hand's load kept in step
/// with it: the object's weight while it is gripped off the table (the
/// tactile cue of lift and set-down in the recorded forces).
struct LoadedDemonstrator<'a> {
    demonstrator: Demonstrator,
    sim: Option<&'a SimHand>,
    /// Whether the fingers are stalled now ([`Demonstrator::stalled`]).
    stalled: bool,
    /// How far they fall short of the command now
    /// ([`Demonstrator::slack_deg`]).
    slack_deg: f32,
}

impl TargetSource for LoadedDemonstrator<'_> {
    fn target(&mut self, step: u64) -> Option<[f32; autograsp_hand::protocol::NUM_JOINTS]> {
        let target = self.demonstrator.target(step);
        if let Some(sim) = self.sim {
            sim.set_load(self.demonstrator.load_n(step));
            let stalled = self.demonstrator.stalled(step);
            let slack = self.demonstrator.slack_deg(step);
            if stalled != self.stalled || slack != self.slack_deg {
                self.stalled = stalled;
                self.slack_deg = slack;
                let mut f = autograsp_hand::sim::Faults::default();
                f.stalled[..5].fill(stalled);
                f.slack_deg[..5].fill(slack);
                // The demonstrator's slack is 5-18°: always in range.
                if let Err(e) = sim.set_faults(f) {
                    tracing::warn!("the grip sag's faults were refused: {e}");
                }
            }
        }
        target
    }

    fn counts(&self) -> autograsp_hand::teleop::SourceCounts {
        self.demonstrator.counts()
    }
}

/// What one episode's run gave.
struct Ran {
    summary: RunSummary,
    outcome: EpisodeOutcome,
}

/// Run `collect`.
pub fn run(a: CollectArgs) -> anyhow::Result<()> {
    let scripted = a.teleop == TeleopSpec::Scripted;
    if a.wait_seconds.is_some() && !scripted {
        bail!("--wait-seconds sets the scripted scene's wait; it needs --teleop scripted");
    }
    if a.grip_sag && !scripted {
        bail!("--grip-sag perturbs the scripted demonstrations; it needs --teleop scripted");
    }
    if scripted && !(a.synthetic && a.hand == "sim") {
        bail!("--teleop scripted needs --synthetic --hand sim (it watches the simulated scene)");
    }
    if a.teleop == TeleopSpec::Keys && a.eyes.override_source == Some(OverrideSpec::Keys) {
        bail!(
            "--teleop keys and --override keys cannot share the keyboard; use udp for one of them"
        );
    }
    if !(1..=MAX_EPISODES).contains(&a.episodes) {
        bail!("--episodes {}: expected 1 to {MAX_EPISODES}", a.episodes);
    }
    let hz = f64::from(a.hz);
    let episode_steps = match a.episode_seconds {
        Some(s) => {
            let d = autograsp_hand::control::run_duration("--episode-seconds", s)?;
            let steps = (d.as_secs_f64() * hz).ceil();
            if steps > MAX_EPISODE_FRAMES as f64 {
                bail!("--episode-seconds {s}: at most {MAX_EPISODE_FRAMES} frames an episode");
            }
            Some(steps as u64)
        }
        None => None,
    };
    let model = ModelConfig::paper();
    let control = a.realtime.apply(ControlConfig {
        hz,
        ..ControlConfig::default()
    });
    control.validate()?;
    let dataset = DatasetConfig {
        fps: a.hz,
        width: model.image_width,
        height: model.image_height,
        task: a.task.clone(),
        robot_type: "psyonic_ability_hand".into(),
    };
    dataset.validate()?;
    let sim_config = (a.hand == "sim").then(|| SimConfig {
        object: (a.sim_object != 0.0).then_some(VirtualObject {
            size_mm: a.sim_object,
        }),
        address: a.address,
        ..SimConfig::default()
    });
    if let Some(c) = &sim_config {
        c.validate()?;
    }
    let stop = StopFlag::new();
    crate::exit::install_stop_signals(stop.clone())?;
    // Every episode's loop is watched by the same dead-man watchdog.
    let watchdog = a.realtime.start()?;

    let mut udp_targets;
    let mut key_targets;
    let teleop: Option<&mut dyn TargetSource> = match &a.teleop {
        TeleopSpec::Udp(addr) => {
            udp_targets = UdpTargets::bind(addr)?;
            Some(&mut udp_targets)
        }
        TeleopSpec::Keys => {
            key_targets = KeyTargets::open(stop.clone())?;
            println!("keys: o open, c close, p pinch, ↑/+ close 10°, ↓/- open 10°, q stop");
            Some(&mut key_targets)
        }
        TeleopSpec::Scripted => None,
    };
    let mut override_source = a.eyes.open_override(&stop)?;
    let overrides = override_source
        .as_deref_mut()
        .map(|o| -> &mut dyn ModeSource { o });
    let camera = a
        .eyes
        .open_camera(model.image_width, model.image_height)?
        .map(autograsp_hand::camera::SharedCamera::new);
    // Last: a source that cannot open leaves no dataset behind.
    let writer = DatasetWriter::create(&a.out, dataset)?;
    let mut pump = DatasetPump::spawn(writer, 256).context("starting the dataset thread")?;

    let sim = sim_config.map(SimHand::spawn).transpose()?;
    let port = match &sim {
        Some(s) => s.path().to_string_lossy().into_owned(),
        None => a.hand.clone(),
    };
    let mut link = SerialLink::open(SerialConfig {
        baud: a.baud,
        address: a.address,
        ..SerialConfig::new(port)
    })?;

    let (mut teleop, mut overrides) = (teleop, overrides);
    let (mut kept, mut lost_frames) = (0u64, 0u64);
    for e in 0..a.episodes {
        if stop.is_stopped() {
            break;
        }
        let (frames, mut demonstrator, steps): (Box<dyn FrameSource>, _, u64) = if scripted {
            let mut params = EpisodeParams::draw(a.seed, e);
            if let Some((min, max)) = a.wait_seconds {
                params = params.with_wait(a.seed, e, min, max);
            }
            if a.grip_sag {
                params = params.with_grip_sag(a.seed, e);
            }
            if let Some(s) = &sim {
                s.set_object(Some(params.object()));
                s.set_load(0.0);
                s.set_faults(autograsp_hand::sim::Faults::default())
                    .context("resetting the simulated hand's faults")?;
            }
            let scene = EpisodeScene::new(params, model.image_width, model.image_height, hz);
            let steps = episode_steps.unwrap_or(scene.steps());
            (
                Box::new(scene.clone()),
                Some(LoadedDemonstrator {
                    demonstrator: Demonstrator::new(scene),
                    sim: sim.as_ref(),
                    stalled: false,
                    slack_deg: 0.0,
                }),
                steps,
            )
        } else {
            let steps = episode_steps.unwrap_or((DEFAULT_EPISODE_SECONDS * hz) as u64);
            let frames: Box<dyn FrameSource> = match &camera {
                Some(c) => Box::new(c.clone()),
                None => Box::new(SyntheticScene::new(
                    model.image_width,
                    model.image_height,
                    hz,
                )),
            };
            (frames, None, steps)
        };
        let source: Option<&mut dyn TargetSource> = match demonstrator.as_mut() {
            Some(d) => Some(d),
            None => teleop
                .as_deref_mut()
                .map(|t| -> &mut dyn TargetSource { t }),
        };
        let ran = run_episode(
            &control,
            &model,
            &mut link,
            frames,
            steps,
            &stop,
            source,
            overrides
                .as_deref_mut()
                .map(|o| -> &mut dyn ModeSource { o }),
            &mut pump,
            camera.as_ref().map(|c| c.counts()),
            &watchdog,
        )?;
        match &ran.outcome {
            EpisodeOutcome::Kept(s) => {
                kept += 1;
                println!(
                    "episode {}: {} frames ({}, {:.1} Hz)",
                    s.index, s.frames, ran.summary.stop_reason, ran.summary.command_rate_hz
                );
            }
            EpisodeOutcome::Lost {
                index,
                frames,
                reason,
            } => {
                lost_frames += frames;
                println!("episode {index} lost ({frames} frames): {reason}");
            }
        }
    }
    drop(sim);
    if let Some(c) = &camera {
        println!("{}", c.counts());
    }
    let dropped = pump.dropped();
    let writer = pump
        .finish()
        .context("the dataset thread stopped unexpectedly")?;
    println!(
        "dataset {}: {} episodes, {} frames kept; {} frames lost, {} steps dropped",
        writer.dir().display(),
        writer.episodes(),
        writer.frames(),
        lost_frames,
        dropped
    );
    if kept == 0 && !stop.is_stopped() {
        bail!("no episode was recorded");
    }
    Ok(())
}

/// One episode: the dataset's episode opened, one control-loop run of
/// `steps` steps, then the episode ended (kept) or, when the run was
/// interrupted or failed, discarded.
#[allow(clippy::too_many_arguments)]
fn run_episode(
    control: &ControlConfig,
    model: &ModelConfig,
    link: &mut SerialLink,
    frames: Box<dyn FrameSource>,
    steps: u64,
    stop: &StopFlag,
    teleop: Option<&mut dyn TargetSource>,
    overrides: Option<&mut dyn ModeSource>,
    pump: &mut DatasetPump,
    camera: Option<autograsp_hand::camera::CameraCounts>,
    watchdog: &std::sync::Arc<autograsp_hand::control::Watchdog>,
) -> anyhow::Result<Ran> {
    pump.begin()?;
    let config = ControlConfig {
        max_steps: Some(steps),
        ..control.clone()
    };
    let result = {
        let sink: &mut dyn autograsp_hand::teleop::StepSink = &mut *pump;
        let mut steering = Steering::new(
            teleop.map(|t| -> &mut dyn TargetSource { t }),
            overrides.map(|o| -> &mut dyn ModeSource { o }),
            Some(sink),
        );
        ControlLoop::new(
            config,
            Box::new(HoldPolicy::new(model.clone())),
            link,
            frames,
        )
        .with_stop_flag(stop.clone())
        .with_watchdog(std::sync::Arc::clone(watchdog))
        .with_step_hook(&mut steering)
        .on_status(|_| {
            if let Some(c) = &camera {
                tracing::info!("{c}");
            }
        })
        .run()
    };
    match result {
        Ok(summary) if summary.stop_reason == StopReason::MaxSteps => {
            let outcome = pump.end()?;
            Ok(Ran { summary, outcome })
        }
        Ok(summary) => {
            let outcome = pump.discard(&format!("the run ended early: {}", summary.stop_reason));
            Ok(Ran { summary, outcome })
        }
        Err(ControlError::Aborted { error, summary }) => {
            let outcome = pump.discard("the control loop aborted");
            if let EpisodeOutcome::Lost { index, frames, .. } = &outcome {
                println!("episode {index} lost ({frames} frames): the control loop aborted");
            }
            println!("{summary}");
            Err(ControlError::Aborted { error, summary }.into())
        }
        Err(e) => {
            pump.discard("the control loop did not start");
            Err(e.into())
        }
    }
}

/// The `--camera`, `--camera-size` and `--override` options of `run` and
/// `demo` (flattened into their arguments).
#[derive(Debug, Args)]
pub struct EyesArgs {
    /// Frames from this V4L2 camera (e.g. /dev/video0; MJPEG or YUYV),
    /// resized to the model's frame size.
    #[arg(long, value_name = "DEV")]
    pub camera: Option<PathBuf>,
    /// The capture size asked of the camera (the driver picks the nearest).
    #[arg(long, value_name = "WxH", requires = "camera")]
    pub camera_size: Option<String>,
    /// Direct-control override: `keys` (o open, c close, h hold, a back to
    /// the policy) or `udp:HOST:PORT` (datagrams naming the mode).
    #[arg(long = "override", value_name = "SOURCE")]
    pub override_source: Option<OverrideSpec>,
}

impl EyesArgs {
    /// Opens the camera at the model's `width×height`, when one is asked
    /// for.
    pub fn open_camera(
        &self,
        width: usize,
        height: usize,
    ) -> anyhow::Result<Option<autograsp_hand::camera::CameraSource>> {
        let Some(dev) = &self.camera else {
            return Ok(None);
        };
        let size = self
            .camera_size
            .as_deref()
            .map(autograsp_hand::camera::parse_size)
            .transpose()?;
        Ok(Some(autograsp_hand::camera::CameraSource::open(
            dev, size, width, height,
        )?))
    }

    /// Opens the override source, when one is asked for.
    pub fn open_override(&self, stop: &StopFlag) -> anyhow::Result<Option<Box<dyn ModeSource>>> {
        Ok(match &self.override_source {
            Some(OverrideSpec::Udp(addr)) => Some(Box::new(UdpModes::bind(addr)?)),
            Some(OverrideSpec::Keys) => {
                println!("override keys: o open, c close, h hold, a auto, q stop");
                Some(Box::new(KeyModes::open(stop.clone())?))
            }
            None => None,
        })
    }
}

/// `--wait-seconds MIN..MAX`: two finite numbers of seconds, 0.2 ≤ MIN ≤
/// MAX ≤ 10.
fn parse_wait_range(text: &str) -> Result<(f64, f64), String> {
    let (a, b) = text
        .split_once("..")
        .ok_or_else(|| format!("expected MIN..MAX seconds (e.g. 0.8..3), found {text:?}"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("expected a number of seconds, found {v:?}"))
    };
    let (min, max) = (num(a)?, num(b)?);
    if !(0.2..=10.0).contains(&min) || !(0.2..=10.0).contains(&max) || min > max {
        return Err(format!(
            "expected 0.2 <= MIN <= MAX <= 10 seconds, found {min}..{max}"
        ));
    }
    Ok((min, max))
}
