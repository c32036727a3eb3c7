//! Targets that do not come from the policy: teleoperation sources for
//! `collect` (`udp:HOST:PORT`, `keys`, `scripted`), the wearer's
//! direct-control override (`--override keys|udp:HOST:PORT`), and the
//! [`StepHook`] through which both reach the control loop.
//!
//! Every source runs on a thread of its own and leaves its newest value in
//! a [`Latest`] cell; the command tick only polls that cell (a lock held
//! for a copy, and never waited for: a busy cell counts as "nothing new").
//! A source that falls silent leaves its last value; a malformed input is
//! counted and ignored, never commanded. Whatever the hook returns goes
//! through the same [`SafetyLimits`](crate::control::SafetyLimits) clamps
//! and rate limit as the policy's commands.

mod hold;
pub mod keys;
pub mod scripted;
pub mod udp;

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, TryLockError};

use thiserror::Error;

use crate::control::PROPRIO_WIDTH;
use crate::protocol::{JOINT_RANGES_DEG, NUM_JOINTS, OPEN_POSITION_DEG};
pub use hold::HoldPolicy;

/// Errors of the teleoperation and override sources.
#[derive(Debug, Error)]
pub enum TeleopError {
    /// The source description is not one of the accepted forms.
    #[error("invalid {what} source {given:?}: expected {expected}")]
    Spec {
        /// `--teleop` or `--override`.
        what: &'static str,
        /// What was given.
        given: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// The UDP socket could not be opened.
    #[error("cannot listen for UDP datagrams on {addr}")]
    Bind {
        /// The address.
        addr: String,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The terminal could not be put into raw mode.
    #[error("keyboard source: {0}")]
    Terminal(String),
    /// A source thread could not start.
    #[error("cannot start the {0} thread")]
    Thread(&'static str, #[source] std::io::Error),
}

/// The wearer's override mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ControlMode {
    /// The target source (the policy, or the teleoperator in `collect`).
    #[default]
    Auto,
    /// The open hand.
    Open,
    /// The [`CLOSE_GRIP_DEG`] grip, each finger stopping where its force
    /// reaches [`CLOSE_FORCE_LIMIT`].
    Close,
    /// The position commanded when `hold` began.
    Hold,
}

impl ControlMode {
    /// The name shown in the status line and recorded (`auto`, `open`,
    /// `close`, `hold`).
    pub fn name(self) -> &'static str {
        match self {
            ControlMode::Auto => "auto",
            ControlMode::Open => "open",
            ControlMode::Close => "close",
            ControlMode::Hold => "hold",
        }
    }

    /// The dataset's `control_mode` code: 0 auto, 1 open, 2 close, 3 hold.
    pub fn code(self) -> i64 {
        match self {
            ControlMode::Auto => 0,
            ControlMode::Open => 1,
            ControlMode::Close => 2,
            ControlMode::Hold => 3,
        }
    }

    /// Parses a mode name (ASCII, case-insensitive, surrounding white
    /// space ignored); the single letters `a`, `o`, `c`, `h` too.
    pub fn parse(text: &str) -> Option<Self> {
        match text.trim().to_ascii_lowercase().as_str() {
            "auto" | "a" => Some(ControlMode::Auto),
            "open" | "o" => Some(ControlMode::Open),
            "close" | "c" => Some(ControlMode::Close),
            "hold" | "h" => Some(ControlMode::Hold),
            _ => None,
        }
    }
}

impl fmt::Display for ControlMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The `close` override's grip (degrees, joint order): a power grasp with
/// the thumb in opposition.
pub const CLOSE_GRIP_DEG: [f32; NUM_JOINTS] = [80.0, 80.0, 80.0, 80.0, 70.0, -70.0];
/// The `close` override's force limit: a finger (or the thumb flexor)
/// whose six calibrated force readings sum to at least this stops closing
/// and keeps its measured position.
pub const CLOSE_FORCE_LIMIT: f32 = 600.0;

/// Summed calibrated force of the finger that `joint` moves (index,
/// middle, ring, pinky, thumb; the rotator has none).
pub fn finger_force(state: &[f32; PROPRIO_WIDTH], joint: usize) -> Option<f32> {
    if joint >= 5 {
        return None;
    }
    let start = NUM_JOINTS + joint * 6;
    Some(state[start..start + 6].iter().sum())
}

/// The newest value of a source, shared between its thread and the tick.
#[derive(Debug)]
pub struct Latest<T> {
    cell: Arc<Mutex<Option<(u64, T)>>>,
    seen: u64,
}

impl<T> Clone for Latest<T> {
    fn clone(&self) -> Self {
        Latest {
            cell: Arc::clone(&self.cell),
            seen: self.seen,
        }
    }
}

impl<T: Copy> Default for Latest<T> {
    fn default() -> Self {
        Latest {
            cell: Arc::new(Mutex::new(None)),
            seen: 0,
        }
    }
}

impl<T: Copy> Latest<T> {
    /// An empty cell.
    pub fn new() -> Self {
        Self::default()
    }

    /// Stores `value` as the newest (the source thread's side).
    pub fn set(&self, value: T) {
        let mut g = self.cell.lock().unwrap_or_else(|p| p.into_inner());
        let n = g.as_ref().map_or(1, |(n, _)| n.wrapping_add(1));
        *g = Some((n, value));
    }

    /// The newest value if one came since the last poll through this
    /// handle; never waits (a cell being written counts as nothing new).
    pub fn poll(&mut self) -> Option<T> {
        let g = match self.cell.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            Err(TryLockError::WouldBlock) => return None,
        };
        match *g {
            Some((n, v)) if n != self.seen => {
                self.seen = n;
                Some(v)
            }
            _ => None,
        }
    }
}

/// Counters of a source: what arrived, and what was malformed and ignored.
#[derive(Debug, Clone, Default)]
pub struct SourceCounts {
    accepted: Arc<AtomicU64>,
    malformed: Arc<AtomicU64>,
}

impl SourceCounts {
    /// Counts an accepted input.
    pub fn accept(&self) {
        self.accepted.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts a malformed input (ignored).
    pub fn reject(&self) {
        self.malformed.fetch_add(1, Ordering::Relaxed);
    }

    /// Inputs accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted.load(Ordering::Relaxed)
    }

    /// Malformed inputs so far.
    pub fn malformed(&self) -> u64 {
        self.malformed.load(Ordering::Relaxed)
    }
}

/// A stream of 6 joint targets (degrees) for `collect`.
pub trait TargetSource: Send {
    /// The target for control step `step` (the newest one received; the
    /// last one while the source is silent; `None` before any).
    fn target(&mut self, step: u64) -> Option<[f32; NUM_JOINTS]>;
    /// What came in and what was ignored.
    fn counts(&self) -> SourceCounts;
}

/// A stream of override modes.
pub trait ModeSource: Send {
    /// A mode newly asked for since the last poll, if any.
    fn poll(&mut self) -> Option<ControlMode>;
    /// What came in and what was ignored.
    fn counts(&self) -> SourceCounts;
}

/// What the loop knows when it asks a [`StepHook`] for the step's target.
#[derive(Debug, Clone, Copy)]
pub struct TickView<'a> {
    /// Control step.
    pub step: u64,
    /// The policy's target for the step (the temporal ensemble's).
    pub policy: [f32; NUM_JOINTS],
    /// The previous command.
    pub previous: [f32; NUM_JOINTS],
    /// The newest proprio sample (joint degrees, calibrated forces).
    pub state: Option<&'a [f32; PROPRIO_WIDTH]>,
}

/// A step after its command, for a [`StepHook`] to record.
#[derive(Debug, Clone, Copy)]
pub struct StepDone<'a> {
    /// Control step.
    pub step: u64,
    /// The frame the step's target was decided on.
    pub frame: Option<&'a Arc<Vec<u8>>>,
    /// The proprio sample the step's target was decided on.
    pub state: Option<&'a [f32; PROPRIO_WIDTH]>,
    /// The command after the safety clamps.
    pub command: [f32; NUM_JOINTS],
    /// Whether it was sent (false while the link is lost).
    pub sent: bool,
}

/// The control loop's hook for targets that do not come from the policy
/// (installed with `ControlLoop::with_step_hook`).
pub trait StepHook {
    /// The step's target, before the safety clamps.
    fn target(&mut self, tick: &TickView<'_>) -> [f32; NUM_JOINTS];
    /// The mode now, for the status line and the per-step record.
    fn mode(&self) -> ControlMode;
    /// The step after its command.
    fn done(&mut self, step: &StepDone<'_>);
}

/// Where [`Steering`] sends each finished step (the dataset in `collect`).
pub trait StepSink {
    /// Takes a step without waiting.
    fn offer(&mut self, step: &StepDone<'_>, mode: ControlMode);
}

/// The [`StepHook`] of `run`, `demo` and `collect`: the target source (the
/// teleoperator, or the policy when there is none), overridden by the
/// wearer's mode, each step passed on to a sink.
pub struct Steering<'a> {
    /// The teleoperation source (None: the policy).
    pub teleop: Option<&'a mut dyn TargetSource>,
    /// The override source.
    pub overrides: Option<&'a mut dyn ModeSource>,
    /// Where steps go.
    pub sink: Option<&'a mut dyn StepSink>,
    mode: ControlMode,
    hold_at: Option<[f32; NUM_JOINTS]>,
    last_teleop: Option<[f32; NUM_JOINTS]>,
}

impl<'a> Steering<'a> {
    /// A hook from these parts, starting in [`ControlMode::Auto`].
    pub fn new(
        teleop: Option<&'a mut dyn TargetSource>,
        overrides: Option<&'a mut dyn ModeSource>,
        sink: Option<&'a mut dyn StepSink>,
    ) -> Self {
        Steering {
            teleop,
            overrides,
            sink,
            mode: ControlMode::Auto,
            hold_at: None,
            last_teleop: None,
        }
    }
}

impl StepHook for Steering<'_> {
    fn target(&mut self, tick: &TickView<'_>) -> [f32; NUM_JOINTS] {
        if let Some(m) = self.overrides.as_mut().and_then(|o| o.poll())
            && m != self.mode
        {
            tracing::info!("override: {} -> {m}", self.mode);
            self.mode = m;
            self.hold_at = (m == ControlMode::Hold).then_some(tick.previous);
        }
        // The teleoperator's stream is read every step, so that `auto`
        // resumes from its newest target.
        let teleop = self.teleop.as_mut().and_then(|t| t.target(tick.step));
        if teleop.is_some() {
            self.last_teleop = teleop;
        }
        let source = match &self.teleop {
            Some(_) => self.last_teleop.unwrap_or(tick.previous),
            None => tick.policy,
        };
        match self.mode {
            ControlMode::Auto => source,
            ControlMode::Open => OPEN_POSITION_DEG,
            ControlMode::Hold => self.hold_at.unwrap_or(tick.previous),
            ControlMode::Close => close_grip(tick.state, &tick.previous),
        }
    }

    fn mode(&self) -> ControlMode {
        self.mode
    }

    fn done(&mut self, step: &StepDone<'_>) {
        let mode = self.mode;
        if let Some(s) = self.sink.as_mut() {
            s.offer(step, mode);
        }
    }
}

/// The `close` grip given the newest proprio sample: each joint goes to
/// [`CLOSE_GRIP_DEG`], except a finger already pressing with
/// [`CLOSE_FORCE_LIMIT`] or more, which keeps its measured position (the
/// previous command when no sample is there).
pub fn close_grip(
    state: Option<&[f32; PROPRIO_WIDTH]>,
    previous: &[f32; NUM_JOINTS],
) -> [f32; NUM_JOINTS] {
    let mut t = CLOSE_GRIP_DEG;
    for (j, v) in t.iter_mut().enumerate() {
        let (lo, hi) = JOINT_RANGES_DEG[j];
        *v = v.clamp(lo, hi);
        if let Some(s) = state
            && finger_force(s, j).is_some_and(|f| f >= CLOSE_FORCE_LIMIT)
        {
            let measured = s[j];
            *v = if measured.is_finite() {
                measured.min(*v)
            } else {
                previous[j]
            };
        }
    }
    t
}

/// A `--teleop` source: `udp:HOST:PORT`, `keys` or `scripted`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TeleopSpec {
    /// Datagrams of 6 little-endian f32 targets on this address.
    Udp(String),
    /// The terminal keyboard.
    Keys,
    /// The scripted demonstrator on the simulated scene.
    Scripted,
}

impl std::str::FromStr for TeleopSpec {
    type Err = TeleopError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "keys" => Ok(TeleopSpec::Keys),
            "scripted" => Ok(TeleopSpec::Scripted),
            _ => match s.strip_prefix("udp:") {
                Some(addr) if udp::valid_addr(addr) => Ok(TeleopSpec::Udp(addr.into())),
                _ => Err(TeleopError::Spec {
                    what: "--teleop",
                    given: s.into(),
                    expected: "udp:HOST:PORT, keys or scripted",
                }),
            },
        }
    }
}

/// An `--override` source: `keys` or `udp:HOST:PORT`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OverrideSpec {
    /// Datagrams naming the mode on this address.
    Udp(String),
    /// The terminal keyboard (o, c, h, a).
    Keys,
}

impl std::str::FromStr for OverrideSpec {
    type Err = TeleopError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "keys" => Ok(OverrideSpec::Keys),
            _ => match s.strip_prefix("udp:") {
                Some(addr) if udp::valid_addr(addr) => Ok(OverrideSpec::Udp(addr.into())),
                _ => Err(TeleopError::Spec {
                    what: "--override",
                    given: s.into(),
                    expected: "keys or udp:HOST:PORT",
                }),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Fixed(Option<[f32; 6]>);
    impl TargetSource for Fixed {
        fn target(&mut self, _step: u64) -> Option<[f32; 6]> {
            self.0.take()
        }
        fn counts(&self) -> SourceCounts {
            SourceCounts::default()
        }
    }
    struct Modes(Vec<ControlMode>);
    impl ModeSource for Modes {
        fn poll(&mut self) -> Option<ControlMode> {
            self.0.pop()
        }
        fn counts(&self) -> SourceCounts {
            SourceCounts::default()
        }
    }

    fn tick(step: u64, state: Option<&[f32; PROPRIO_WIDTH]>) -> TickView<'_> {
        TickView {
            step,
            policy: [10.0; 6],
            previous: [20.0, 20.0, 20.0, 20.0, 20.0, -20.0],
            state,
        }
    }

    #[test]
    fn latest_keeps_the_newest_and_reports_it_once() {
        let cell = Latest::new();
        let mut reader = cell.clone();
        assert_eq!(reader.poll(), None);
        cell.set(1);
        cell.set(2);
        assert_eq!(reader.poll(), Some(2));
        assert_eq!(reader.poll(), None);
        cell.set(2);
        assert_eq!(reader.poll(), Some(2), "a repeated value is new");
    }

    #[test]
    fn modes_override_the_source_and_auto_returns_to_it() {
        let mut modes = Modes(vec![]);
        let mut src = Fixed(Some([30.0, 30.0, 30.0, 30.0, 30.0, -30.0]));
        let mut s = Steering::new(Some(&mut src), Some(&mut modes), None);
        assert_eq!(s.target(&tick(0, None))[0], 30.0);
        assert_eq!(
            s.target(&tick(1, None))[0],
            30.0,
            "a silent source keeps its last"
        );
        let mut modes = Modes(vec![
            ControlMode::Auto,
            ControlMode::Hold,
            ControlMode::Close,
            ControlMode::Open,
        ]);
        let mut s = Steering::new(None, Some(&mut modes), None);
        assert_eq!(s.target(&tick(0, None)), OPEN_POSITION_DEG);
        assert_eq!(s.mode(), ControlMode::Open);
        assert_eq!(s.target(&tick(1, None)), CLOSE_GRIP_DEG);
        assert_eq!(
            s.target(&tick(2, None)),
            [20.0, 20.0, 20.0, 20.0, 20.0, -20.0]
        );
        assert_eq!(
            s.target(&tick(3, None)),
            [10.0; 6],
            "auto: the policy at once"
        );
    }

    #[test]
    fn close_stops_fingers_at_the_force_limit() {
        let mut state = [0f32; PROPRIO_WIDTH];
        state[0] = 42.0;
        for v in &mut state[6..12] {
            *v = CLOSE_FORCE_LIMIT / 6.0 + 1.0;
        }
        let t = close_grip(Some(&state), &[0.0; 6]);
        assert_eq!(t[0], 42.0, "index pressing: kept where it is");
        assert_eq!(t[1..], CLOSE_GRIP_DEG[1..]);
    }

    #[test]
    fn specs_parse() {
        assert_eq!("keys".parse::<TeleopSpec>().unwrap(), TeleopSpec::Keys);
        assert_eq!(
            "udp:127.0.0.1:9000".parse::<TeleopSpec>().unwrap(),
            TeleopSpec::Udp("127.0.0.1:9000".into())
        );
        for bad in ["udp:", "udp:host", "udp:1.2.3.4:99999", "tcp:1:2", ""] {
            assert!(bad.parse::<TeleopSpec>().is_err(), "{bad}");
            assert!(bad.parse::<OverrideSpec>().is_err(), "{bad}");
        }
        assert!("scripted".parse::<OverrideSpec>().is_err());
        assert_eq!(ControlMode::parse(" CLOSE\n"), Some(ControlMode::Close));
        assert_eq!(ControlMode::parse("grab"), None);
    }
}
