//! `autograsp run`: the closed control loop on a hand, a serial port or the
//! simulated hand in this process.

use std::path::PathBuf;

use autograsp_engine::load_policy;
use autograsp_hand::control::{
    ControlConfig, ControlLoop, DEFAULT_ENSEMBLE_M, DEFAULT_HZ, StatusLine, StopFlag, run_duration,
};
use autograsp_hand::demo::DEFAULT_OBJECT_MM;
use autograsp_hand::scene::{DirectoryFrames, FrameSource, SyntheticScene};
use autograsp_hand::sim::{SimConfig, SimHand, VirtualObject};
use autograsp_hand::transport::{DEFAULT_BAUD, SerialConfig, SerialLink};
use autograsp_loaders::ModelWeights;
use clap::Args;

use super::common::DeviceArg;

/// Drive a PSYONIC Ability Hand with the decoder: every step one frame and
/// the proprio history in, the temporal ensemble of the predicted chunks
/// out, clamped and rate-limited, at a fixed rate. SIGINT (Ctrl-C),
/// SIGTERM, SIGHUP and SIGQUIT open the hand and stop (exit 0); an error
/// opens the hand and exits 2.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The decoder checkpoint (safetensors, see MODEL.md).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// Frames from this directory (PNG/JPEG, sorted by name, one per step;
    /// the run ends after the last; a frame that fails to load is skipped).
    #[arg(
        long,
        value_name = "DIR",
        required_unless_present_any = ["synthetic", "camera"],
        conflicts_with_all = ["synthetic", "camera"]
    )]
    frames: Option<PathBuf>,
    /// Frames from the synthetic scene (an object approaching, lifted, lowered).
    #[arg(long, conflicts_with = "camera")]
    synthetic: bool,
    /// The hand's serial port, or `sim` for the simulated hand on a pty.
    #[arg(long, value_name = "PORT|sim")]
    hand: String,
    /// Where to run the decoder.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Command rate in Hz, 5 to 200 (the hand's 300 ms keep-alive needs at
    /// least 5 Hz).
    #[arg(long, default_value_t = DEFAULT_HZ, allow_negative_numbers = true)]
    hz: f64,
    /// Temporal ensemble decay m ≥ 0 (weights exp(-m·rank), oldest rank 0).
    #[arg(long, default_value_t = DEFAULT_ENSEMBLE_M, allow_negative_numbers = true)]
    ensemble_m: f32,
    /// Record every step (frame PNG, proprio, chunk, command) into this
    /// directory, which must not exist or be empty.
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Stop after this many seconds, at most 30 days (default: until a stop
    /// signal or the end of the frames).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Baud rate of the serial port (8N1), 300 to 4000000.
    #[arg(long, default_value_t = DEFAULT_BAUD,
          value_parser = clap::value_parser!(u32).range(300..=4_000_000))]
    baud: u32,
    /// Slave address of the hand.
    #[arg(long, default_value = "0x50", value_parser = autograsp_hand::transport::parse_address)]
    address: u8,
    /// With `--hand sim`: size of the virtual object between the fingers,
    /// 0 to 1000 mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = DEFAULT_OBJECT_MM, allow_negative_numbers = true)]
    sim_object: f32,
    #[command(flatten)]
    realtime: super::realtime::RealtimeArgs,
    #[command(flatten)]
    eyes: super::collect::EyesArgs,
}

/// Fault injection for the exit-path tests: `AUTOGRASP_FAULT_PANIC=loop`
/// panics in the control loop's thread at its first status line, `thread`
/// in another thread. Unset in normal use.
const FAULT_PANIC_ENV: &str = "AUTOGRASP_FAULT_PANIC";

fn fault_panic(_line: &StatusLine) {
    match std::env::var(FAULT_PANIC_ENV).as_deref() {
        Ok("loop") => panic!("injected panic in the control loop ({FAULT_PANIC_ENV}=loop)"),
        Ok("thread") => {
            let _ = std::thread::spawn(|| {
                panic!("injected panic in a thread ({FAULT_PANIC_ENV}=thread)")
            })
            .join();
        }
        _ => {}
    }
}

/// Run `run`.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    // Every setting is checked before anything is loaded or opened.
    let duration = a
        .duration
        .map(|s| run_duration("--duration", s))
        .transpose()?;
    let config = a.realtime.apply(ControlConfig {
        hz: a.hz,
        ensemble_m: a.ensemble_m,
        duration,
        record_dir: a.record.clone(),
        ..ControlConfig::default()
    });
    config.validate()?;
    let config = ControlConfig {
        checkpoint_sha256: super::recording::digest_for_record(Some(&a.checkpoint), &a.record)?,
        ..config
    };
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
    // Before the model: the watchdog's copy of the process stays small.
    let watchdog = a.realtime.start()?;

    let weights = ModelWeights::load(&a.checkpoint)?;
    let options = a.realtime.engine(super::common::engine_options(a.device)?);
    let policy = load_policy(&weights, &options)?;
    drop(weights);
    let cfg = policy.config().clone();
    tracing::info!("decoder ready on {}", policy.device());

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
    let camera = a.eyes.open_camera(cfg.image_width, cfg.image_height)?;
    let camera_counts = camera.as_ref().map(|c| c.counts());
    let mut overrides = a.eyes.open_override(&stop)?;
    let mut steering = autograsp_hand::teleop::Steering::new(
        None,
        overrides
            .as_deref_mut()
            .map(|o| -> &mut dyn autograsp_hand::teleop::ModeSource { o }),
        None,
    );
    let frames: Box<dyn FrameSource> = match (&a.frames, camera) {
        (_, Some(c)) => Box::new(c),
        (Some(dir), None) => Box::new(DirectoryFrames::open(
            dir,
            cfg.image_width,
            cfg.image_height,
        )?),
        (None, None) => Box::new(SyntheticScene::new(cfg.image_width, cfg.image_height, a.hz)),
    };
    let mut lp = ControlLoop::new(config, policy, &mut link, frames)
        .with_stop_flag(stop)
        .with_watchdog(watchdog)
        .on_status(|line| {
            fault_panic(line);
            if let Some(c) = &camera_counts {
                tracing::info!("{c}");
            }
        });
    if a.eyes.override_source.is_some() {
        lp = lp.with_step_hook(&mut steering);
    }
    let result = lp.run();
    if let Some(c) = &camera_counts {
        println!("{c}");
    }
    drop(sim);
    crate::exit::after_run(result)
}
