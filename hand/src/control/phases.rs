//! The running loop, one named phase per function: tick, frame, inference
//! hand-off, command, link, replies, record, status. [`Metrics`] collects
//! what the phases measure; the [`RunSummary`] is built from it at the end.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use autograsp_engine::Policy;
use autograsp_loaders::ModelConfig;
use tracing::{debug, error, info, warn};

use super::frames::{FramePump, Polled};
use super::inference::{Done, InferenceWorker, Job};
use super::record::{RecordJob, RecordPump, RecordedChunk, RecordingUnits};
use super::summary::{Metrics, RunCounts, percentile};
use super::{
    Calibrated, ControlError, ControlLoop, ForceCalibration, HorizonMiss, MAX_COMMAND_GAP_PERIODS,
    PROPRIO_WIDTH, ProprioHistory, Recorder, RecordingMeta, RunSummary, StatusLine, StepRecord,
    StopReason, error_chain, sleep_until, suspend,
};
use crate::ensemble::TemporalEnsemble;
use crate::protocol::{Command, NUM_JOINTS, OPEN_POSITION_DEG, Reply};
use crate::transport::LinkState;

/// How long the end of a run waits for the recording thread to write what
/// is queued.
const RECORD_DRAIN_WAIT: Duration = Duration::from_millis(300);

/// Mutable state of a run.
struct RunState {
    m: Metrics,
    history: ProprioHistory,
    ensemble: TemporalEnsemble,
    previous: [f32; NUM_JOINTS],
    link_up: bool,
    next_retry: Instant,
    last_send: Option<Instant>,
    record: Option<RecordPump>,
    frame: Option<Arc<Vec<u8>>>,
    /// When the current frame was captured.
    frame_at: Option<Instant>,
    /// Capture time of the newest observation whose chunk is in the
    /// ensemble.
    newest_obs_at: Option<(u64, Instant)>,
    /// The model's horizon k.
    chunk: usize,
}

/// The step grid and the status window.
struct Clock {
    start: Instant,
    period: Duration,
    deadline_in: Duration,
    tick: Instant,
    next_status: Instant,
    window_start: Instant,
}

impl Clock {
    /// How long a step that started at `step_start` waits for its chunk:
    /// the deadline fraction of the period, but never so long that the gap
    /// since the previous command (`last_send`) passes
    /// [`MAX_COMMAND_GAP_PERIODS`] (and never before the step's start).
    fn deadline(&self, step_start: Instant, last_send: Option<Instant>) -> Instant {
        let by_fraction = step_start + self.deadline_in;
        match last_send {
            Some(prev) => by_fraction
                .min(prev + self.period.mul_f64(MAX_COMMAND_GAP_PERIODS))
                .max(step_start),
            None => by_fraction,
        }
    }
}

/// What one step did, for its record.
struct StepOutcome {
    elapsed: Duration,
    arrived: Option<RecordedChunk>,
    deadline_miss: bool,
    state: LinkState,
    sent: Option<[f32; NUM_JOINTS]>,
    fresh: bool,
    mode: Option<crate::teleop::ControlMode>,
}

/// After the calibration: writes the recording's meta data, starts the
/// threads, runs the loop, opens the hand and builds the summary.
pub(super) fn run_calibrated(
    mut lp: ControlLoop<'_>,
    policy: Box<dyn Policy>,
    mut pump: FramePump,
    recorder: Option<Recorder>,
    calibrated: Calibrated,
    tick_priority: &str,
) -> Result<RunSummary, ControlError> {
    let Calibrated {
        calibration,
        last_reply: first,
        last_sent,
    } = calibrated;
    let model = policy.config().clone();
    let mut metrics = Metrics::new(policy.device(), calibration.clone());
    metrics.watchdog = lp.watchdog_armed();
    metrics.tick_priority = tick_priority.to_owned();
    let latent = vec![0.0; model.latent_dim];
    let mut st = lp.start_state(metrics, &model, &latent, recorder, &first)?;
    st.last_send = last_sent;
    let worker = InferenceWorker::spawn(policy, latent, lp.config.inference_nice)
        .map_err(|e| ControlError::InferenceThread(e.to_string()))?;
    let frame_len = model.image_width * model.image_height * 3;
    // The first frame is waited for only until the next command is due:
    // the hand's command stream keeps its period from the calibration on,
    // and the loop holds (the hand open) until a frame comes.
    let period = Duration::from_secs_f64(1.0 / lp.config.hz);
    let first_wait = last_sent.map_or(lp.config.first_frame_timeout, |t| {
        (t + period)
            .saturating_duration_since(Instant::now())
            .min(lp.config.first_frame_timeout)
    });
    if let Polled::Frame(f, at) = pump.first(first_wait, &lp.stop)
        && f.data.len() == frame_len
    {
        st.frame = Some(Arc::new(f.data));
        st.frame_at = Some(at);
    }
    let result = lp.main_loop(&worker, &calibration, &model, &mut pump, &mut st);
    // The stop path waits for nothing first: the open command follows the
    // last periodic command at once, and the gap counts in the intervals.
    let open_at = Instant::now();
    st.m.opened_at_end = lp.open_hand();
    if st.m.opened_at_end
        && let Some(prev) = st.last_send
    {
        let gap = open_at.duration_since(prev).as_secs_f64() * 1e3;
        st.m.stop_gap_ms = Some(gap);
        st.m.intervals_ms.push(gap);
    }
    lp.pause_watchdog();
    worker.shutdown();
    lp.finish_metrics(&pump, &mut st);
    end_of_run(&st.m, result)
}

/// The summary of a run that ended with `result`, logged: `Ok` for a run
/// that stopped, [`ControlError::Aborted`] (with the summary) for a fatal
/// error.
fn end_of_run(
    m: &Metrics,
    result: Result<StopReason, ControlError>,
) -> Result<RunSummary, ControlError> {
    match result {
        Ok(reason) => {
            let s = m.summary(reason);
            info!(
                steps = s.counts.steps,
                commands = s.counts.commands_sent,
                rate_hz = format!("{:.2}", s.command_rate_hz),
                "control loop finished: {reason}"
            );
            Ok(s)
        }
        Err(e) => {
            error!("control loop aborted: {}", error_chain(&e));
            Err(ControlError::Aborted {
                error: Box::new(e),
                summary: Box::new(m.summary(StopReason::Fatal)),
            })
        }
    }
}

/// What `meta.json` records of the run's start, besides the configuration.
struct RecordingStart<'a> {
    model: &'a ModelConfig,
    calibration: &'a ForceCalibration,
    device: &'a str,
    /// The latent z given at every step.
    latent: &'a [f32],
    /// The history's sample before step 0 (the last calibration reply).
    initial_proprio: Vec<f32>,
}

impl ControlLoop<'_> {
    /// The state a run starts from: the recording started (its meta data
    /// written), the history holding the calibration's last sample, an
    /// empty ensemble, and `first`'s positions as the previous command.
    fn start_state(
        &self,
        mut m: Metrics,
        model: &ModelConfig,
        latent: &[f32],
        recorder: Option<Recorder>,
        first: &Reply,
    ) -> Result<RunState, ControlError> {
        // The calibration only returns a reply with touch data.
        let initial = m.calibration.sample(first);
        let start = RecordingStart {
            model,
            calibration: &m.calibration,
            device: &m.device,
            latent,
            initial_proprio: initial.map(|s| s.to_vec()).unwrap_or_default(),
        };
        let record = self.start_recording(recorder, &start, &mut m.counts);
        let mut history = ProprioHistory::new(model.history);
        if let Some(sample) = initial {
            history.push(sample);
        }
        let ensemble = TemporalEnsemble::new(self.config.ensemble_m, model.chunk, NUM_JOINTS)?;
        Ok(RunState {
            m,
            history,
            ensemble,
            previous: first.positions_deg(),
            link_up: true,
            next_retry: Instant::now(),
            last_send: None,
            record,
            frame: None,
            frame_at: None,
            newest_obs_at: None,
            chunk: model.chunk,
        })
    }

    /// Takes what the threads and the link counted into the metrics once
    /// the loop is over (the recording thread gets a short while to write
    /// what is queued).
    fn finish_metrics(&self, pump: &FramePump, st: &mut RunState) {
        if let Some(c) = st.record.take().map(|r| r.finish(RECORD_DRAIN_WAIT)) {
            st.m.counts.recorded_steps = c.written;
            st.m.counts.record_errors += c.errors;
            st.m.counts.record_dropped = c.dropped;
        }
        st.m.link = self.link.stats();
        st.m.counts.frames_failed = pump.failed;
    }

    /// Writes `meta.json` and moves the recorder onto its thread; a failure
    /// is logged once and counted, and the run goes on unrecorded.
    fn start_recording(
        &self,
        recorder: Option<Recorder>,
        start: &RecordingStart<'_>,
        counts: &mut RunCounts,
    ) -> Option<RecordPump> {
        let rec = recorder?;
        let (model, calibration, device) = (start.model, start.calibration, start.device);
        let meta = RecordingMeta {
            format: crate::recording::FORMAT,
            version: crate::recording::VERSION,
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
            device: device.to_string(),
            units: RecordingUnits::default(),
            checkpoint_sha256: self.config.checkpoint_sha256.clone(),
            latent: start.latent.to_vec(),
            initial_proprio: start.initial_proprio.clone(),
        };
        let started = rec
            .write_meta(&meta)
            .map_err(|e| error_chain(&e))
            .and_then(|()| {
                RecordPump::spawn(rec, self.config.record_queue)
                    .map_err(|e| format!("cannot start the recording thread: {e}"))
            });
        match started {
            Ok(pump) => Some(pump),
            Err(msg) => {
                error!("{msg}; recording stopped, control goes on");
                counts.record_errors += 1;
                None
            }
        }
    }

    fn main_loop(
        &mut self,
        worker: &InferenceWorker,
        calibration: &ForceCalibration,
        model: &ModelConfig,
        pump: &mut FramePump,
        st: &mut RunState,
    ) -> Result<StopReason, ControlError> {
        let period = Duration::from_secs_f64(1.0 / self.config.hz);
        let start = Instant::now();
        let mut clock = Clock {
            start,
            period,
            deadline_in: period.mul_f64(self.config.deadline_fraction),
            tick: start,
            next_status: start + self.config.status_interval,
            window_start: start,
        };
        let frame_len = model.image_width * model.image_height * 3;
        let mut step: u64 = 0;
        let reason = loop {
            let (step_start, elapsed) = self.phase_tick(&mut clock, st);
            if let Some(reason) = self.stop_reason(elapsed, step) {
                break reason;
            }
            if suspend::requested() {
                self.phase_suspend(&mut clock, st);
                continue;
            }
            // The watchdog first: once it has acted, nothing more is sent.
            self.beat()?;
            if !phase_frame(pump, frame_len, st) {
                break StopReason::FramesExhausted;
            }
            let mut arrived = None;
            let deadline = clock.deadline(step_start, st.last_send);
            let on_time = self.phase_inference(worker, step, deadline, st, &mut arrived)?;
            let target = phase_command(step, st);
            // A step hook (teleoperation, override) may replace the target;
            // it goes through the same clamps below.
            let decided_on = st.history.latest().copied();
            let target = match self.step_hook.as_mut() {
                Some(h) => h.target(&crate::teleop::TickView {
                    step,
                    policy: target,
                    previous: st.previous,
                    state: decided_on.as_ref(),
                }),
                None => target,
            };
            let (command, limited) =
                self.config
                    .safety
                    .apply(&target, &st.previous, period.as_secs_f32());
            st.m.counts.clamped_steps += u64::from(limited.clamped);
            st.m.counts.rate_limited_steps += u64::from(limited.rate_limited);
            let (state, sent) = self.phase_link(command, st);
            let mode = self.step_hook.as_mut().map(|h| {
                h.done(&crate::teleop::StepDone {
                    step,
                    frame: st.frame.as_ref(),
                    state: decided_on.as_ref(),
                    command,
                    sent: sent.is_some(),
                });
                h.mode()
            });
            let fresh = self.phase_replies(&clock, calibration, sent, st);
            let outcome = StepOutcome {
                elapsed,
                arrived,
                deadline_miss: !on_time,
                state,
                sent,
                fresh,
                mode,
            };
            phase_record(step, outcome, model, st);
            self.phase_status(&mut clock, step, st);
            step += 1;
            st.m.counts.steps = step;
            st.m.duration = clock.start.elapsed();
            clock.tick += period;
        };
        st.m.duration = clock.start.elapsed();
        Ok(reason)
    }

    /// Tick: waits for the step's time (in slices, so a stop acts at once);
    /// a step more than a period late restarts the grid instead of bursting.
    fn phase_tick(&self, clock: &mut Clock, st: &mut RunState) -> (Instant, Duration) {
        sleep_until(clock.tick, &self.stop);
        let step_start = Instant::now();
        let late = step_start.saturating_duration_since(clock.tick);
        st.m.late_ms.push(late.as_secs_f64() * 1e3);
        if late > clock.period {
            st.m.counts.overruns += 1;
            clock.tick = step_start;
        }
        (step_start, step_start.duration_since(clock.start))
    }

    /// Suspend: a job-control stop was asked (Ctrl-Z). The hand is
    /// commanded open and the watchdog paused before the process stops;
    /// once it is continued the loop resumes from the open hand on a fresh
    /// tick grid.
    fn phase_suspend(&mut self, clock: &mut Clock, st: &mut RunState) {
        info!("job-control stop: the hand is commanded open, then the process stops");
        self.open_hand();
        st.previous = OPEN_POSITION_DEG;
        st.last_send = None;
        self.wait_suspended();
        st.m.counts.suspensions += 1;
        clock.tick = Instant::now();
        info!("continued: control resumes from the open hand");
    }

    fn stop_reason(&self, elapsed: Duration, step: u64) -> Option<StopReason> {
        if self.stop.is_stopped() {
            Some(StopReason::Interrupted)
        } else if self.config.duration.is_some_and(|d| elapsed >= d) {
            Some(StopReason::Duration)
        } else if self.config.max_steps.is_some_and(|n| step >= n) {
            Some(StopReason::MaxSteps)
        } else {
            None
        }
    }

    /// Inference hand-off: takes finished chunks, submits this step's
    /// observation and waits for its chunk until the deadline; returns
    /// whether it came in time.
    fn phase_inference(
        &self,
        worker: &InferenceWorker,
        step: u64,
        deadline: Instant,
        st: &mut RunState,
        arrived: &mut Option<RecordedChunk>,
    ) -> Result<bool, ControlError> {
        let gone = |_| ControlError::InferenceThread("the inference thread stopped".into());
        while let Some(done) = worker.try_recv().map_err(gone)? {
            self.take_done(done, step, st, arrived)?;
        }
        let (Some(frame), Some(proprio)) = (st.frame.clone(), st.history.window()) else {
            return Ok(false);
        };
        if worker.submit(Job {
            step,
            frame,
            proprio,
            captured: st.frame_at.unwrap_or_else(Instant::now),
        }) {
            st.m.counts.inferences_skipped += 1;
        }
        let mut on_time = false;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match worker.recv_timeout(left).map_err(gone)? {
                Some(done) => {
                    let own = done.step == step;
                    on_time |= self.take_done(done, step, st, arrived)? && own;
                    if own {
                        break;
                    }
                }
                None => break,
            }
            if Instant::now() >= deadline {
                break;
            }
        }
        if !on_time {
            st.m.counts.deadline_misses += 1;
        }
        Ok(on_time)
    }

    /// Takes a finished inference into the ensemble; returns whether it
    /// was usable. A failed one (engine error, non-finite or misshapen
    /// chunk) is counted and dropped; only too many in a row are an error.
    fn take_done(
        &self,
        done: Done,
        now_step: u64,
        st: &mut RunState,
        arrived: &mut Option<RecordedChunk>,
    ) -> Result<bool, ControlError> {
        let ms = done.elapsed.as_secs_f64() * 1e3;
        st.m.infer_ms.push(ms);
        st.m.window_infer_ms.push(ms);
        let used = match done.result {
            Err(e) => Err(ControlError::Inference(e)),
            Ok(a) if !a.values.iter().all(|v| v.is_finite()) => {
                Err(ControlError::NonFiniteAction { step: done.step })
            }
            Ok(a) => st
                .ensemble
                .push(done.step, &a.values)
                .map(|()| a)
                .map_err(ControlError::from),
        };
        let actions = match used {
            Ok(a) => a,
            Err(e) => {
                st.m.counts.inference_failures += 1;
                st.m.failures_in_a_row += 1;
                if st.m.counts.inference_failures == 1 {
                    warn!("failed step, nothing sent from it: {}", error_chain(&e));
                } else {
                    debug!("failed step: {}", error_chain(&e));
                }
                if st.m.failures_in_a_row >= self.config.max_inference_failures_in_a_row {
                    return Err(ControlError::InferenceFailures {
                        count: st.m.failures_in_a_row,
                        last: Box::new(e),
                    });
                }
                return Ok(false);
            }
        };
        st.m.failures_in_a_row = 0;
        st.m.counts.inferences += 1;
        let late = now_step.saturating_sub(done.step);
        if late >= st.chunk as u64 {
            // Every entry is in the past: the policy is slower than its
            // horizon. Nothing of it is used; the hand holds.
            st.m.counts.stale_chunks += 1;
            let miss = HorizonMiss {
                infer_ms: ms,
                late_steps: late,
                chunk: st.chunk,
                hz: self.config.hz,
            };
            if st.m.behind_horizon.is_none() {
                warn!("policy too slow: {miss}");
            }
            st.m.behind_horizon = Some(miss);
            st.m.last_horizon_miss = Some(miss);
        } else {
            if st.m.behind_horizon.take().is_some() {
                info!("the policy is back within its horizon");
            }
            if st.newest_obs_at.is_none_or(|(s, _)| done.step >= s) {
                st.newest_obs_at = Some((done.step, done.captured));
            }
        }
        if st.record.is_some() {
            *arrived = Some(RecordedChunk {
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
        Ok(true)
    }

    /// Link: sends the command while the link is up; otherwise counts the
    /// step and reconnects/probes every retry interval.
    fn phase_link(
        &mut self,
        command: [f32; NUM_JOINTS],
        st: &mut RunState,
    ) -> (LinkState, Option<[f32; NUM_JOINTS]>) {
        let now = Instant::now();
        let state = self.link.state(now);
        if state != LinkState::Up {
            self.link_lost(state, now, st);
            return (state, None);
        }
        if !st.link_up {
            info!(link = %self.link.name(), "hand link restored");
            st.link_up = true;
        }
        let cmd = Command::position_deg(&command, self.config.reply_variant);
        if let Err(e) = self.link.send(&cmd) {
            warn!("command not sent: {}", error_chain(&e));
            return (state, None);
        }
        let t = Instant::now();
        if let Some(prev) = st.last_send.replace(t) {
            st.m.intervals_ms
                .push(t.duration_since(prev).as_secs_f64() * 1e3);
        }
        if let Some((_, captured)) = st.newest_obs_at {
            let age = t.saturating_duration_since(captured).as_secs_f64() * 1e3;
            st.m.obs_age_ms.push(age);
            st.m.window_obs_age_ms.push(age);
        }
        st.m.counts.commands_sent += 1;
        st.m.window_commands += 1;
        st.previous = command;
        st.m.last_command = Some(command);
        (state, Some(command))
    }

    fn link_lost(&mut self, state: LinkState, now: Instant, st: &mut RunState) {
        if st.link_up {
            warn!(link = %self.link.name(), state = %state, "hand link lost: commanding stopped");
            st.link_up = false;
            st.m.counts.link_losses += 1;
            st.last_send = None;
        }
        st.m.counts.steps_without_link += 1;
        if now < st.next_retry {
            return;
        }
        st.next_retry = now + self.config.retry_interval;
        if state == LinkState::Disconnected {
            st.m.counts.reconnect_attempts += 1;
            match self.link.reconnect() {
                Ok(()) => {
                    st.m.counts.reconnects += 1;
                    info!(link = %self.link.name(), "reconnected");
                }
                Err(e) => debug!("reconnect failed: {}", error_chain(&e)),
            }
        }
        if self.link.state(Instant::now()) != LinkState::Disconnected {
            let probe = Command::ReadOnly {
                variant: self.config.reply_variant,
            };
            if let Err(e) = self.link.send(&probe) {
                debug!("probe not sent: {}", error_chain(&e));
            }
        }
    }

    /// Replies: waits briefly for the answer and keeps the newest; returns
    /// whether it refreshed the proprioception. A reply without touch data
    /// is counted and not used as proprioception.
    fn phase_replies(
        &mut self,
        clock: &Clock,
        calibration: &ForceCalibration,
        sent: Option<[f32; NUM_JOINTS]>,
        st: &mut RunState,
    ) -> bool {
        let budget = (clock.tick + clock.period)
            .saturating_duration_since(Instant::now())
            .saturating_sub(Duration::from_millis(1));
        let mut wait = self.config.reply_timeout.min(budget);
        let mut newest = None;
        loop {
            match self.link.recv(wait) {
                Ok(Some(r)) => {
                    newest = Some(r);
                    st.m.counts.replies += 1;
                    wait = Duration::ZERO;
                }
                Ok(None) => break,
                Err(e) => {
                    debug!("receive failed: {}", error_chain(&e));
                    break;
                }
            }
        }
        if let Some(r) = &newest
            && (!st.link_up || sent.is_none())
        {
            // Resume from where the hand really is.
            st.previous = r.positions_deg();
        }
        match newest.map(|r| (r.variant(), calibration.sample(&r))) {
            Some((_, Some(sample))) => {
                st.history.push(sample);
                true
            }
            Some((variant, None)) => {
                st.m.counts.replies_without_touch += 1;
                if st.m.counts.replies_without_touch == 1 {
                    warn!(
                        "the hand answered with a {variant:?} reply, without touch data: not used"
                    );
                }
                repeat_latest(st);
                false
            }
            None => {
                repeat_latest(st);
                false
            }
        }
    }

    /// Status: the once-a-second line, logged and passed to the callback.
    fn phase_status(&mut self, clock: &mut Clock, step: u64, st: &mut RunState) {
        let now = Instant::now();
        if now < clock.next_status {
            return;
        }
        let window = now
            .duration_since(clock.window_start)
            .as_secs_f64()
            .max(1e-9);
        let line = StatusLine {
            elapsed: now.duration_since(clock.start),
            steps: step + 1,
            command_rate_hz: st.m.window_commands as f64 / window,
            inferences: st.m.counts.inferences,
            infer_p50_ms: percentile(&mut st.m.window_infer_ms, 0.5),
            infer_p99_ms: percentile(&mut st.m.window_infer_ms, 0.99),
            deadline_misses: st.m.counts.deadline_misses,
            link: self.link.state(now),
            watchdog_armed: self.watchdog_armed(),
            obs_age_p50_ms: percentile(&mut st.m.window_obs_age_ms, 0.5),
            behind_horizon: st.m.behind_horizon,
            mode: self.step_hook.as_ref().map(|h| h.mode()),
        };
        info!("{line}");
        if let Some(cb) = self.on_status.as_mut() {
            cb(&line);
        }
        st.m.window_infer_ms.clear();
        st.m.window_obs_age_ms.clear();
        st.m.window_commands = 0;
        clock.window_start = now;
        clock.next_status = now + self.config.status_interval;
    }
}

/// A step without a fresh sample repeats the newest one.
fn repeat_latest(st: &mut RunState) {
    st.m.counts.stale_proprio_steps += 1;
    if let Some(last) = st.history.latest().copied() {
        st.history.push(last);
    }
}

/// Frame: takes the frame thread's next frame without waiting; returns
/// false once the source is exhausted. A step with nothing new keeps the
/// previous frame; a frame of the wrong size is skipped and counted.
fn phase_frame(pump: &mut FramePump, frame_len: usize, st: &mut RunState) -> bool {
    match pump.poll() {
        Polled::Frame(f, at) if f.data.len() == frame_len => {
            st.frame = Some(Arc::new(f.data));
            st.frame_at = Some(at);
        }
        Polled::Frame(f, _) => {
            pump.count_failure(&ControlError::FrameSize {
                step: st.m.counts.steps,
                expected: frame_len,
                got: f.data.len(),
            });
            st.m.counts.frames_reused += 1;
        }
        Polled::Nothing => st.m.counts.frames_reused += 1,
        Polled::End => return false,
    }
    true
}

/// Command: the ensemble's target for `step`. A step no chunk predicts
/// (before the first chunk, or a policy slower than its horizon) holds the
/// previous command: the hand holds still, and no stale target is ever
/// replayed.
fn phase_command(step: u64, st: &mut RunState) -> [f32; NUM_JOINTS] {
    let mut t = st.previous;
    match st.ensemble.command(step) {
        Some(v) => t.copy_from_slice(&v),
        None => st.m.counts.empty_ensemble_steps += 1,
    }
    t
}

/// Record: offers the step to the recording thread, never waiting.
fn phase_record(step: u64, o: StepOutcome, model: &ModelConfig, st: &mut RunState) {
    let (Some(rec), Some(frame)) = (st.record.as_mut(), st.frame.as_ref()) else {
        return;
    };
    let record = StepRecord {
        step,
        t: o.elapsed.as_secs_f64(),
        frame: Recorder::frame_name(step),
        proprio: st.history.latest().map(|s| s.to_vec()).unwrap_or_default(),
        proprio_fresh: o.fresh,
        chunk: o.arrived,
        command: o.sent,
        deadline_miss: o.deadline_miss,
        link: o.state.to_string(),
        behind_horizon: st.m.behind_horizon.is_some(),
        mode: o.mode.map(|m| m.name()),
    };
    rec.offer(RecordJob {
        record,
        frame: Arc::clone(frame),
        width: model.image_width,
        height: model.image_height,
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock(period_ms: u64, fraction: f64) -> Clock {
        let start = Instant::now();
        let period = Duration::from_millis(period_ms);
        Clock {
            start,
            period,
            deadline_in: period.mul_f64(fraction),
            tick: start,
            next_status: start,
            window_start: start,
        }
    }

    #[test]
    fn a_step_waits_its_fraction_when_the_previous_command_is_recent_or_unknown() {
        let c = clock(30, 0.6);
        let step = c.start + Duration::from_millis(300);
        assert_eq!(c.deadline(step, None), step + Duration::from_millis(18));
        // Previous command 20 ms ago: 20 + 18 ms is within the cap
        // (1.35 × 30 = 40.5 ms).
        let prev = step - Duration::from_millis(20);
        assert_eq!(
            c.deadline(step, Some(prev)),
            step + Duration::from_millis(18)
        );
    }

    #[test]
    fn the_wait_never_opens_a_gap_over_the_cap() {
        let c = clock(30, 0.6);
        let step = c.start + Duration::from_millis(300);
        // The previous step sent at its start: waiting 18 ms now would make
        // a 48 ms gap; the cap ends the wait 10.5 ms in.
        let prev = step - Duration::from_millis(30);
        let d = c.deadline(step, Some(prev));
        assert_eq!(d, prev + Duration::from_micros(40_500));
        assert_eq!(d.duration_since(step), Duration::from_micros(10_500));
        // A previous command longer ago than the cap: no wait at all.
        let long_ago = step - Duration::from_millis(100);
        assert_eq!(c.deadline(step, Some(long_ago)), step);
    }
}
