//! `autograsp sim-hand`: the simulated Ability Hand on a pseudo-terminal.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use autograsp_hand::control::StopFlag;
use autograsp_hand::sim::{Faults, SimConfig, SimHand, VirtualObject};
use clap::Args;

/// Open a pseudo-terminal that answers like a PSYONIC Ability Hand (joint
/// dynamics, touch forces on a virtual object, the 300 ms API timeout) and
/// print its path; point `autograsp run --hand PATH` or any serial client
/// at it. Runs until Ctrl-C.
#[derive(Debug, Args)]
pub struct SimHandArgs {
    /// Size of a virtual object between the fingers, mm.
    #[arg(long, value_name = "SIZE")]
    object: Option<f32>,
    /// Also keep a symlink at this path pointing at the pty.
    #[arg(long, value_name = "PATH")]
    link: Option<PathBuf>,
    /// Slave address to answer.
    #[arg(long, default_value = "0x50", value_parser = autograsp_hand::transport::parse_address)]
    address: u8,
    /// Fault injection: probability of dropping a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    drop_replies: f64,
    /// Fault injection: probability of corrupting a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    corrupt_replies: f64,
    /// Fault injection: probability of garbage bytes before a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    garbage: f64,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
}

/// Run `sim-hand`.
pub fn run(a: SimHandArgs) -> anyhow::Result<()> {
    let sim = SimHand::spawn(SimConfig {
        object: a.object.map(|size_mm| VirtualObject { size_mm }),
        address: a.address,
        link_path: a.link.clone(),
        faults: Faults {
            drop_reply_prob: a.drop_replies,
            corrupt_reply_prob: a.corrupt_replies,
            garbage_prob: a.garbage,
            ..Faults::default()
        },
        ..SimConfig::default()
    })?;
    println!("{}", sim.path().display());
    std::io::stdout().flush().ok();
    let stop = StopFlag::new();
    let on_signal = stop.clone();
    ctrlc::set_handler(move || on_signal.stop()).context("installing the Ctrl-C handler")?;
    let t0 = Instant::now();
    let mut last_frames = 0;
    while !stop.is_stopped() && a.duration.is_none_or(|d| t0.elapsed().as_secs_f64() < d) {
        std::thread::sleep(Duration::from_millis(100));
        let s = sim.snapshot();
        if s.frames_received != last_frames && t0.elapsed().as_millis() % 1000 < 100 {
            let pos: Vec<String> = s.positions_deg.iter().map(|p| format!("{p:.1}")).collect();
            tracing::info!(
                "frames {} replies {} api {} positions [{}] status {:#04x}",
                s.frames_received,
                s.replies_sent,
                if s.api_active { "on" } else { "off" },
                pos.join(", "),
                s.status
            );
            last_frames = s.frames_received;
        }
    }
    let s = sim.shutdown()?;
    println!(
        "simulated hand stopped: {} frames ({} control), {} replies, {} dropped, {} corrupted, {} API timeouts",
        s.frames_received,
        s.control_frames,
        s.replies_sent,
        s.replies_dropped,
        s.replies_corrupted,
        s.api_timeouts
    );
    Ok(())
}
