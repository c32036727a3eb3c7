//! The closed control loop: camera frame + proprioception → policy →
//! temporal ensemble → safety → position command to the hand, at a fixed
//! rate.
//!
//! # Scheduling
//!
//! Step `t` starts at `start + t / hz`. The loop takes the step's frame and
//! the proprio window, hands them to the inference thread, and waits for
//! that inference at most until the step's *deadline*
//! ([`ControlConfig::deadline_fraction`] of the period). A chunk that is in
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
//! zeroed ([`ForceCalibration`]). On the end of the run, Ctrl-C (a
//! [`StopFlag`]) or a fatal error the hand is commanded open, then the loop
//! returns.

mod inference;
pub mod proprio;
pub mod record;
pub mod safety;

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use autograsp_engine::{EngineError, Policy};
use thiserror::Error;
use tracing::{debug, error, info, warn};

use crate::ensemble::{EnsembleError, TemporalEnsemble};
use crate::protocol::{Command, NUM_JOINTS, NUM_TOUCH, OPEN_POSITION_DEG, Reply, ReplyVariant};
use crate::scene::{FrameSource, SceneError};
use crate::transport::{HandLink, LinkError, LinkState, LinkStats};

use inference::{Done, InferenceWorker, Job};
pub use proprio::{ForceCalibration, PROPRIO_WIDTH, ProprioHistory};
pub use record::{RecordError, Recorder, RecordingMeta, StepRecord};
pub use safety::{Limited, SafetyLimits};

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
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            hz: 30.0,
            ensemble_m: 0.01,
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
        }
    }
}

/// Errors of the control loop.
#[derive(Debug, Error)]
pub enum ControlError {
    /// The settings are unusable.
    #[error("invalid control settings: {0}")]
    Config(String),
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
    #[error("inference failed: {0}")]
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
    /// A fatal error ended a run that had started; the hand was commanded
    /// open and `summary` tells what happened until then.
    #[error("control loop aborted after {} steps: {error}", summary.steps)]
    Aborted {
        /// The error.
        error: Box<ControlError>,
        /// The run until the error.
        summary: Box<RunSummary>,
    },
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
}

impl fmt::Display for StatusLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "t={:.1}s steps={} cmd={:.1}Hz infer={} p50={:.1}ms p99={:.1}ms misses={} link={}",
            self.elapsed.as_secs_f64(),
            self.steps,
            self.command_rate_hz,
            self.inferences,
            self.infer_p50_ms,
            self.infer_p99_ms,
            self.deadline_misses,
            self.link
        )
    }
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Why it ended.
    pub stop_reason: StopReason,
    /// Control steps run.
    pub steps: u64,
    /// Wall time of the loop (calibration excluded).
    pub duration: Duration,
    /// Position commands sent during the loop (open commands excluded).
    pub commands_sent: u64,
    /// `commands_sent / duration`.
    pub command_rate_hz: f64,
    /// Shortest interval between consecutive commands, ms.
    pub command_interval_min_ms: f64,
    /// Longest interval between consecutive commands, ms.
    pub command_interval_max_ms: f64,
    /// 99th percentile of how late a step started after its tick, ms.
    pub tick_late_p99_ms: f64,
    /// Steps that started more than a period late.
    pub overruns: u64,
    /// Valid replies used during the loop.
    pub replies: u64,
    /// Steps whose proprio sample was not refreshed by a reply.
    pub stale_proprio_steps: u64,
    /// Inferences finished.
    pub inferences: u64,
    /// Jobs replaced before the worker started them.
    pub inferences_skipped: u64,
    /// Median inference time, ms (NaN if none).
    pub infer_p50_ms: f64,
    /// 99th percentile inference time, ms.
    pub infer_p99_ms: f64,
    /// Longest inference, ms.
    pub infer_max_ms: f64,
    /// Steps whose own inference was not in by the deadline.
    pub deadline_misses: u64,
    /// Steps for which no chunk covered the step (the newest chunk's final
    /// target, or before any chunk the previous command, was held).
    pub empty_ensemble_steps: u64,
    /// Steps where a target had to be clamped to the joint ranges.
    pub clamped_steps: u64,
    /// Steps where the rate limit reduced a change.
    pub rate_limited_steps: u64,
    /// Times the link went from up to lost.
    pub link_losses: u64,
    /// Steps with no command because the link was lost.
    pub steps_without_link: u64,
    /// Reconnect attempts after I/O errors.
    pub reconnect_attempts: u64,
    /// Successful reconnects.
    pub reconnects: u64,
    /// Link counters at the end.
    pub link: LinkStats,
    /// Calibration offsets (raw counts) and the replies they came from.
    pub calibration: ForceCalibration,
    /// The last command sent during the loop, degrees.
    pub last_command: Option<[f32; NUM_JOINTS]>,
    /// Whether the open command at the end was sent.
    pub opened_at_end: bool,
    /// Steps written to the recording.
    pub recorded_steps: u64,
    /// The policy's device.
    pub device: String,
}

impl fmt::Display for RunSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "run ended ({}) after {} steps in {:.2} s on {}",
            self.stop_reason,
            self.steps,
            self.duration.as_secs_f64(),
            self.device
        )?;
        writeln!(
            f,
            "  commands: {} sent, {:.2} Hz, interval {:.1}..{:.1} ms, tick late p99 {:.2} ms, {} overruns",
            self.commands_sent,
            self.command_rate_hz,
            self.command_interval_min_ms,
            self.command_interval_max_ms,
            self.tick_late_p99_ms,
            self.overruns
        )?;
        writeln!(
            f,
            "  inference: {} done, {} skipped, p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms, {} deadline misses, {} steps with an empty ensemble",
            self.inferences,
            self.inferences_skipped,
            self.infer_p50_ms,
            self.infer_p99_ms,
            self.infer_max_ms,
            self.deadline_misses,
            self.empty_ensemble_steps
        )?;
        writeln!(
            f,
            "  safety: {} steps clamped, {} rate-limited",
            self.clamped_steps, self.rate_limited_steps
        )?;
        writeln!(
            f,
            "  link: {} replies, {} stale steps, {} losses, {} steps without link, {}/{} reconnects, {} bad checksums",
            self.replies,
            self.stale_proprio_steps,
            self.link_losses,
            self.steps_without_link,
            self.reconnects,
            self.reconnect_attempts,
            self.link.decoder.bad_checksum
        )?;
        write!(
            f,
            "  hand {} at the end; {} steps recorded",
            if self.opened_at_end {
                "commanded open"
            } else {
                "NOT commanded open"
            },
            self.recorded_steps
        )
    }
}

/// Percentile `q` (0..1) of `values` (sorted here), NaN when empty.
fn percentile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let idx = ((values.len() - 1) as f64 * q).round() as usize;
    values[idx.min(values.len() - 1)]
}

type StatusCallback<'a> = Box<dyn FnMut(&StatusLine) + 'a>;

/// A configured control loop; [`ControlLoop::run`] runs it.
pub struct ControlLoop<'a> {
    config: ControlConfig,
    policy: Option<Box<dyn Policy>>,
    link: &'a mut dyn HandLink,
    frames: &'a mut dyn FrameSource,
    stop: StopFlag,
    on_status: Option<StatusCallback<'a>>,
}

/// Mutable state of a run.
struct RunState {
    summary: RunSummary,
    history: ProprioHistory,
    ensemble: TemporalEnsemble,
    previous: [f32; NUM_JOINTS],
    link_up: bool,
    next_retry: Instant,
    last_send: Option<Instant>,
    intervals_ms: Vec<f64>,
    late_ms: Vec<f64>,
    infer_ms: Vec<f64>,
    window_infer_ms: Vec<f64>,
    window_commands: u64,
    recorder: Option<Recorder>,
}

impl<'a> ControlLoop<'a> {
    /// A loop driving `link` with `policy`, frames from `frames`.
    pub fn new(
        config: ControlConfig,
        policy: Box<dyn Policy>,
        link: &'a mut dyn HandLink,
        frames: &'a mut dyn FrameSource,
    ) -> Self {
        ControlLoop {
            config,
            policy: Some(policy),
            link,
            frames,
            stop: StopFlag::new(),
            on_status: None,
        }
    }

    /// Uses `stop` to end the run early (set it from a Ctrl-C handler).
    pub fn with_stop_flag(mut self, stop: StopFlag) -> Self {
        self.stop = stop;
        self
    }

    /// Calls `f` with every status line (they are also logged at info).
    pub fn on_status(mut self, f: impl FnMut(&StatusLine) + 'a) -> Self {
        self.on_status = Some(Box::new(f));
        self
    }

    fn validate(&self) -> Result<(), ControlError> {
        let c = &self.config;
        if !(c.hz.is_finite() && c.hz > 0.0 && c.hz <= 1000.0) {
            return Err(ControlError::Config(format!(
                "rate {} Hz is not in (0, 1000]",
                c.hz
            )));
        }
        if !(0.0..=0.95).contains(&c.deadline_fraction) {
            return Err(ControlError::Config(format!(
                "deadline fraction {} is not in [0, 0.95]",
                c.deadline_fraction
            )));
        }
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
        let (w, h) = self.frames.size();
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
    /// calibration and the last reply.
    fn calibrate(&mut self) -> Result<(ForceCalibration, Reply), ControlError> {
        let c = &self.config;
        let period = Duration::from_secs_f64(1.0 / c.hz);
        let open = Command::position_deg(&OPEN_POSITION_DEG, c.reply_variant);
        let t0 = Instant::now();
        let mut open_replies: Vec<Reply> = Vec::new();
        let mut last: Option<Reply> = None;
        let mut next_retry = t0;
        while t0.elapsed() < c.calibration_timeout && open_replies.len() < c.calibration_samples {
            if self.stop.is_stopped() {
                break;
            }
            let tick = Instant::now();
            if self.link.state(tick) == LinkState::Disconnected {
                if tick >= next_retry {
                    next_retry = tick + c.retry_interval;
                    if let Err(e) = self.link.reconnect() {
                        debug!(error = %e, "calibration: reconnect failed");
                    }
                }
            } else if let Err(e) = self.link.send(&open) {
                warn!(error = %e, "calibration: send failed");
            }
            let wait = c.reply_timeout.max(period / 2);
            if let Ok(Some(r)) = self.link.recv(wait) {
                let is_open = r
                    .positions_deg()
                    .iter()
                    .all(|p| p.abs() <= c.open_tolerance_deg);
                if is_open {
                    open_replies.push(r);
                }
                last = Some(r);
            }
            if let Some(rest) = period.checked_sub(tick.elapsed()) {
                std::thread::sleep(rest);
            }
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
        Ok((cal, last))
    }

    /// Runs until the duration, step limit, end of frames, a stop request
    /// or a fatal error; the hand is commanded open at the end.
    pub fn run(mut self) -> Result<RunSummary, ControlError> {
        self.validate()?;
        let Some(policy) = self.policy.take() else {
            return Err(ControlError::Config("the loop has already run".into()));
        };
        let model = policy.config().clone();
        let device = policy.device();
        let mut recorder = match &self.config.record_dir {
            Some(dir) => Some(Recorder::create(dir)?),
            None => None,
        };
        let (calibration, first) = match self.calibrate() {
            Ok(v) => v,
            Err(e) => {
                self.open_hand();
                return Err(e);
            }
        };
        let latent = vec![0.0; model.latent_dim];
        if let Some(rec) = recorder.as_mut() {
            let meta = RecordingMeta {
                format: "autograsp-recording",
                version: 1,
                hz: self.config.hz,
                joint_names: crate::protocol::JOINT_NAMES,
                history: model.history,
                chunk: model.chunk,
                proprio_width: PROPRIO_WIDTH,
                image_width: model.image_width,
                image_height: model.image_height,
                ensemble_m: self.config.ensemble_m,
                reply_variant: format!("{:?}", self.config.reply_variant),
                force_offsets: calibration.offsets.to_vec(),
                started_unix_ms: SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map(|d| d.as_millis())
                    .unwrap_or(0),
                device: device.clone(),
                units: record::RecordingUnits::default(),
                checkpoint_sha256: self.config.checkpoint_sha256.clone(),
                latent: latent.clone(),
                initial_proprio: calibration.sample(&first).to_vec(),
            };
            if let Err(e) = rec.write_meta(&meta) {
                self.open_hand();
                return Err(e.into());
            }
        }

        let mut history = ProprioHistory::new(model.history);
        history.push(calibration.sample(&first));
        let ensemble = TemporalEnsemble::new(self.config.ensemble_m, model.chunk, NUM_JOINTS)?;
        let worker = InferenceWorker::spawn(policy, latent)
            .map_err(|e| ControlError::InferenceThread(e.to_string()))?;

        let mut st = RunState {
            summary: RunSummary {
                stop_reason: StopReason::Duration,
                steps: 0,
                duration: Duration::ZERO,
                commands_sent: 0,
                command_rate_hz: 0.0,
                command_interval_min_ms: f64::NAN,
                command_interval_max_ms: f64::NAN,
                tick_late_p99_ms: f64::NAN,
                overruns: 0,
                replies: 0,
                stale_proprio_steps: 0,
                inferences: 0,
                inferences_skipped: 0,
                infer_p50_ms: f64::NAN,
                infer_p99_ms: f64::NAN,
                infer_max_ms: f64::NAN,
                deadline_misses: 0,
                empty_ensemble_steps: 0,
                clamped_steps: 0,
                rate_limited_steps: 0,
                link_losses: 0,
                steps_without_link: 0,
                reconnect_attempts: 0,
                reconnects: 0,
                link: LinkStats::default(),
                calibration: calibration.clone(),
                last_command: None,
                opened_at_end: false,
                recorded_steps: 0,
                device,
            },
            history,
            ensemble,
            previous: first.positions_deg(),
            link_up: true,
            next_retry: Instant::now(),
            last_send: None,
            intervals_ms: Vec::new(),
            late_ms: Vec::new(),
            infer_ms: Vec::new(),
            window_infer_ms: Vec::new(),
            window_commands: 0,
            recorder: recorder.take(),
        };

        let result = self.main_loop(&worker, &calibration, &model, &mut st);
        st.summary.opened_at_end = self.open_hand();
        worker.shutdown();
        let s = &mut st.summary;
        s.link = self.link.stats();
        s.command_rate_hz = if s.duration > Duration::ZERO {
            s.commands_sent as f64 / s.duration.as_secs_f64()
        } else {
            0.0
        };
        s.command_interval_min_ms = st.intervals_ms.iter().copied().fold(f64::NAN, f64::min);
        s.command_interval_max_ms = st.intervals_ms.iter().copied().fold(f64::NAN, f64::max);
        s.tick_late_p99_ms = percentile(&mut st.late_ms, 0.99);
        s.infer_p50_ms = percentile(&mut st.infer_ms, 0.5);
        s.infer_p99_ms = percentile(&mut st.infer_ms, 0.99);
        s.infer_max_ms = st.infer_ms.iter().copied().fold(f64::NAN, f64::max);
        s.recorded_steps = st.recorder.as_ref().map_or(0, Recorder::steps_written);
        match result {
            Ok(reason) => {
                s.stop_reason = reason;
                info!(
                    steps = s.steps,
                    commands = s.commands_sent,
                    rate_hz = format!("{:.2}", s.command_rate_hz),
                    "control loop finished: {reason}"
                );
                Ok(st.summary)
            }
            Err(e) => {
                s.stop_reason = StopReason::Fatal;
                error!(error = %e, "control loop aborted");
                Err(ControlError::Aborted {
                    error: Box::new(e),
                    summary: Box::new(st.summary),
                })
            }
        }
    }

    /// Takes a finished inference into the ensemble.
    fn take_done(
        &self,
        done: Done,
        st: &mut RunState,
        arrived: &mut Option<record::RecordedChunk>,
    ) -> Result<(), ControlError> {
        let actions = done.result?;
        let ms = done.elapsed.as_secs_f64() * 1e3;
        st.infer_ms.push(ms);
        st.window_infer_ms.push(ms);
        st.summary.inferences += 1;
        st.ensemble.push(done.step, &actions.values)?;
        if st.recorder.is_some() {
            *arrived = Some(record::RecordedChunk {
                from_step: done.step,
                values: actions
                    .values
                    .chunks_exact(NUM_JOINTS)
                    .map(|r| {
                        let mut row = [0f32; NUM_JOINTS];
                        row.copy_from_slice(r);
                        row
                    })
                    .collect(),
            });
        }
        Ok(())
    }

    fn main_loop(
        &mut self,
        worker: &InferenceWorker,
        calibration: &ForceCalibration,
        model: &autograsp_loaders::ModelConfig,
        st: &mut RunState,
    ) -> Result<StopReason, ControlError> {
        let cfg = self.config.clone();
        let period = Duration::from_secs_f64(1.0 / cfg.hz);
        let deadline_in = period.mul_f64(cfg.deadline_fraction);
        let dt = period.as_secs_f32();
        let frame_len = model.image_width * model.image_height * 3;
        let start = Instant::now();
        let mut next_status = start + cfg.status_interval;
        let mut window_start = start;
        let mut tick = start;
        let mut step: u64 = 0;
        let gone = |_| ControlError::InferenceThread("the inference thread stopped".into());

        let reason = loop {
            // Wait for this step's tick.
            let now = Instant::now();
            if let Some(rest) = tick.checked_duration_since(now) {
                std::thread::sleep(rest);
            }
            let step_start = Instant::now();
            let late = step_start.saturating_duration_since(tick);
            st.late_ms.push(late.as_secs_f64() * 1e3);
            if late > period {
                // Far behind: do not burst to catch up, restart the grid.
                st.summary.overruns += 1;
                tick = step_start;
            }
            let elapsed = step_start.duration_since(start);
            if self.stop.is_stopped() {
                break StopReason::Interrupted;
            }
            if cfg.duration.is_some_and(|d| elapsed >= d) {
                break StopReason::Duration;
            }
            if cfg.max_steps.is_some_and(|n| step >= n) {
                break StopReason::MaxSteps;
            }

            // Observation and inference request.
            let Some(frame) = self.frames.next_frame(step, elapsed)? else {
                break StopReason::FramesExhausted;
            };
            if frame.data.len() != frame_len {
                return Err(ControlError::FrameSize {
                    step,
                    expected: frame_len,
                    got: frame.data.len(),
                });
            }
            let frame = Arc::new(frame.data);
            let mut arrived = None;
            while let Some(done) = worker.try_recv().map_err(gone)? {
                self.take_done(done, st, &mut arrived)?;
            }
            let proprio = st
                .history
                .window()
                .ok_or_else(|| ControlError::Config("empty proprio history".into()))?;
            if worker.submit(Job {
                step,
                frame: Arc::clone(&frame),
                proprio,
            }) {
                st.summary.inferences_skipped += 1;
            }

            // Wait for this step's own chunk until the deadline.
            let deadline = step_start + deadline_in;
            let mut on_time = false;
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                match worker.recv_timeout(left).map_err(gone)? {
                    Some(done) => {
                        let own = done.step == step;
                        self.take_done(done, st, &mut arrived)?;
                        if own {
                            on_time = true;
                            break;
                        }
                    }
                    None => break,
                }
                if Instant::now() >= deadline {
                    break;
                }
            }
            let deadline_miss = !on_time;
            if deadline_miss {
                st.summary.deadline_misses += 1;
            }

            // Command from the ensemble, through the safety limits.
            let target = match st.ensemble.command(step) {
                Some(v) => {
                    let mut t = [0f32; NUM_JOINTS];
                    t.copy_from_slice(&v);
                    t
                }
                None => {
                    // No chunk predicts this step (the policy is slower than
                    // its horizon): hold the newest chunk's final target.
                    st.summary.empty_ensemble_steps += 1;
                    match st.ensemble.last_target() {
                        Some(v) => {
                            let mut t = [0f32; NUM_JOINTS];
                            t.copy_from_slice(v);
                            t
                        }
                        None => st.previous,
                    }
                }
            };
            let (command, limited) = cfg.safety.apply(&target, &st.previous, dt);
            st.summary.clamped_steps += u64::from(limited.clamped);
            st.summary.rate_limited_steps += u64::from(limited.rate_limited);

            // Talk to the hand.
            let now = Instant::now();
            let state = self.link.state(now);
            let mut sent = None;
            if state == LinkState::Up {
                if !st.link_up {
                    info!(link = %self.link.name(), "hand link restored");
                    st.link_up = true;
                }
                match self
                    .link
                    .send(&Command::position_deg(&command, cfg.reply_variant))
                {
                    Ok(()) => {
                        let t = Instant::now();
                        if let Some(prev) = st.last_send.replace(t) {
                            st.intervals_ms
                                .push(t.duration_since(prev).as_secs_f64() * 1e3);
                        }
                        st.summary.commands_sent += 1;
                        st.window_commands += 1;
                        st.previous = command;
                        st.summary.last_command = Some(command);
                        sent = Some(command);
                    }
                    Err(e) => warn!(error = %e, "command not sent"),
                }
            } else {
                if st.link_up {
                    warn!(link = %self.link.name(), state = %state, "hand link lost: commanding stopped");
                    st.link_up = false;
                    st.summary.link_losses += 1;
                    st.last_send = None;
                }
                st.summary.steps_without_link += 1;
                if now >= st.next_retry {
                    st.next_retry = now + cfg.retry_interval;
                    if state == LinkState::Disconnected {
                        st.summary.reconnect_attempts += 1;
                        match self.link.reconnect() {
                            Ok(()) => {
                                st.summary.reconnects += 1;
                                info!(link = %self.link.name(), "reconnected");
                            }
                            Err(e) => debug!(error = %e, "reconnect failed"),
                        }
                    }
                    if self.link.state(Instant::now()) != LinkState::Disconnected {
                        let probe = Command::ReadOnly {
                            variant: cfg.reply_variant,
                        };
                        if let Err(e) = self.link.send(&probe) {
                            debug!(error = %e, "probe not sent");
                        }
                    }
                }
            }

            // Replies: wait briefly for the answer, keep the newest.
            let next_tick = tick + period;
            let budget = next_tick
                .saturating_duration_since(Instant::now())
                .saturating_sub(Duration::from_millis(1));
            let mut wait = cfg.reply_timeout.min(budget);
            let mut newest = None;
            loop {
                match self.link.recv(wait) {
                    Ok(Some(r)) => {
                        newest = Some(r);
                        st.summary.replies += 1;
                        wait = Duration::ZERO;
                    }
                    Ok(None) => break,
                    Err(e) => {
                        debug!(error = %e, "receive failed");
                        break;
                    }
                }
            }
            let fresh = newest.is_some();
            match newest {
                Some(r) => {
                    let sample = calibration.sample(&r);
                    st.history.push(sample);
                    if !st.link_up || sent.is_none() {
                        // Resume from where the hand really is.
                        st.previous = r.positions_deg();
                    }
                }
                None => {
                    st.summary.stale_proprio_steps += 1;
                    if let Some(last) = st.history.latest().copied() {
                        st.history.push(last);
                    }
                }
            }

            // Recording.
            if let Some(rec) = st.recorder.as_mut() {
                let record = StepRecord {
                    step,
                    t: elapsed.as_secs_f64(),
                    frame: Recorder::frame_name(step),
                    proprio: st.history.latest().map(|s| s.to_vec()).unwrap_or_default(),
                    proprio_fresh: fresh,
                    chunk: arrived,
                    command: sent,
                    deadline_miss,
                    link: state.to_string(),
                };
                rec.write_step(&record, &frame, model.image_width, model.image_height)?;
            }

            // Status line.
            let now = Instant::now();
            if now >= next_status {
                let window = now.duration_since(window_start).as_secs_f64().max(1e-9);
                let line = StatusLine {
                    elapsed: now.duration_since(start),
                    steps: step + 1,
                    command_rate_hz: st.window_commands as f64 / window,
                    inferences: st.summary.inferences,
                    infer_p50_ms: percentile(&mut st.window_infer_ms, 0.5),
                    infer_p99_ms: percentile(&mut st.window_infer_ms, 0.99),
                    deadline_misses: st.summary.deadline_misses,
                    link: self.link.state(now),
                };
                info!("{line}");
                if let Some(cb) = self.on_status.as_mut() {
                    cb(&line);
                }
                st.window_infer_ms.clear();
                st.window_commands = 0;
                window_start = now;
                next_status = now + cfg.status_interval;
            }

            step += 1;
            st.summary.steps = step;
            st.summary.duration = start.elapsed();
            tick += period;
        };
        st.summary.duration = start.elapsed();
        Ok(reason)
    }

    /// Commands the hand open (reconnecting once if needed); returns
    /// whether an open command was sent.
    fn open_hand(&mut self) -> bool {
        let open = Command::position_deg(&OPEN_POSITION_DEG, self.config.reply_variant);
        if self.link.state(Instant::now()) == LinkState::Disconnected
            && let Err(e) = self.link.reconnect()
        {
            warn!(error = %e, "cannot reopen the hand link to open the hand");
            return false;
        }
        let mut sent = false;
        for _ in 0..self.config.open_frames.max(1) {
            match self.link.send(&open) {
                Ok(()) => sent = true,
                Err(e) => {
                    warn!(error = %e, "open command not sent");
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
}
