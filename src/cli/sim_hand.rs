//! `autograsp sim-hand`: the simulated Ability Hand on a pseudo-terminal.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use autograsp_hand::control::{StopFlag, run_duration};
use autograsp_hand::protocol::ReplyVariant;
use autograsp_hand::sim::{Faults, SimConfig, SimHand, VirtualObject};
use clap::{Args, ValueEnum};

/// `--force-variant`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum VariantArg {
    /// Positions, currents and touch data.
    V1,
    /// Positions, rotor velocities and touch data.
    V2,
    /// Positions, currents and rotor velocities: no touch data.
    V3,
}

/// Open a pseudo-terminal that answers like a PSYONIC Ability Hand (joint
/// dynamics, touch forces on a virtual object, the 300 ms API timeout) and
/// print its path; point `autograsp run --hand PATH` or any serial client
/// at it. Runs until SIGINT, SIGTERM, SIGHUP or SIGQUIT, then prints its
/// counters and the last position target it received.
#[derive(Debug, Args)]
pub struct SimHandArgs {
    /// Size of a virtual object between the fingers, 0 to 1000 mm.
    #[arg(long, value_name = "SIZE")]
    object: Option<f32>,
    /// Also keep a symlink at this path pointing at the pty. Nothing may be
    /// at PATH already: the simulator only ever removes the link it made.
    #[arg(long, value_name = "PATH")]
    link: Option<PathBuf>,
    /// Slave address to answer.
    #[arg(long, default_value = "0x50", value_parser = autograsp_hand::transport::parse_address)]
    address: u8,
    /// Fault injection: probability in [0, 1] of dropping a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    drop_replies: f64,
    /// Fault injection: probability in [0, 1] of corrupting a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    corrupt_replies: f64,
    /// Fault injection: probability in [0, 1] of garbage bytes before a reply.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    garbage: f64,
    /// Fault injection: answer every frame with this reply variant (v3: a
    /// hand that sends no touch data).
    #[arg(long, value_enum, value_name = "V")]
    force_variant: Option<VariantArg>,
    /// Append every position command received to this new file, one line
    /// each: the receive time in µs since the Unix epoch, then the 6
    /// targets in degrees (for timing the fail-safe paths).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// Stop after this many seconds (at most 30 days).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
}

/// Run `sim-hand`.
pub fn run(a: SimHandArgs) -> anyhow::Result<()> {
    let duration = a
        .duration
        .map(|s| run_duration("--duration", s))
        .transpose()?;
    let stop = StopFlag::new();
    crate::exit::install_stop_signals(stop.clone())?;
    let sim = SimHand::spawn(SimConfig {
        object: a.object.map(|size_mm| VirtualObject { size_mm }),
        address: a.address,
        link_path: a.link.clone(),
        command_log: a.log.clone(),
        faults: Faults {
            drop_reply_prob: a.drop_replies,
            corrupt_reply_prob: a.corrupt_replies,
            garbage_prob: a.garbage,
            force_variant: a.force_variant.map(|v| match v {
                VariantArg::V1 => ReplyVariant::V1,
                VariantArg::V2 => ReplyVariant::V2,
                VariantArg::V3 => ReplyVariant::V3,
            }),
            ..Faults::default()
        },
        ..SimConfig::default()
    })?;
    println!("{}", sim.path().display());
    std::io::stdout().flush().ok();
    let t0 = Instant::now();
    let mut last_frames = 0;
    while !stop.is_stopped() && duration.is_none_or(|d| t0.elapsed() < d) {
        std::thread::sleep(Duration::from_millis(20));
        let s = sim.snapshot();
        if s.frames_received != last_frames && t0.elapsed().as_millis() % 1000 < 20 {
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
    let last = s.last_command.and_then(|c| c.position_targets_deg());
    match last {
        Some(t) => {
            let t: Vec<String> = t.iter().map(|v| format!("{v:.1}")).collect();
            println!("last position target: [{}] deg", t.join(", "));
        }
        None => println!("last position target: none"),
    }
    println!("non-open position commands: {}", s.non_open_commands);
    Ok(())
}
