//! The closed control loop: camera frame + proprioception → policy →
//! temporal ensemble → safety → position command to the hand, at a fixed
//! rate.
//!
//! # Scheduling
//!
//! Step `t` starts at `start + t / hz`. The loop takes the step's frame and
//! the proprio window, hands them to the inference thread, and waits for
//! that inference at most until the step's *deadline*
//! ([`ControlConfig::deadline_fraction`] of the period, and never later
//! than [`MAX_COMMAND_GAP_PERIODS`] periods after the previous command, so
//! a step that waits after one that did not keeps the gap at the hand
//! within 1.35 periods, 45 ms at 30 Hz). A chunk that is in
//! by then joins the ensemble before the command; otherwise the step is a
//! *deadline miss* and the command comes from the entries that earlier
//! chunks hold for this step (the late chunk joins when it arrives); a
//! step that no chunk predicts at all (a policy slower than its own
//! horizon) holds the newest chunk's final target. The
//! command is then clamped and rate-limited ([`SafetyLimits`]), sent, and
//! the reply read (bounded by [`ControlConfig::reply_timeout`]). So a slow
//! policy lowers the policy rate, never the command rate or the hand's
//! 300 ms keep-alive.
//!
//! # Link loss
//!
//! When the link is not [`LinkState::Up`] (no valid reply within its
//! lost-link window, or an I/O error) the loop stops commanding, reports
//! it, and every [`ControlConfig::retry_interval`] reconnects (after an I/O
//! error) and probes with a read-only frame; it resumes, rate-limited from
//! the measured position, on the first valid reply.
//!
//! # Start and end
//!
//! Before the loop the hand is commanded open and the force sensors are
//! zeroed ([`ForceCalibration`]); a hand whose replies carry no touch data
//! is refused there ([`ControlError::NoTouchData`]). On the end of the run,
//! a stop request (a [`StopFlag`], set by the CLI on SIGINT, SIGTERM,
//! SIGHUP or SIGQUIT) or a fatal error the hand is commanded open, then the
//! loop returns. An [`guard::OpenGuard`] held for the whole run also opens
//! it when the run unwinds from a panic, and [`guard::open_all_hands`]
//! reaches it from a panic hook or a signal watchdog.
//!
//! # Failures that do not stop control
//!
//! - A failed inference (an engine error, a non-finite or misshapen chunk)
//!   is a failed step: nothing from it is sent, it is counted
//!   ([`RunCounts::inference_failures`]); only
//!   [`ControlConfig::max_inference_failures_in_a_row`] failures in a row
//!   end the run.
//! - A frame that fails to load or decode is skipped and counted; frames
//!   come from their own thread ([`ControlConfig::frame_queue`]).
//! - A reply without touch data once running is counted and not used as
//!   proprioception.
//! - A recording write error stops the recording (logged once, counted).

mod frames;
pub mod guard;
mod inference;
mod phases;
pub mod priority;
pub mod proprio;
pub mod record;
pub mod safety;
mod summary;
pub mod suspend;
pub mod watchdog;

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use autograsp_engine::{EngineError, Policy};
use thiserror::Error;
use tracing::{debug, info, warn};

use crate::ensemble::EnsembleError;
use crate::protocol::{Command, NUM_JOINTS, NUM_TOUCH, OPEN_POSITION_DEG, Reply, ReplyVariant};
use crate::scene::{FrameSource, SceneError};
use crate::transport::{HandLink, LinkError, LinkState};

pub use proprio::{ForceCalibration, PROPRIO_WIDTH, ProprioHistory};
pub use record::{
    FsStorage, RecordCounts, RecordError, RecordStorage, Recorder, RecordingMeta, StepRecord,
};
pub use safety::{Limited, SafetyLimits};
pub use summary::{RunCounts, RunSummary};
pub use watchdog::{Watchdog, WatchdogConfig, WatchdogError};

/// `error: cause: cause` on one line (the workspace's one joiner).
pub use autograsp_loaders::error_chain;

/// Sleeps until `deadline` in slices of at most 10 ms, returning early
/// once `stop` is set: a stop request acts within 10 ms at any rate.
pub(crate) fn sleep_until(deadline: Instant, stop: &StopFlag) {
    loop {
        if stop.is_stopped() || suspend::requested() {
            return;
        }
        let Some(rest) = deadline.checked_duration_since(Instant::now()) else {
            return;
        };
        if rest.is_zero() {
            return;
        }
        std::thread::sleep(rest.min(SLEEP_SLICE));
    }
}

/// Longest single sleep of the loop and the calibration.
const SLEEP_SLICE: Duration = Duration::from_millis(10);

/// Lowest command rate: its period (200 ms) stays inside the link's 250 ms
/// lost-link window and the hand's 300 ms API timeout.
pub const MIN_HZ: f64 = 5.0;
/// Highest command rate.
pub const MAX_HZ: f64 = 200.0;
/// Default command rate (`run`, `demo` and [`ControlConfig::default`]).
pub const DEFAULT_HZ: f64 = 30.0;
/// Default temporal ensemble decay `m`.
pub const DEFAULT_ENSEMBLE_M: f32 = 0.01;
/// Default `SCHED_FIFO` priority of the command tick (`--rt-priority`; 0
/// keeps the normal policy). The watchdog process runs one above it.
pub const DEFAULT_RT_PRIORITY: i32 = 40;
/// Default nice level of the inference thread and the CPU path's workers
/// (`--inference-nice`): above normal, so the policy keeps acting beside
/// other work at normal priority; 0 leaves them as they are.
pub const DEFAULT_INFERENCE_NICE: i32 = -5;
/// Longest run duration that can be asked for (30 days); without a
/// duration a run goes on until stopped.
pub const MAX_RUN_SECONDS: f64 = 30.0 * 24.0 * 3600.0;

/// A run duration from seconds: finite, positive and at most
/// [`MAX_RUN_SECONDS`] (`name` names the setting in the error).
pub fn run_duration(name: &'static str, seconds: f64) -> Result<Duration, ControlError> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= MAX_RUN_SECONDS) {
        return Err(ControlError::setting(
            name,
            seconds,
            format!("a number of seconds in (0, {MAX_RUN_SECONDS}]"),
        ));
    }
    Ok(Duration::from_secs_f64(seconds))
}

/// A shared flag that asks a running loop to stop (e.g. from Ctrl-C).
#[derive(Debug, Clone, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the loop to stop.
    pub fn stop(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked.
    pub fn is_stopped(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The flag itself, kept alive for the rest of the process: a signal
    /// handler may store into it (an atomic store is async-signal-safe).
    pub fn leak_for_signals(&self) -> &'static AtomicBool {
        let kept: &'static Arc<AtomicBool> = Box::leak(Box::new(Arc::clone(&self.0)));
        kept
    }
}

/// Settings of the control loop.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlConfig {
    /// Command rate in Hz.
    pub hz: f64,
    /// Temporal ensemble decay `m`.
    pub ensemble_m: f32,
    /// Stop after this long (None: until stopped or frames run out).
    pub duration: Option<Duration>,
    /// Stop after this many steps.
    pub max_steps: Option<u64>,
    /// Fraction of the period the loop waits for the step's inference
    /// before commanding without it.
    pub deadline_fraction: f64,
    /// Longest wait for the reply to a command.
    pub reply_timeout: Duration,
    /// Reply variant requested (V1/V2 carry the touch data the policy needs).
    pub reply_variant: ReplyVariant,
    /// Clamping and rate limiting.
    pub safety: SafetyLimits,
    /// Replies averaged for the force calibration.
    pub calibration_samples: usize,
    /// Joint angle below which the hand counts as open for calibration.
    pub open_tolerance_deg: f32,
    /// Longest time spent opening and calibrating before giving up.
    pub calibration_timeout: Duration,
    /// Interval between reconnect/probe attempts while the link is lost.
    pub retry_interval: Duration,
    /// Interval between status lines.
    pub status_interval: Duration,
    /// Open commands sent at the end of the run.
    pub open_frames: usize,
    /// Recording directory (`--record`), created by the loop.
    pub record_dir: Option<PathBuf>,
    /// SHA-256 (hex) of the checkpoint file, written to `meta.json`.
    pub checkpoint_sha256: Option<String>,
    /// Failed inferences in a row that end the run (a policy that keeps
    /// failing leaves the hand holding its last command).
    pub max_inference_failures_in_a_row: u32,
    /// Frames the frame thread may read ahead.
    pub frame_queue: usize,
    /// Steps the recording thread may fall behind before steps are dropped.
    pub record_queue: usize,
    /// Longest wait for the first frame before the loop starts ticking; the
    /// wait also ends when the next command is due after the calibration's
    /// last one (the loop then starts, and holds until a frame comes).
    pub first_frame_timeout: Duration,
    /// `SCHED_FIFO` priority of the command tick, 1 to 99; 0 keeps the
    /// thread's normal policy. Where the host refuses it the loop warns
    /// once and runs at normal priority.
    pub rt_priority: i32,
    /// Nice level of the inference thread, -20 to 19 (0: unchanged). A
    /// refused level is one warning.
    pub inference_nice: i32,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            hz: DEFAULT_HZ,
            ensemble_m: DEFAULT_ENSEMBLE_M,
            duration: None,
            max_steps: None,
            deadline_fraction: 0.6,
            reply_timeout: Duration::from_millis(8),
            reply_variant: ReplyVariant::V1,
            safety: SafetyLimits::default(),
            calibration_samples: 10,
            open_tolerance_deg: 3.0,
            calibration_timeout: Duration::from_secs(3),
            retry_interval: Duration::from_millis(200),
            status_interval: Duration::from_secs(1),
            open_frames: 3,
            record_dir: None,
            checkpoint_sha256: None,
            max_inference_failures_in_a_row: 30,
            frame_queue: 2,
            record_queue: 64,
            first_frame_timeout: Duration::from_secs(5),
            rt_priority: DEFAULT_RT_PRIORITY,
            inference_nice: DEFAULT_INFERENCE_NICE,
        }
    }
}

fn check(
    ok: bool,
    name: &'static str,
    value: impl fmt::Debug,
    expected: &str,
) -> Result<(), ControlError> {
    if ok {
        Ok(())
    } else {
        Err(ControlError::setting(name, format!("{value:?}"), expected))
    }
}

fn within(d: Duration, lo: Duration, hi: Duration) -> bool {
    d >= lo && d <= hi
}

impl ControlConfig {
    /// Checks every setting; the error names the setting, its value and
    /// what is accepted.
    pub fn validate(&self) -> Result<(), ControlError> {
        let ms = Duration::from_millis;
        check(
            self.hz.is_finite() && (MIN_HZ..=MAX_HZ).contains(&self.hz),
            "hz",
            self.hz,
            &format!(
                "{MIN_HZ} to {MAX_HZ} Hz (the hand's 300 ms keep-alive needs at least {MIN_HZ} Hz)"
            ),
        )?;
        check(
            self.ensemble_m.is_finite() && self.ensemble_m >= 0.0,
            "ensemble_m",
            self.ensemble_m,
            "a finite number ≥ 0",
        )?;
        if let Some(d) = self.duration {
            check(
                d > Duration::ZERO && d.as_secs_f64() <= MAX_RUN_SECONDS,
                "duration",
                d,
                &format!("more than 0 and at most {MAX_RUN_SECONDS} s"),
            )?;
        }
        check(
            self.max_steps != Some(0),
            "max_steps",
            self.max_steps,
            "at least 1",
        )?;
        check(
            (0.0..=0.95).contains(&self.deadline_fraction),
            "deadline_fraction",
            self.deadline_fraction,
            "0 to 0.95",
        )?;
        check(
            within(self.reply_timeout, ms(1), ms(100)),
            "reply_timeout",
            self.reply_timeout,
            "1 to 100 ms",
        )?;
        check(
            self.reply_variant.has_touch(),
            "reply_variant",
            self.reply_variant,
            "V1 or V2 (replies with touch data)",
        )?;
        self.validate_safety()?;
        self.validate_timing()?;
        check(
            (1..=100).contains(&self.open_frames),
            "open_frames",
            self.open_frames,
            "1 to 100",
        )?;
        check(
            self.max_inference_failures_in_a_row >= 1,
            "max_inference_failures_in_a_row",
            self.max_inference_failures_in_a_row,
            "at least 1",
        )?;
        check(
            (1..=64).contains(&self.frame_queue),
            "frame_queue",
            self.frame_queue,
            "1 to 64 frames",
        )?;
        check(
            (1..=4096).contains(&self.record_queue),
            "record_queue",
            self.record_queue,
            "1 to 4096 steps",
        )?;
        check(
            (0..=98).contains(&self.rt_priority),
            "rt_priority",
            self.rt_priority,
            "0 (off) to 98 (the watchdog runs one above)",
        )?;
        check(
            (-20..=19).contains(&self.inference_nice),
            "inference_nice",
            self.inference_nice,
            "-20 to 19",
        )
    }

    fn validate_safety(&self) -> Result<(), ControlError> {
        let s = &self.safety;
        check(
            s.max_rate_deg_s.is_finite() && s.max_rate_deg_s > 0.0,
            "safety.max_rate_deg_s",
            s.max_rate_deg_s,
            "a finite rate > 0",
        )?;
        check(
            s.ranges_deg
                .iter()
                .all(|(lo, hi)| lo.is_finite() && hi.is_finite() && lo <= hi),
            "safety.ranges_deg",
            s.ranges_deg,
            "finite (low, high) pairs with low ≤ high",
        )?;
        check(
            (1..=1000).contains(&self.calibration_samples),
            "calibration_samples",
            self.calibration_samples,
            "1 to 1000",
        )?;
        check(
            self.open_tolerance_deg.is_finite() && self.open_tolerance_deg >= 0.0,
            "open_tolerance_deg",
            self.open_tolerance_deg,
            "a finite angle ≥ 0",
        )
    }

    fn validate_timing(&self) -> Result<(), ControlError> {
        let ms = Duration::from_millis;
        let s = Duration::from_secs;
        check(
            within(self.calibration_timeout, ms(100), s(60)),
            "calibration_timeout",
            self.calibration_timeout,
            "100 ms to 60 s",
        )?;
        check(
            within(self.retry_interval, ms(10), s(10)),
            "retry_interval",
            self.retry_interval,
            "10 ms to 10 s",
        )?;
        check(
            within(self.status_interval, ms(10), s(3600)),
            "status_interval",
            self.status_interval,
            "10 ms to 1 h",
        )?;
        check(
            within(self.first_frame_timeout, Duration::ZERO, s(60)),
            "first_frame_timeout",
            self.first_frame_timeout,
            "at most 60 s",
        )
    }
}

/// Errors of the control loop.
#[derive(Debug, Error)]
pub enum ControlError {
    /// The settings are unusable.
    #[error("invalid control settings: {0}")]
    Config(String),
    /// One setting is out of its range.
    #[error("invalid control setting {name} = {value}: expected {expected}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: String,
        /// What is accepted.
        expected: String,
    },
    /// The hand answers without touch data, which the policy needs.
    #[error(
        "the hand on {link} answers with {variant:?} replies, which carry no touch data; the policy needs V1 or V2 replies"
    )]
    NoTouchData {
        /// The link's name.
        link: String,
        /// The variant the hand answered with.
        variant: ReplyVariant,
    },
    /// Too many inferences in a row failed.
    #[error("{count} inferences in a row failed; the last one")]
    InferenceFailures {
        /// Failures in a row.
        count: u32,
        /// The last failure.
        #[source]
        last: Box<ControlError>,
    },
    /// A chunk held a NaN or an infinity.
    #[error("the policy returned a non-finite action in the chunk of step {step}")]
    NonFiniteAction {
        /// Step of the observation.
        step: u64,
    },
    /// The model's sizes do not fit this hand or frame source.
    #[error("model does not fit: {0}")]
    ModelMismatch(String),
    /// No valid reply came from the hand during calibration.
    #[error("no reply from the hand on {link} within {waited:?}")]
    NoHand {
        /// The link's name.
        link: String,
        /// How long the loop waited.
        waited: Duration,
    },
    /// A link error that could not be recovered.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The policy failed.
    #[error("inference failed")]
    Inference(#[from] EngineError),
    /// The inference thread stopped or could not start.
    #[error("inference thread: {0}")]
    InferenceThread(String),
    /// The policy returned a chunk of the wrong shape.
    #[error(transparent)]
    Ensemble(#[from] EnsembleError),
    /// A frame could not be produced.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// A frame of the wrong size.
    #[error("frame {step} has {got} bytes, expected {expected} (model size × 3)")]
    FrameSize {
        /// Step.
        step: u64,
        /// Expected byte count.
        expected: usize,
        /// Actual byte count.
        got: usize,
    },
    /// Recording failed.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// The watchdog process acted: the controller was judged frozen (or
    /// the watchdog died); it commanded the hand open.
    #[error(transparent)]
    Watchdog(#[from] WatchdogError),
    /// A stop request came before the loop started (during the
    /// calibration); the hand was commanded open.
    #[error("stopped before the control loop started")]
    Stopped,
    /// A fatal error ended a run that had started; the hand was commanded
    /// open and `summary` tells what happened until then.
    #[error("control loop aborted after {} steps", summary.counts.steps)]
    Aborted {
        /// The error.
        #[source]
        error: Box<ControlError>,
        /// The run until the error.
        summary: Box<RunSummary>,
    },
}

impl ControlError {
    /// A [`ControlError::Setting`].
    pub fn setting(
        name: &'static str,
        value: impl fmt::Display,
        expected: impl Into<String>,
    ) -> Self {
        ControlError::Setting {
            name,
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The configured duration elapsed.
    Duration,
    /// The configured step count was reached.
    MaxSteps,
    /// The frame source ran out.
    FramesExhausted,
    /// A [`StopFlag`] was set (Ctrl-C).
    Interrupted,
    /// A fatal error (see [`ControlError::Aborted`]).
    Fatal,
}

impl fmt::Display for StopReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            StopReason::Duration => "duration reached",
            StopReason::MaxSteps => "step limit reached",
            StopReason::FramesExhausted => "frames exhausted",
            StopReason::Interrupted => "interrupted",
            StopReason::Fatal => "fatal error",
        })
    }
}

/// The once-a-second status of a running loop.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusLine {
    /// Time since the loop started.
    pub elapsed: Duration,
    /// Steps so far.
    pub steps: u64,
    /// Commands sent in the last interval, per second.
    pub command_rate_hz: f64,
    /// Inferences finished so far.
    pub inferences: u64,
    /// Median inference time over the last interval, ms (NaN if none).
    pub infer_p50_ms: f64,
    /// 99th percentile inference time over the last interval, ms.
    pub infer_p99_ms: f64,
    /// Deadline misses so far.
    pub deadline_misses: u64,
    /// Link state now.
    pub link: LinkState,
    /// Whether a dead-man watchdog process watches this run.
    pub watchdog_armed: bool,
    /// Median age of the observation behind the commands of the last
    /// interval (frame capture → command sent), ms (NaN if none).
    pub obs_age_p50_ms: f64,
    /// Set while the policy is slower than its horizon: the newest chunk
    /// arrived with every entry in the past. Holds the chunk's latency.
    pub behind_horizon: Option<HorizonMiss>,
    /// The override mode, when a step hook (`--override`, `collect`) steers.
    pub mode: Option<crate::teleop::ControlMode>,
}

/// A chunk that arrived after its last entry's step: the policy is slower
/// than its horizon, so the ensemble is empty and the hand holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HorizonMiss {
    /// The chunk's inference time, ms.
    pub infer_ms: f64,
    /// Steps between its observation and its arrival.
    pub late_steps: u64,
    /// The horizon k, steps.
    pub chunk: usize,
    /// The command rate, Hz.
    pub hz: f64,
}

impl fmt::Display for HorizonMiss {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "inference {:.0} ms (chunks {} steps late) > the {}-step horizon at {} Hz: the hand holds",
            self.infer_ms, self.late_steps, self.chunk, self.hz
        )
    }
}

impl fmt::Display for StatusLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "t={:.1}s steps={} cmd={:.1}Hz infer={} p50={:.1}ms p99={:.1}ms misses={} age={:.0}ms link={} watchdog={}",
            self.elapsed.as_secs_f64(),
            self.steps,
            self.command_rate_hz,
            self.inferences,
            self.infer_p50_ms,
            self.infer_p99_ms,
            self.deadline_misses,
            self.obs_age_p50_ms,
            self.link,
            if self.watchdog_armed { "armed" } else { "off" }
        )?;
        if let Some(m) = self.mode {
            write!(f, " mode={m}")?;
        }
        if let Some(h) = &self.behind_horizon {
            write!(f, " BEHIND HORIZON: {h}")?;
        }
        Ok(())
    }
}

type StatusCallback<'a> = Box<dyn FnMut(&StatusLine) + 'a>;

/// What the calibration hands to the loop: the sensors' zero, the last
/// reply (it carries touch data: the history's first sample) and when the
/// last open command went out, so that the loop's first command keeps the
/// period from it.
struct Calibrated {
    calibration: ForceCalibration,
    last_reply: Reply,
    last_sent: Option<Instant>,
}

/// The longest gap, in periods, that waiting for a chunk may open between
/// two commands (the deadline of a step is capped at the previous command
/// plus this; the calibration's last open command counts as the previous
/// command of step 0).
pub const MAX_COMMAND_GAP_PERIODS: f64 = 1.35;
// More than a period, else every step after an on-time one is cut short.
const _: () = assert!(MAX_COMMAND_GAP_PERIODS > 1.0);

/// A configured control loop; [`ControlLoop::run`] runs it.
pub struct ControlLoop<'a> {
    config: ControlConfig,
    policy: Option<Box<dyn Policy>>,
    link: &'a mut dyn HandLink,
    frames: Option<Box<dyn FrameSource>>,
    frame_size: (usize, usize),
    stop: StopFlag,
    on_status: Option<StatusCallback<'a>>,
    record_storage: Option<Box<dyn RecordStorage>>,
    watchdog: Option<Arc<Watchdog>>,
    step_hook: Option<&'a mut dyn crate::teleop::StepHook>,
}

impl<'a> ControlLoop<'a> {
    /// A loop driving `link` with `policy`, frames from `frames` (read on
    /// a thread of their own).
    pub fn new(
        config: ControlConfig,
        policy: Box<dyn Policy>,
        link: &'a mut dyn HandLink,
        frames: Box<dyn FrameSource>,
    ) -> Self {
        let frame_size = frames.size();
        ControlLoop {
            config,
            policy: Some(policy),
            link,
            frames: Some(frames),
            frame_size,
            stop: StopFlag::new(),
            on_status: None,
            record_storage: None,
            watchdog: None,
            step_hook: None,
        }
    }

    /// Steers every step through `hook`: it may replace the ensemble's
    /// target (teleoperation, the `--override` modes) before the safety
    /// clamps, and sees each step after its command (the dataset).
    pub fn with_step_hook(mut self, hook: &'a mut dyn crate::teleop::StepHook) -> Self {
        self.step_hook = Some(hook);
        self
    }

    /// Lets `watchdog` (a process started with [`Watchdog::spawn`], early)
    /// watch this run: the loop attaches the hand's port to it and arms it
    /// before it first commands the hand, beats it every tick, pauses it
    /// after the run's final open command, and stops with
    /// [`ControlError::Watchdog`] if it ever acted.
    pub fn with_watchdog(mut self, watchdog: Arc<Watchdog>) -> Self {
        self.watchdog = Some(watchdog);
        self
    }

    /// Uses `stop` to end the run early (set it from a signal handler).
    pub fn with_stop_flag(mut self, stop: StopFlag) -> Self {
        self.stop = stop;
        self
    }

    /// Calls `f` with every status line (they are also logged at info).
    pub fn on_status(mut self, f: impl FnMut(&StatusLine) + 'a) -> Self {
        self.on_status = Some(Box::new(f));
        self
    }

    /// Creates the recording's files through `storage` instead of the file
    /// system directly (tests inject a full disk this way).
    pub fn with_record_storage(mut self, storage: Box<dyn RecordStorage>) -> Self {
        self.record_storage = Some(storage);
        self
    }

    fn validate_model(&self) -> Result<(), ControlError> {
        let Some(policy) = self.policy.as_ref() else {
            return Err(ControlError::Config("the loop has already run".into()));
        };
        let m = policy.config();
        if m.joints != NUM_JOINTS || m.forces != NUM_TOUCH {
            return Err(ControlError::ModelMismatch(format!(
                "model has {} joints and {} forces, the Ability Hand {} and {}",
                m.joints, m.forces, NUM_JOINTS, NUM_TOUCH
            )));
        }
        let (w, h) = self.frame_size;
        if (w, h) != (m.image_width, m.image_height) {
            return Err(ControlError::ModelMismatch(format!(
                "frames are {w}×{h}, the model takes {}×{}",
                m.image_width, m.image_height
            )));
        }
        if m.history == 0 || m.chunk == 0 {
            return Err(ControlError::ModelMismatch(
                "model has an empty history or chunk".into(),
            ));
        }
        Ok(())
    }

    /// Opens the hand and zeroes the force sensors; returns the
    /// calibration, the last reply (which carries touch data) and when the
    /// last open command was sent. Waits in
    /// slices of at most 10 ms, so a stop request acts at once.
    fn calibrate(&mut self) -> Result<Calibrated, ControlError> {
        let c = self.config.clone();
        let period = Duration::from_secs_f64(1.0 / c.hz);
        let open = Command::position_deg(&OPEN_POSITION_DEG, c.reply_variant);
        let t0 = Instant::now();
        let mut open_replies: Vec<Reply> = Vec::new();
        let mut last: Option<Reply> = None;
        let mut next_retry = t0;
        let mut last_sent = None;
        while t0.elapsed() < c.calibration_timeout && open_replies.len() < c.calibration_samples {
            if self.stop.is_stopped() {
                return Err(ControlError::Stopped);
            }
            if suspend::requested() {
                // The hand is being opened here anyway: just wait.
                self.wait_suspended();
            }
            self.beat()?;
            let tick = Instant::now();
            if self.link.state(tick) == LinkState::Disconnected {
                if tick >= next_retry {
                    next_retry = tick + c.retry_interval;
                    if let Err(e) = self.reconnect_link() {
                        debug!("calibration: reconnect failed: {}", error_chain(&e));
                    }
                }
            } else {
                match self.link.send(&open) {
                    Ok(()) => last_sent = Some(Instant::now()),
                    Err(e) => warn!("calibration: send failed: {}", error_chain(&e)),
                }
            }
            let wait = c.reply_timeout.max(period / 2).min(SLEEP_SLICE * 5);
            if let Ok(Some(r)) = self.link.recv(wait) {
                if !r.variant().has_touch() {
                    return Err(ControlError::NoTouchData {
                        link: self.link.name(),
                        variant: r.variant(),
                    });
                }
                let is_open = r
                    .positions_deg()
                    .iter()
                    .all(|p| p.abs() <= c.open_tolerance_deg);
                if is_open {
                    open_replies.push(r);
                }
                last = Some(r);
            }
            sleep_until(tick + period, &self.stop);
        }
        let Some(last) = last else {
            return Err(ControlError::NoHand {
                link: self.link.name(),
                waited: t0.elapsed(),
            });
        };
        if open_replies.len() < c.calibration_samples {
            warn!(
                open_replies = open_replies.len(),
                wanted = c.calibration_samples,
                "hand not confirmed open for the whole force calibration"
            );
        }
        let source: &[Reply] = if open_replies.is_empty() {
            std::slice::from_ref(&last)
        } else {
            &open_replies
        };
        let cal = ForceCalibration::from_replies(source);
        info!(
            samples = cal.samples,
            max_offset = cal.offsets.iter().copied().fold(0.0f32, f32::max),
            "force sensors zeroed"
        );
        Ok(Calibrated {
            calibration: cal,
            last_reply: last,
            last_sent,
        })
    }

    /// Runs until the duration, step limit, end of frames, a stop request
    /// or a fatal error; the hand is commanded open at the end, and by the
    /// run's [`guard::OpenGuard`] on any other way out.
    pub fn run(mut self) -> Result<RunSummary, ControlError> {
        self.config.validate()?;
        self.validate_model()?;
        let (Some(policy), Some(frames)) = (self.policy.take(), self.frames.take()) else {
            return Err(ControlError::Config("the loop has already run".into()));
        };
        let _guard = guard::OpenGuard::arm(self.link.emergency_open());
        // Armed before the hand is first commanded (the calibration opens
        // it), so every way the run can end from here on is covered.
        if let Some(w) = &self.watchdog {
            self.attach_watchdog();
            w.arm()?;
        }
        let thread_err = |e: std::io::Error| ControlError::InferenceThread(e.to_string());
        // Started first, so the first frame is read during the calibration.
        let pump = frames::FramePump::spawn(frames, self.config.frame_queue).map_err(thread_err)?;
        let recorder = match &self.config.record_dir {
            Some(dir) => {
                let storage = self
                    .record_storage
                    .take()
                    .unwrap_or_else(|| Box::new(FsStorage));
                Some(Recorder::create_with(dir, storage)?)
            }
            None => None,
        };
        // The tick's real-time policy from the calibration's first open
        // command to the end's open command: the hand's command stream
        // keeps its period across the start of the loop too. Threads the
        // run starts from here make themselves ordinary again
        // ([`priority::normal_thread`]).
        let rt = priority::RealTime::enter(self.config.rt_priority);
        let calibrated = match self.calibrate() {
            Ok(v) => v,
            Err(e) => {
                self.open_hand();
                self.pause_watchdog();
                return Err(e);
            }
        };
        phases::run_calibrated(self, policy, pump, recorder, calibrated, &rt.description)
    }

    /// Commands the hand open (reconnecting once if needed); returns
    /// whether an open command was sent.
    fn open_hand(&mut self) -> bool {
        let open = Command::position_deg(&OPEN_POSITION_DEG, self.config.reply_variant);
        if self.link.state(Instant::now()) == LinkState::Disconnected
            && let Err(e) = self.reconnect_link()
        {
            warn!(
                "cannot reopen the hand link to open the hand: {}",
                error_chain(&e)
            );
            return false;
        }
        let mut sent = false;
        for _ in 0..self.config.open_frames.max(1) {
            match self.link.send(&open) {
                Ok(()) => sent = true,
                Err(e) => {
                    warn!("open command not sent: {}", error_chain(&e));
                    break;
                }
            }
            let _ = self
                .link
                .recv(self.config.reply_timeout.max(Duration::from_millis(10)));
        }
        if sent {
            info!("hand commanded open");
        }
        sent
    }

    /// Hands the open port to the watchdog (after every (re)connect); a
    /// failure is logged: the in-process guard still covers the run.
    fn attach_watchdog(&self) {
        if let (Some(w), Some((fd, frame))) = (&self.watchdog, self.link.watchdog_line())
            && let Err(e) = w.attach(fd, &frame)
        {
            warn!(
                "the watchdog did not take the hand's port: {}",
                error_chain(&e)
            );
        }
    }

    /// Reconnects the link; the watchdog lets go of the old port first
    /// (it is opened exclusively) and takes the new one.
    fn reconnect_link(&mut self) -> Result<(), LinkError> {
        if let Some(w) = &self.watchdog {
            let _ = w.detach();
        }
        let result = self.link.reconnect();
        if result.is_ok() {
            self.attach_watchdog();
        }
        result
    }

    /// One heartbeat to the watchdog; an error once it has acted.
    fn beat(&self) -> Result<(), ControlError> {
        match &self.watchdog {
            Some(w) => w.beat().map_err(ControlError::from),
            None => Ok(()),
        }
    }

    /// Stops the heartbeat check at the end of a run (the hand was
    /// commanded open); the watchdog still acts if the process dies.
    fn pause_watchdog(&self) {
        if let Some(w) = &self.watchdog {
            let _ = w.pause();
        }
    }

    /// Waits out a job-control stop ([`suspend`]) with the watchdog's
    /// heartbeat check paused; the hand must be open already.
    fn wait_suspended(&mut self) {
        if let Some(w) = &self.watchdog {
            let _ = w.pause();
        }
        suspend::acknowledge();
        while suspend::requested() && !self.stop.is_stopped() {
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(w) = &self.watchdog {
            // An error means it acted meanwhile: the next beat says so.
            let _ = w.resume();
        }
    }

    /// Whether a watchdog watches this run (and has not acted).
    fn watchdog_armed(&self) -> bool {
        self.watchdog
            .as_ref()
            .is_some_and(|w| w.is_armed() && !w.has_fired())
    }
}
