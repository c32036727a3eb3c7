//! A simulated Ability Hand on a pseudo-terminal.
//!
//! [`SimHand::spawn`] opens a pty pair, keeps the master side and runs the
//! hand on its own thread; a client opens [`SimHand::path`] with
//! `serialport` exactly like a real UART adapter. The simulated hand:
//!
//! - decodes stuffed frames addressed to it (others, and bad checksums, are
//!   ignored without a reply, like the real hand);
//! - moves each joint toward its commanded position with first-order
//!   dynamics (time constant [`SimConfig::time_constant`]) under a speed
//!   limit, within the joint ranges; velocity, torque and duty commands are
//!   approximated as velocity commands;
//! - stops fingers at a [`VirtualObject`] of a given size: a finger
//!   commanded past its contact angle stays there, its six touch sites read
//!   a force that rises with how far past contact it is commanded (zero when
//!   not touching), and its status bit is set when it stalls against the
//!   object;
//! - answers control and read-only frames with the reply variant their
//!   header asks for (V1/V2 with touch data, V3);
//! - leaves API control 300 ms after the last valid frame: it then holds its
//!   position (control frames stop acting) until a new control frame takes
//!   control again;
//! - injects faults on request ([`Faults`]): dropped replies, corrupted
//!   replies, garbage bytes, stalled joints, and [`SimHand::disconnect`]
//!   (closing the pty, optionally reopening a new one after a delay; with
//!   [`SimConfig::link_path`] a symlink keeps one stable path across
//!   reopens).

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serialport::{SerialPort, TTYPort};
use thiserror::Error;
use tracing::{debug, info, warn};

use crate::protocol::{
    Command, ControlMode, DEFAULT_ADDRESS, FINGER_GEAR_RATIO, FrameDecoder, JOINT_RANGES_DEG,
    NUM_JOINTS, NUM_TOUCH, ROTATOR_GEAR_RATIO, Reply, ReplyData, ReplyVariant, THUMB_ROTATOR,
    position_to_raw, raw_to_current, raw_to_duty, raw_to_velocity,
};

/// Errors from the simulator.
#[derive(Debug, Error)]
pub enum SimError {
    /// The pseudo-terminal could not be created.
    #[error("cannot open a pseudo-terminal")]
    Pty(#[source] serialport::Error),
    /// The stable symlink could not be created.
    #[error("cannot create symlink {path}")]
    Symlink {
        /// Link path.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The pty has no slave path.
    #[error("the pseudo-terminal has no slave path")]
    NoPath,
    /// The simulator thread could not be started.
    #[error("cannot start the simulator thread")]
    Thread(#[source] std::io::Error),
    /// The simulator thread panicked.
    #[error("the simulator thread panicked")]
    Panicked,
    /// A setting is out of its range.
    #[error("invalid simulator setting {name} = {value}: expected {expected}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// The command log could not be created.
    #[error("cannot create the command log {path}")]
    Log {
        /// The log's path.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The symlink path is taken by something this simulator did not create.
    #[error("refusing to replace {path}: {reason}")]
    LinkTaken {
        /// The link path.
        path: PathBuf,
        /// What is there.
        reason: &'static str,
    },
}

/// An object between the fingers, as a diameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VirtualObject {
    /// Object size in millimetres.
    pub size_mm: f32,
}

impl VirtualObject {
    /// Joint angle in degrees at which `joint` touches the object, `None`
    /// for the thumb rotator (which turns beside it) and for sizes ≤ 0.
    /// Larger objects are touched earlier: `100° × (1 − size/120 mm)`,
    /// limited to 5..100°.
    pub fn contact_angle_deg(&self, joint: usize) -> Option<f32> {
        if joint == THUMB_ROTATOR || joint >= NUM_JOINTS || self.size_mm <= 0.0 {
            return None;
        }
        Some((100.0 * (1.0 - self.size_mm / 120.0)).clamp(5.0, 100.0))
    }
}

/// Faults the simulator injects; change them at run time with
/// [`SimHand::set_faults`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Probability that a reply is not sent.
    pub drop_reply_prob: f64,
    /// Probability that one byte of a sent reply is flipped.
    pub corrupt_reply_prob: f64,
    /// Probability that 1..16 random bytes are sent before a reply.
    pub garbage_prob: f64,
    /// Joints that do not move (their status bit is set while commanded
    /// away from where they are stuck).
    pub stalled: [bool; NUM_JOINTS],
    /// Joints whose drive falls short of a position command by this many
    /// degrees (a weak or slipping actuator): they settle, and press on an
    /// object, as if commanded that much less. 0 to 90.
    pub slack_deg: [f32; NUM_JOINTS],
    /// Answer every frame with this reply variant, whatever its header
    /// asks (e.g. V3: a hand that sends no touch data).
    pub force_variant: Option<ReplyVariant>,
}

impl Faults {
    /// Checks that every probability is in [0, 1].
    pub fn validate(&self) -> Result<(), SimError> {
        for (name, p) in [
            ("drop_reply_prob", self.drop_reply_prob),
            ("corrupt_reply_prob", self.corrupt_reply_prob),
            ("garbage_prob", self.garbage_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(SimError::Setting {
                    name,
                    value: p.to_string(),
                    expected: "a probability in [0, 1]",
                });
            }
        }
        if let Some(s) = self
            .slack_deg
            .iter()
            .find(|s| !(s.is_finite() && (0.0..=90.0).contains(*s)))
        {
            return Err(SimError::Setting {
                name: "slack_deg",
                value: s.to_string(),
                expected: "0 to 90 degrees",
            });
        }
        Ok(())
    }
}

/// Settings of the simulated hand.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Slave address the hand answers to.
    pub address: u8,
    /// Object between the fingers, if any.
    pub object: Option<VirtualObject>,
    /// First-order time constant of each joint.
    pub time_constant: Duration,
    /// Joint speed limit in degrees per second.
    pub max_speed_deg_s: f32,
    /// The hand leaves API control after this long without a valid frame.
    pub api_timeout: Duration,
    /// Touch reading per degree that a finger is commanded past contact.
    pub touch_gain_per_deg: f32,
    /// Constant offset on every touch site (sensor drift; 0 = none).
    pub touch_offset: u16,
    /// Squeeze (degrees past contact) above which the stall bit is set.
    pub stall_margin_deg: f32,
    /// Initial joint positions in degrees.
    pub initial_positions_deg: [f32; NUM_JOINTS],
    /// Faults active from the start.
    pub faults: Faults,
    /// Seed of the fault-injection random generator.
    pub seed: u64,
    /// If set, a symlink at this path always points at the current pty.
    pub link_path: Option<PathBuf>,
    /// If set, every position command received is appended to this new
    /// file as one line: the receive time in microseconds since the Unix
    /// epoch, then the 6 targets in degrees (a hand emulator that
    /// timestamps what it receives, for fail-safe timing).
    pub command_log: Option<PathBuf>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            address: DEFAULT_ADDRESS,
            object: None,
            time_constant: Duration::from_millis(50),
            max_speed_deg_s: 400.0,
            api_timeout: Duration::from_millis(300),
            touch_gain_per_deg: 60.0,
            touch_offset: 0,
            stall_margin_deg: 2.0,
            initial_positions_deg: [0.0; NUM_JOINTS],
            faults: Faults::default(),
            seed: 0x5EED,
            link_path: None,
            command_log: None,
        }
    }
}

impl SimConfig {
    /// Checks the settings: probabilities in [0, 1], finite positive
    /// dynamics, a finite object size ≥ 0 and initial positions in range.
    pub fn validate(&self) -> Result<(), SimError> {
        self.faults.validate()?;
        let bad = |name, value: String, expected| {
            Err(SimError::Setting {
                name,
                value,
                expected,
            })
        };
        if let Some(o) = self.object
            && !(o.size_mm.is_finite() && (0.0..=1000.0).contains(&o.size_mm))
        {
            return bad("object size_mm", o.size_mm.to_string(), "0 to 1000 mm");
        }
        if !(self.max_speed_deg_s.is_finite() && self.max_speed_deg_s > 0.0) {
            return bad(
                "max_speed_deg_s",
                self.max_speed_deg_s.to_string(),
                "a finite speed > 0",
            );
        }
        if !(self.touch_gain_per_deg.is_finite() && self.touch_gain_per_deg >= 0.0) {
            return bad(
                "touch_gain_per_deg",
                self.touch_gain_per_deg.to_string(),
                "a finite gain ≥ 0",
            );
        }
        if !self.stall_margin_deg.is_finite() {
            return bad(
                "stall_margin_deg",
                self.stall_margin_deg.to_string(),
                "a finite angle",
            );
        }
        let in_range = self
            .initial_positions_deg
            .iter()
            .zip(JOINT_RANGES_DEG)
            .all(|(p, (lo, hi))| p.is_finite() && *p >= lo && *p <= hi);
        if !in_range {
            return bad(
                "initial_positions_deg",
                format!("{:?}", self.initial_positions_deg),
                "finite angles within the joint ranges",
            );
        }
        Ok(())
    }
}

/// A copy of the simulator's state and counters.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSnapshot {
    /// Joint positions in degrees.
    pub positions_deg: [f32; NUM_JOINTS],
    /// Joint velocities in degrees per second.
    pub velocities_deg_s: [f32; NUM_JOINTS],
    /// Position targets in degrees (the held position when not in API
    /// control or in a non-position mode).
    pub targets_deg: [f32; NUM_JOINTS],
    /// Joints touching the object.
    pub in_contact: [bool; NUM_JOINTS],
    /// Current touch readings (raw 12 bit).
    pub touch: [u16; NUM_TOUCH],
    /// Current status byte.
    pub status: u8,
    /// Whether the hand is under API control.
    pub api_active: bool,
    /// Whether a pty is open (false after [`SimHand::disconnect`]).
    pub connected: bool,
    /// Thumb-rotator upsampling flag (0xC2/0xC3).
    pub upsampling: bool,
    /// Last grip requested (grip, speed).
    pub last_grip: Option<(u8, u8)>,
    /// Valid frames addressed to the hand.
    pub frames_received: u64,
    /// Control frames among them.
    pub control_frames: u64,
    /// Read-only frames among them.
    pub read_only_frames: u64,
    /// Leave-API frames among them.
    pub leave_api_frames: u64,
    /// Frames with a valid checksum but another address.
    pub wrong_address: u64,
    /// Frames with a valid checksum that are not a known command.
    pub unknown_frames: u64,
    /// Frames rejected for their checksum.
    pub bad_checksums: u64,
    /// Replies written.
    pub replies_sent: u64,
    /// Replies dropped by fault injection.
    pub replies_dropped: u64,
    /// Replies corrupted by fault injection.
    pub replies_corrupted: u64,
    /// Garbage bursts injected.
    pub garbage_bursts: u64,
    /// Replies whose write failed.
    pub write_failures: u64,
    /// Times the hand entered API control.
    pub api_entries: u64,
    /// Times the hand left API control for lack of frames.
    pub api_timeouts: u64,
    /// Number of ptys opened (1 + reopens).
    pub ptys_opened: u64,
    /// The last control command received.
    pub last_command: Option<Command>,
    /// Position commands received whose targets were not all open (0°).
    pub non_open_commands: u64,
}

impl SimSnapshot {
    fn new(cfg: &SimConfig) -> Self {
        SimSnapshot {
            positions_deg: cfg.initial_positions_deg,
            velocities_deg_s: [0.0; NUM_JOINTS],
            targets_deg: cfg.initial_positions_deg,
            in_contact: [false; NUM_JOINTS],
            touch: [cfg.touch_offset.min(4095); NUM_TOUCH],
            status: 0,
            api_active: false,
            connected: true,
            upsampling: false,
            last_grip: None,
            frames_received: 0,
            control_frames: 0,
            read_only_frames: 0,
            leave_api_frames: 0,
            wrong_address: 0,
            unknown_frames: 0,
            bad_checksums: 0,
            replies_sent: 0,
            replies_dropped: 0,
            replies_corrupted: 0,
            garbage_bursts: 0,
            write_failures: 0,
            api_entries: 0,
            api_timeouts: 0,
            ptys_opened: 0,
            last_command: None,
            non_open_commands: 0,
        }
    }
}

/// How a joint is driven.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Drive {
    /// Toward a position (degrees).
    Position(f32),
    /// At a velocity (degrees per second).
    Velocity(f32),
}

/// Per-site weight of a finger's contact force (the distal sites press most).
const SITE_WEIGHTS: [f32; 6] = [1.0, 0.85, 0.7, 0.9, 0.75, 0.6];

/// Touch counts per newton of load that a touching site adds while the
/// object hangs in the grip (its weight no longer on the table): the
/// tactile cue of a lift, and of a set-down when it goes away.
pub const LOAD_COUNTS_PER_N: f32 = 400.0;

/// Touch counts of one site per newton of normal force it presses with:
/// [`SimPhysics::normal_forces_n`] turns a finger's squeeze into newtons
/// with it (a 20° squeeze at the default gain is about 5.8 N a finger).
pub const COUNTS_PER_NEWTON: f32 = 1000.0;

/// The hand's physics and API state, independent of any I/O.
#[derive(Debug, Clone)]
struct HandModel {
    drive: [Drive; NUM_JOINTS],
    last_valid: Option<Instant>,
    snap: SimSnapshot,
}

impl HandModel {
    fn new(cfg: &SimConfig) -> Self {
        HandModel {
            drive: cfg.initial_positions_deg.map(Drive::Position),
            last_valid: None,
            snap: SimSnapshot::new(cfg),
        }
    }

    fn hold(&mut self) {
        for j in 0..NUM_JOINTS {
            self.drive[j] = Drive::Position(self.snap.positions_deg[j]);
        }
    }

    /// Advances the physics by `dt` seconds.
    #[allow(clippy::needless_range_loop)] // indexes several per-joint arrays
    fn step(
        &mut self,
        dt: f32,
        cfg: &SimConfig,
        object: Option<VirtualObject>,
        load_n: f32,
        faults: &Faults,
    ) {
        let load_counts = if load_n.is_finite() {
            LOAD_COUNTS_PER_N * load_n.clamp(0.0, 100.0)
        } else {
            0.0
        };
        let tau = cfg.time_constant.as_secs_f32().max(1e-4);
        let vmax = cfg.max_speed_deg_s.max(0.0);
        let mut status = 0u8;
        for j in 0..NUM_JOINTS {
            let (lo, hi) = JOINT_RANGES_DEG[j];
            let pos = self.snap.positions_deg[j];
            let contact = object.and_then(|o| o.contact_angle_deg(j));
            let (want_v, target) = match self.drive[j] {
                Drive::Position(t) => {
                    // The slack is validated (0 to 90°) on its way in.
                    let t = (t - faults.slack_deg[j]).clamp(lo, hi);
                    // Exact first-order step, then the speed limit.
                    let next = t + (pos - t) * (-dt / tau).exp();
                    ((next - pos) / dt.max(1e-6), t)
                }
                Drive::Velocity(v) => (v, if v > 0.0 { hi } else { lo }),
            };
            let v = want_v.clamp(-vmax, vmax);
            let mut next = if faults.stalled[j] {
                pos
            } else {
                (pos + v * dt).clamp(lo, hi)
            };
            let mut squeeze = 0.0;
            let mut touching = false;
            if let Some(c) = contact
                && next >= c
            {
                // Cannot close past the object (nor further, if already inside).
                next = next.min(pos.max(c));
                touching = true;
                squeeze = (target - c).max(0.0);
            }
            let actual_v = (next - pos) / dt.max(1e-6);
            self.snap.positions_deg[j] = next;
            self.snap.velocities_deg_s[j] = actual_v;
            self.snap.targets_deg[j] = match self.drive[j] {
                Drive::Position(t) => t.clamp(lo, hi),
                Drive::Velocity(_) => next,
            };
            self.snap.in_contact[j] = touching;
            let stuck = faults.stalled[j] && (target - pos).abs() > cfg.stall_margin_deg;
            if (touching && squeeze > cfg.stall_margin_deg) || stuck {
                status |= 1 << j;
            }
            if j < 5 {
                for (s, w) in SITE_WEIGHTS.iter().enumerate() {
                    let force = if touching {
                        (cfg.touch_gain_per_deg * squeeze + load_counts) * w
                    } else {
                        0.0
                    };
                    let raw = (force + f32::from(cfg.touch_offset)).clamp(0.0, 4095.0);
                    self.snap.touch[j * 6 + s] = raw as u16;
                }
            }
        }
        self.snap.status = status;
    }

    /// The reply this hand would send now for `header`.
    fn reply(&self, header: u8, variant: ReplyVariant) -> Reply {
        let positions = self.snap.positions_deg.map(position_to_raw);
        let mut currents = [0i16; NUM_JOINTS];
        let mut rotor = [0i16; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let v = self.snap.velocities_deg_s[j];
            let mut amps = 0.0008 * v + 0.05 * v.signum() * f32::from(u8::from(v.abs() > 1.0));
            if self.snap.in_contact[j] {
                amps += 0.3 + 0.02 * (self.snap.targets_deg[j] - self.snap.positions_deg[j]);
            }
            currents[j] = crate::protocol::torque_to_raw(amps.clamp(-3.0, 3.0));
            let gear = if j == THUMB_ROTATOR {
                ROTATOR_GEAR_RATIO
            } else {
                FINGER_GEAR_RATIO
            };
            let rotor_rad_s = v.to_radians() * gear;
            rotor[j] = (rotor_rad_s * 4.0).clamp(-32767.0, 32767.0) as i16;
        }
        let data = match variant {
            ReplyVariant::V1 => ReplyData::V1 {
                currents,
                touch: self.snap.touch,
            },
            ReplyVariant::V2 => ReplyData::V2 {
                rotor_velocities: rotor,
                touch: self.snap.touch,
            },
            ReplyVariant::V3 => ReplyData::V3 {
                currents,
                rotor_velocities: rotor,
            },
        };
        Reply {
            header,
            positions,
            data,
            status: self.snap.status,
        }
    }

    /// Leaves API control if no valid frame arrived within the timeout.
    fn check_timeout(&mut self, now: Instant, cfg: &SimConfig) {
        if let (true, Some(t)) = (self.snap.api_active, self.last_valid)
            && now.saturating_duration_since(t) > cfg.api_timeout
        {
            self.snap.api_active = false;
            self.snap.api_timeouts += 1;
            self.hold();
            debug!("simulated hand left API control (timeout)");
        }
    }

    /// Applies one valid command; returns the reply header and variant if
    /// the hand answers it.
    fn apply(&mut self, command: Command, now: Instant) -> Option<(u8, ReplyVariant)> {
        self.snap.frames_received += 1;
        if self.snap.api_active {
            self.last_valid = Some(now);
        }
        match command {
            Command::Control {
                mode,
                variant,
                values,
            } => {
                self.snap.control_frames += 1;
                self.snap.last_command = Some(command);
                if mode == ControlMode::Position && values.iter().any(|v| *v != 0) {
                    self.snap.non_open_commands += 1;
                }
                if !self.snap.api_active {
                    self.snap.api_active = true;
                    self.snap.api_entries += 1;
                }
                self.last_valid = Some(now);
                self.drive = values.map(|v| match mode {
                    ControlMode::Position => Drive::Position(crate::protocol::raw_to_position(v)),
                    ControlMode::Velocity => Drive::Velocity(raw_to_velocity(v)),
                    ControlMode::Torque => {
                        Drive::Velocity(raw_to_current(v).clamp(-1.0, 1.0) * 400.0)
                    }
                    ControlMode::Duty => Drive::Velocity(raw_to_duty(v).clamp(-100.0, 100.0) * 4.0),
                });
                Some((command.header(), variant))
            }
            Command::ReadOnly { variant } => {
                self.snap.read_only_frames += 1;
                Some((command.header(), variant))
            }
            Command::LeaveApi => {
                self.snap.leave_api_frames += 1;
                if self.snap.api_active {
                    self.snap.api_active = false;
                    self.hold();
                }
                None
            }
            Command::UpsamplingOn => {
                self.snap.upsampling = true;
                None
            }
            Command::UpsamplingOff => {
                self.snap.upsampling = false;
                None
            }
            Command::Grip { grip, speed } => {
                self.snap.last_grip = Some((grip, speed));
                None
            }
        }
    }
}

enum Request {
    Disconnect { reopen_after: Option<Duration> },
}

struct Inner {
    faults: Faults,
    object: Option<VirtualObject>,
    load_n: f32,
    snapshot: SimSnapshot,
    requests: VecDeque<Request>,
    path: PathBuf,
}

struct Shared {
    stop: AtomicBool,
    inner: Mutex<Inner>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves plain data behind: go on.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Handle to a running simulated hand. Dropping it stops the thread.
pub struct SimHand {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    link_path: Option<PathBuf>,
}

impl std::fmt::Debug for SimHand {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimHand")
            .field("path", &self.path())
            .finish()
    }
}

/// Whether `link` is still the symlink this simulator made to `target`.
fn is_our_link(link: &Path, target: &Path) -> bool {
    std::fs::symlink_metadata(link).is_ok_and(|m| m.file_type().is_symlink())
        && std::fs::read_link(link).is_ok_and(|t| t == target)
}

/// Removes `link` only if it is the symlink this simulator made to `target`.
fn remove_our_link(link: &Path, target: Option<&Path>) {
    if let Some(t) = target
        && is_our_link(link, t)
    {
        let _ = std::fs::remove_file(link);
    }
}

/// Creates the symlink `link` → `path`; refuses to replace anything
/// (`symlink` fails if the name exists, so this never races).
fn make_link(link: &Path, path: &Path) -> Result<(), SimError> {
    std::os::unix::fs::symlink(path, link).map_err(|source| {
        if source.kind() == ErrorKind::AlreadyExists {
            let what = match std::fs::symlink_metadata(link) {
                Ok(m) if m.file_type().is_symlink() => {
                    "a symbolic link this simulator did not create is there"
                }
                Ok(m) if m.is_dir() => "a directory is there",
                _ => "a file is there",
            };
            SimError::LinkTaken {
                path: link.to_path_buf(),
                reason: what,
            }
        } else {
            SimError::Symlink {
                path: link.to_path_buf(),
                source,
            }
        }
    })
}

fn open_pty(link_path: Option<&Path>) -> Result<(TTYPort, PathBuf), SimError> {
    let (mut master, slave) = TTYPort::pair().map_err(SimError::Pty)?;
    let path = PathBuf::from(slave.name().ok_or(SimError::NoPath)?);
    // Let go of the slave: the client's open is then the only one, and its
    // last close resets the tty (exclusive flag included) for a reconnect.
    drop(slave);
    master
        .set_timeout(Duration::from_millis(1))
        .map_err(SimError::Pty)?;
    if let Some(link) = link_path {
        make_link(link, &path)?;
    }
    Ok((master, path))
}

impl SimHand {
    /// Opens a pty and starts the simulated hand on its own thread.
    /// The settings are checked first ([`SimConfig::validate`]); a
    /// [`SimConfig::link_path`] that is already taken is refused.
    pub fn spawn(config: SimConfig) -> Result<SimHand, SimError> {
        config.validate()?;
        let log = match &config.command_log {
            Some(p) => Some(std::io::LineWriter::new(create_log(p).map_err(
                |source| SimError::Log {
                    path: p.clone(),
                    source,
                },
            )?)),
            None => None,
        };
        let (master, path) = open_pty(config.link_path.as_deref())?;
        let mut snapshot = SimSnapshot::new(&config);
        snapshot.ptys_opened = 1;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            inner: Mutex::new(Inner {
                faults: config.faults.clone(),
                object: config.object,
                load_n: 0.0,
                snapshot,
                requests: VecDeque::new(),
                path: path.clone(),
            }),
        });
        info!(path = %path.display(), "simulated hand listening");
        let link_path = config.link_path.clone();
        let thread_shared = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("sim-hand".into())
            .spawn(move || run(config, master, thread_shared, log))
            .map_err(SimError::Thread)?;
        Ok(SimHand {
            shared,
            thread: Some(thread),
            link_path,
        })
    }

    /// The path a client opens: the symlink if [`SimConfig::link_path`] is
    /// set, the current pty slave otherwise.
    pub fn path(&self) -> PathBuf {
        match &self.link_path {
            Some(p) => p.clone(),
            None => self.shared.lock().path.clone(),
        }
    }

    /// The current pty slave path (changes after a reopen).
    pub fn pty_path(&self) -> PathBuf {
        self.shared.lock().path.clone()
    }

    /// A copy of the current state and counters.
    pub fn snapshot(&self) -> SimSnapshot {
        self.shared.lock().snapshot.clone()
    }

    /// The faults in force.
    pub fn faults(&self) -> Faults {
        self.shared.lock().faults.clone()
    }

    /// Replaces the faults in force; faults that [`Faults::validate`]
    /// refuses are refused, and the ones in force stay.
    pub fn set_faults(&self, faults: Faults) -> Result<(), SimError> {
        faults.validate()?;
        self.shared.lock().faults = faults;
        Ok(())
    }

    /// Replaces the object between the fingers.
    pub fn set_object(&self, object: Option<VirtualObject>) {
        self.shared.lock().object = object;
    }

    /// Sets the load the grip carries, newtons (the object's weight while
    /// it is lifted off the table; 0 while it rests on it). Touching sites
    /// read [`LOAD_COUNTS_PER_N`] more counts per newton.
    pub fn set_load(&self, load_n: f32) {
        self.shared.lock().load_n = load_n;
    }

    /// Closes the pty (clients see a hang-up); with `reopen_after`, opens a
    /// new one after that delay. The symlink of [`SimConfig::link_path`] is
    /// removed meanwhile and then points at the new pty; a bare pty path
    /// may be reused by whichever pty is opened next, so clients that
    /// reconnect should use the symlink.
    pub fn disconnect(&self, reopen_after: Option<Duration>) {
        self.shared
            .lock()
            .requests
            .push_back(Request::Disconnect { reopen_after });
    }

    /// Stops the thread and returns the final state.
    pub fn shutdown(mut self) -> Result<SimSnapshot, SimError> {
        self.stop_thread()?;
        Ok(self.snapshot())
    }

    fn stop_thread(&mut self) -> Result<(), SimError> {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| SimError::Panicked)?;
        }
        Ok(())
    }
}

impl Drop for SimHand {
    fn drop(&mut self) {
        if let Err(e) = self.stop_thread() {
            warn!(error = %e, "simulated hand did not stop cleanly");
        }
        if let Some(link) = &self.link_path {
            let target = self.shared.lock().path.clone();
            remove_our_link(link, Some(&target));
        }
    }
}

/// The simulated hand's physics without a pty or a thread, stepped by the
/// caller in simulated time (`autograsp eval`): the same joint dynamics,
/// object contact, touch readings and replies as [`SimHand`], under API
/// position control from the first command.
#[derive(Debug, Clone)]
pub struct SimPhysics {
    cfg: SimConfig,
    model: HandModel,
}

impl SimPhysics {
    /// A hand at `cfg`'s initial positions (its faults are not injected).
    pub fn new(cfg: SimConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let model = HandModel::new(&cfg);
        Ok(SimPhysics { cfg, model })
    }

    /// Commands position targets in degrees (clamped to the joint ranges
    /// by the physics, as on the hand).
    pub fn command_positions(&mut self, targets_deg: &[f32; NUM_JOINTS]) {
        self.model.snap.api_active = true;
        for (d, t) in self.model.drive.iter_mut().zip(targets_deg) {
            *d = Drive::Position(if t.is_finite() { *t } else { 0.0 });
        }
    }

    /// Advances the physics by `dt` seconds in steps of at most 2 ms with
    /// `object` between the fingers and `load_n` newtons in the grip.
    pub fn step(&mut self, dt: f32, object: Option<VirtualObject>, load_n: f32) {
        let faults = Faults::default();
        let mut left = dt.max(0.0);
        while left > 1e-7 {
            let h = left.min(0.002);
            self.model.step(h, &self.cfg, object, load_n, &faults);
            left -= h;
        }
    }

    /// The V1 reply (positions, currents, touch) the hand would send now.
    pub fn reply(&self) -> Reply {
        self.model.reply(0x21, ReplyVariant::V1)
    }

    /// The state now.
    pub fn snapshot(&self) -> &SimSnapshot {
        &self.model.snap
    }

    /// The normal force each finger (index, middle, ring, little, thumb
    /// flexor) presses on `object` with now, newtons: its squeeze (the
    /// commanded angle past contact) through the touch gain, summed over
    /// its six sites, at [`COUNTS_PER_NEWTON`]; 0 for a finger not
    /// touching. The load of a lifted object is not part of it.
    pub fn normal_forces_n(&self, object: Option<VirtualObject>) -> [f32; 5] {
        normal_forces_n(&self.model.snap, &self.cfg, object)
    }
}

/// [`SimPhysics::normal_forces_n`] for a hand in state `snap` under `cfg`
/// (e.g. a [`SimHand::snapshot`]).
pub fn normal_forces_n(
    snap: &SimSnapshot,
    cfg: &SimConfig,
    object: Option<VirtualObject>,
) -> [f32; 5] {
    let mut out = [0f32; 5];
    let Some(o) = object else {
        return out;
    };
    let sites: f32 = SITE_WEIGHTS.iter().sum();
    for (j, f) in out.iter_mut().enumerate() {
        let Some(c) = o.contact_angle_deg(j) else {
            continue;
        };
        if snap.in_contact[j] {
            let squeeze = (snap.targets_deg[j] - c).max(0.0);
            *f = cfg.touch_gain_per_deg * squeeze * sites / COUNTS_PER_NEWTON;
        }
    }
    out
}

/// Answers the decoded `frames` (clearing them) into `out`, with the
/// faults in force; returns the number of replies written to `out`.
#[allow(clippy::too_many_arguments)]
fn answer(
    frames: &mut Vec<Vec<u8>>,
    model: &mut HandModel,
    cfg: &SimConfig,
    faults: &Faults,
    now: Instant,
    rng: &mut StdRng,
    out: &mut Vec<u8>,
    log: &mut Option<CommandLog>,
) -> u64 {
    let mut replies = 0u64;
    for raw in frames.drain(..) {
        let cmd = match Command::decode_raw(&raw) {
            Ok(c) => c,
            Err(e) => {
                model.snap.unknown_frames += 1;
                debug!(error = %e, "simulated hand: unknown frame");
                continue;
            }
        };
        if cmd.address != cfg.address {
            model.snap.wrong_address += 1;
            continue;
        }
        if let Command::Control {
            mode: ControlMode::Position,
            values,
            ..
        } = cmd.command
        {
            log_command(log, &values);
        }
        let Some((header, asked)) = model.apply(cmd.command, now) else {
            continue;
        };
        let (header, variant) = match faults.force_variant {
            Some(v) => ((header & 0xF0) | v.nibble(), v),
            None => (header, asked),
        };
        let reply = model.reply(header, variant);
        if rng.random::<f64>() < faults.drop_reply_prob {
            model.snap.replies_dropped += 1;
            continue;
        }
        if rng.random::<f64>() < faults.garbage_prob {
            let len = rng.random_range(1..=16);
            out.extend((0..len).map(|_| rng.random::<u8>()));
            model.snap.garbage_bursts += 1;
        }
        let start = out.len();
        crate::protocol::stuff_into(&reply.encode_raw(), out);
        if rng.random::<f64>() < faults.corrupt_reply_prob {
            // Flip bits in one byte between the delimiters.
            let inner = start + 1..out.len() - 1;
            let at = rng.random_range(inner);
            out[at] ^= rng.random_range(1..=255u8);
            model.snap.replies_corrupted += 1;
        }
        replies += 1;
    }
    replies
}

/// The simulator thread: one [`SimThread::tick`] per loop until stopped.
fn run(cfg: SimConfig, master: TTYPort, shared: Arc<Shared>, log: Option<CommandLog>) {
    let mut sim = SimThread::new(cfg, master, shared);
    sim.log = log;
    while !sim.shared.stop.load(Ordering::SeqCst) {
        sim.tick();
    }
    debug!("simulated hand thread stopped");
}

/// The simulator thread's state.
struct SimThread {
    cfg: SimConfig,
    shared: Arc<Shared>,
    /// The pty's master side; None while disconnected.
    port: Option<TTYPort>,
    /// When a disconnected pty reopens (None: not scheduled).
    reopen_at: Option<Instant>,
    model: HandModel,
    decoder: FrameDecoder,
    frames: Vec<Vec<u8>>,
    rng: StdRng,
    /// When the model last stepped.
    last: Instant,
    buf: [u8; 1024],
    out: Vec<u8>,
    /// Bad checksums counted by decoders of earlier ptys.
    bad_base: u64,
    /// Where received position commands are logged.
    log: Option<CommandLog>,
}

/// The command log's writer.
type CommandLog = std::io::LineWriter<std::fs::File>;

/// Creates the command log: a new file, never through a symlink.
fn create_log(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path)
}

/// Appends one position command to the log (a write error stops the log).
fn log_command(log: &mut Option<CommandLog>, values: &[i16; NUM_JOINTS]) {
    let Some(w) = log.as_mut() else {
        return;
    };
    let us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros());
    let deg = values.map(crate::protocol::raw_to_position);
    let line = format!(
        "{us} {}\n",
        deg.iter()
            .map(|v| format!("{v:.2}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    if let Err(e) = w.write_all(line.as_bytes()) {
        warn!(error = %e, "simulated hand: command log write failed; log stopped");
        *log = None;
    }
}

impl SimThread {
    fn new(cfg: SimConfig, master: TTYPort, shared: Arc<Shared>) -> Self {
        let mut model = HandModel::new(&cfg);
        model.snap.ptys_opened = 1;
        SimThread {
            rng: StdRng::seed_from_u64(cfg.seed),
            cfg,
            shared,
            port: Some(master),
            reopen_at: None,
            model,
            decoder: FrameDecoder::for_commands(),
            frames: Vec::new(),
            last: Instant::now(),
            buf: [0u8; 1024],
            out: Vec::with_capacity(256),
            bad_base: 0,
            log: None,
        }
    }

    /// One pass: requests, reopening, input, the model's step, the
    /// replies.
    fn tick(&mut self) {
        let request = self.shared.lock().requests.pop_front();
        if let Some(Request::Disconnect { reopen_after }) = request {
            self.disconnect(reopen_after);
        }
        if self.port.is_none() {
            self.reopen_if_due();
            std::thread::sleep(Duration::from_millis(2));
        }
        let n = self.read_input();
        self.frames.clear();
        self.decoder.push(&self.buf[..n], &mut self.frames);
        // Faults and object as they are now, after the wait for input: a
        // change made before a frame was sent applies to that frame.
        let (faults, object, load_n) = {
            let inner = self.shared.lock();
            (inner.faults.clone(), inner.object, inner.load_n)
        };
        let now = Instant::now();
        let dt = now.saturating_duration_since(self.last).as_secs_f32();
        self.last = now;
        if dt > 0.0 {
            self.model.step(dt, &self.cfg, object, load_n, &faults);
        }
        self.out.clear();
        let replies = answer(
            &mut self.frames,
            &mut self.model,
            &self.cfg,
            &faults,
            now,
            &mut self.rng,
            &mut self.out,
            &mut self.log,
        );
        self.model.check_timeout(now, &self.cfg);
        self.publish_and_reply(replies);
    }

    /// Closes the pty (a simulated unplug); it reopens after
    /// `reopen_after`, or never.
    fn disconnect(&mut self, reopen_after: Option<Duration>) {
        self.model.snap.connected = false;
        self.shared.lock().snapshot.connected = false;
        if self.port.take().is_some() {
            info!("simulated hand: pty closed (disconnect)");
        }
        // The pty number will be reused by the next pty anyone opens:
        // leave no link pointing at it.
        if let Some(link) = &self.cfg.link_path {
            let target = self.shared.lock().path.clone();
            remove_our_link(link, Some(&target));
        }
        self.bad_base += self.decoder.stats().bad_checksum;
        self.decoder = FrameDecoder::for_commands();
        self.reopen_at = reopen_after.map(|d| Instant::now() + d);
    }

    /// Opens a new pty once the reopen time has come.
    fn reopen_if_due(&mut self) {
        if self.reopen_at.is_none_or(|t| Instant::now() < t) {
            return;
        }
        match open_pty(self.cfg.link_path.as_deref()) {
            Ok((p, path)) => {
                info!(path = %path.display(), "simulated hand: pty reopened");
                self.port = Some(p);
                self.reopen_at = None;
                self.model.snap.connected = true;
                self.model.snap.ptys_opened += 1;
                self.shared.lock().path = path;
            }
            Err(e) => warn!(error = %e, "simulated hand: reopen failed, retrying"),
        }
    }

    /// Reads whatever the client sent into `buf` (waits at most 1 ms);
    /// returns the byte count.
    fn read_input(&mut self) -> usize {
        let Some(p) = self.port.as_mut() else {
            return 0;
        };
        match p.read(&mut self.buf) {
            Ok(k) => k,
            Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => 0,
            Err(_) => {
                // No client has the slave open (hang-up): wait for one.
                std::thread::sleep(Duration::from_millis(2));
                0
            }
        }
    }

    /// Publishes the state, then writes the `replies` in `out`.
    fn publish_and_reply(&mut self, replies: u64) {
        let snap = &mut self.model.snap;
        snap.bad_checksums = self.bad_base + self.decoder.stats().bad_checksum;
        snap.replies_sent += replies;
        // Publish the state before the replies go out, so that a client that
        // has a reply in hand sees a snapshot at least as new as it.
        self.shared.lock().snapshot = snap.clone();
        if replies > 0
            && let Some(p) = self.port.as_mut()
            && let Err(e) = p.write_all(&self.out)
        {
            snap.replies_sent -= replies;
            snap.write_failures += replies;
            debug!(error = %e, "simulated hand: reply write failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settle(model: &mut HandModel, cfg: &SimConfig, obj: Option<VirtualObject>, secs: f32) {
        let faults = Faults::default();
        let steps = (secs / 0.002) as usize;
        for _ in 0..steps {
            model.step(0.002, cfg, obj, 0.0, &faults);
        }
    }

    #[test]
    fn joints_approach_targets_with_speed_limit() {
        let cfg = SimConfig::default();
        let mut m = HandModel::new(&cfg);
        let now = Instant::now();
        let cmd = Command::position_deg(&[90.0, 90.0, 90.0, 90.0, 90.0, -90.0], ReplyVariant::V1);
        assert!(m.apply(cmd, now).is_some());
        assert!(m.snap.api_active);
        // 50 ms at ≤ 400°/s: at most 20°.
        settle(&mut m, &cfg, None, 0.05);
        assert!(m.snap.positions_deg[0] > 5.0 && m.snap.positions_deg[0] <= 20.5);
        settle(&mut m, &cfg, None, 1.0);
        for j in 0..5 {
            assert!((m.snap.positions_deg[j] - 90.0).abs() < 0.5);
        }
        assert!((m.snap.positions_deg[5] + 90.0).abs() < 0.5);
        assert_eq!(m.snap.status, 0);
    }

    #[test]
    fn object_stops_fingers_and_raises_touch() {
        let cfg = SimConfig::default();
        let obj = Some(VirtualObject { size_mm: 60.0 });
        let c = obj.and_then(|o| o.contact_angle_deg(0)).unwrap();
        assert!((c - 50.0).abs() < 1e-4);
        let mut m = HandModel::new(&cfg);
        m.apply(
            Command::position_deg(&[30.0, 30.0, 30.0, 30.0, 30.0, -30.0], ReplyVariant::V1),
            Instant::now(),
        );
        settle(&mut m, &cfg, obj, 1.0);
        assert!(m.snap.touch.iter().all(|&t| t == 0), "no contact yet");
        m.apply(
            Command::position_deg(&[80.0, 80.0, 80.0, 80.0, 80.0, -80.0], ReplyVariant::V1),
            Instant::now(),
        );
        settle(&mut m, &cfg, obj, 1.0);
        assert!((m.snap.positions_deg[0] - 50.0).abs() < 0.01);
        assert!(m.snap.in_contact[0] && !m.snap.in_contact[5]);
        // 30° of squeeze × 60 = 1800 on the first site.
        assert!(
            (1795..=1800).contains(&m.snap.touch[0]),
            "{}",
            m.snap.touch[0]
        );
        assert_eq!(m.snap.status, 0b1_1111);
        let reply = m.reply(0x10, ReplyVariant::V1);
        assert!(reply.touch_newtons().unwrap()[0] > 3.0);
        assert!(reply.joint_overridden(0) && !reply.joint_overridden(5));
    }

    #[test]
    fn a_slack_joint_presses_as_if_commanded_less() {
        let cfg = SimConfig::default();
        let obj = Some(VirtualObject { size_mm: 60.0 });
        let mut m = HandModel::new(&cfg);
        m.apply(
            Command::position_deg(&[80.0, 80.0, 80.0, 80.0, 80.0, -80.0], ReplyVariant::V1),
            Instant::now(),
        );
        let mut faults = Faults::default();
        faults.slack_deg[..5].fill(10.0);
        for _ in 0..500 {
            m.step(0.002, &cfg, obj, 0.0, &faults);
        }
        // Still on the object (contact at 50°), with 20° of squeeze, not 30.
        assert!((m.snap.positions_deg[0] - 50.0).abs() < 0.01);
        assert!(
            (1195..=1200).contains(&m.snap.touch[0]),
            "{}",
            m.snap.touch[0]
        );
        assert!(
            (m.snap.targets_deg[0] - 80.0).abs() < 0.01,
            "the hand reports its command: {}",
            m.snap.targets_deg[0]
        );
        // Past the squeeze the fingers come off the object.
        faults.slack_deg[..5].fill(40.0);
        for _ in 0..500 {
            m.step(0.002, &cfg, obj, 0.0, &faults);
        }
        assert!((m.snap.positions_deg[0] - 40.0).abs() < 0.5);
        assert_eq!(m.snap.touch[0], 0);
        faults.slack_deg[2] = f32::NAN;
        assert!(faults.validate().is_err());
        faults.slack_deg[2] = 91.0;
        assert!(faults.validate().is_err());
    }

    #[test]
    fn timeout_and_leave_api() {
        let cfg = SimConfig::default();
        let mut m = HandModel::new(&cfg);
        let t0 = Instant::now();
        m.apply(Command::position_deg(&[50.0; 6], ReplyVariant::V3), t0);
        m.check_timeout(t0 + Duration::from_millis(200), &cfg);
        assert!(m.snap.api_active);
        m.check_timeout(t0 + Duration::from_millis(301), &cfg);
        assert!(!m.snap.api_active);
        assert_eq!(m.snap.api_timeouts, 1);
        m.apply(Command::position_deg(&[50.0; 6], ReplyVariant::V3), t0);
        assert_eq!(m.snap.api_entries, 2);
        assert!(m.apply(Command::LeaveApi, t0).is_none());
        assert!(!m.snap.api_active);
    }
}
