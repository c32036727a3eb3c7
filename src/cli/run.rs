//! `autograsp run`: the closed control loop on a hand, a serial port or the
//! simulated hand in this process.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use autograsp_engine::load_policy;
use autograsp_hand::control::{ControlConfig, ControlError, ControlLoop, StopFlag};
use autograsp_hand::scene::{DirectoryFrames, FrameSource, SyntheticScene};
use autograsp_hand::sim::{SimConfig, SimHand, VirtualObject};
use autograsp_hand::transport::{DEFAULT_BAUD, SerialConfig, SerialLink};
use autograsp_loaders::ModelWeights;
use clap::Args;

use super::common::DeviceArg;

/// Drive a PSYONIC Ability Hand with the decoder: every step one frame and
/// the proprio history in, the temporal ensemble of the predicted chunks
/// out, clamped and rate-limited, at a fixed rate. Ctrl-C opens the hand
/// and stops.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The decoder checkpoint (safetensors, see MODEL.md).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// Frames from this directory (PNG/JPEG, sorted by name, one per step;
    /// the run ends after the last).
    #[arg(
        long,
        value_name = "DIR",
        required_unless_present = "synthetic",
        conflicts_with = "synthetic"
    )]
    frames: Option<PathBuf>,
    /// Frames from the synthetic scene (an object approaching, lifted, lowered).
    #[arg(long)]
    synthetic: bool,
    /// The hand's serial port, or `sim` for the simulated hand on a pty.
    #[arg(long, value_name = "PORT|sim")]
    hand: String,
    /// Where to run the decoder.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Command rate in Hz.
    #[arg(long, default_value_t = 30.0)]
    hz: f64,
    /// Temporal ensemble decay m (weights exp(-m·rank), oldest rank 0).
    #[arg(long, default_value_t = 0.01)]
    ensemble_m: f32,
    /// Record every step (frame PNG, proprio, chunk, command) into this new directory.
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Stop after this many seconds (default: until Ctrl-C or the end of the frames).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Baud rate of the serial port (8N1).
    #[arg(long, default_value_t = DEFAULT_BAUD)]
    baud: u32,
    /// Slave address of the hand.
    #[arg(long, default_value = "0x50", value_parser = autograsp_hand::transport::parse_address)]
    address: u8,
    /// With `--hand sim`: size of the virtual object between the fingers, mm (0: none).
    #[arg(long, value_name = "MM", default_value_t = 60.0)]
    sim_object: f32,
}

/// Run `run`.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let duration = match a.duration {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            anyhow::bail!("--duration must be positive, got {s}")
        }
        Some(s) => Some(Duration::from_secs_f64(s)),
        None => None,
    };
    let weights = ModelWeights::load(&a.checkpoint)?;
    let policy = load_policy(&weights, &super::common::engine_options(a.device))?;
    drop(weights);
    let cfg = policy.config().clone();
    tracing::info!("decoder ready on {}", policy.device());

    let sim = if a.hand == "sim" {
        let object = (a.sim_object > 0.0).then_some(VirtualObject {
            size_mm: a.sim_object,
        });
        Some(SimHand::spawn(SimConfig {
            object,
            address: a.address,
            ..SimConfig::default()
        })?)
    } else {
        None
    };
    let port = match &sim {
        Some(s) => s.path().to_string_lossy().into_owned(),
        None => a.hand.clone(),
    };
    let mut link = SerialLink::open(SerialConfig {
        baud: a.baud,
        address: a.address,
        ..SerialConfig::new(port)
    })?;
    let mut frames: Box<dyn FrameSource> = match &a.frames {
        Some(dir) => Box::new(DirectoryFrames::open(
            dir,
            cfg.image_width,
            cfg.image_height,
        )?),
        None => Box::new(SyntheticScene::new(cfg.image_width, cfg.image_height, a.hz)),
    };

    let stop = StopFlag::new();
    let on_signal = stop.clone();
    ctrlc::set_handler(move || on_signal.stop()).context("installing the Ctrl-C handler")?;
    let config = ControlConfig {
        hz: a.hz,
        ensemble_m: a.ensemble_m,
        duration,
        record_dir: a.record.clone(),
        ..ControlConfig::default()
    };
    let result = ControlLoop::new(config, policy, &mut link, frames.as_mut())
        .with_stop_flag(stop)
        .run();
    drop(sim);
    match result {
        Ok(summary) => {
            println!("{summary}");
            Ok(())
        }
        Err(ControlError::Aborted { error, summary }) => {
            println!("{summary}");
            Err(anyhow::Error::new(*error).context("control loop aborted"))
        }
        Err(e) => Err(e.into()),
    }
}
