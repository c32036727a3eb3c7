//! What a run measured: the event counts the phases increment, the samples
//! the timing figures come from ([`Metrics`]), and the [`RunSummary`] built
//! from them in one place ([`Metrics::summary`]). A new counter is one
//! field of [`RunCounts`].

use std::fmt;
use std::time::Duration;

use super::ForceCalibration;
use super::HorizonMiss;
use super::StopReason;
use crate::protocol::NUM_JOINTS;
use crate::transport::LinkStats;

/// Event counts of a run; each phase increments its own, and the summary
/// carries them as they are.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunCounts {
    /// Control steps run.
    pub steps: u64,
    /// Position commands sent during the loop (open commands excluded).
    pub commands_sent: u64,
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
    /// Steps whose own inference was not in by the deadline.
    pub deadline_misses: u64,
    /// Steps for which no chunk covered the step (the previous command was
    /// held).
    pub empty_ensemble_steps: u64,
    /// Chunks that arrived with every entry in the past (the policy was
    /// slower than its horizon; nothing from them was used).
    pub stale_chunks: u64,
    /// Job-control stops (Ctrl-Z): the hand was opened, then the process
    /// stopped.
    pub suspensions: u64,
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
    /// Steps written to the recording.
    pub recorded_steps: u64,
    /// Recording write errors (the first one stops the recording).
    pub record_errors: u64,
    /// Steps not recorded because the recording thread was behind.
    pub record_dropped: u64,
    /// Inferences that failed (engine error, non-finite or misshapen
    /// chunk); nothing from them was sent.
    pub inference_failures: u64,
    /// Frames that failed to load or decode (skipped).
    pub frames_failed: u64,
    /// Steps that had no new frame in time and kept the previous one (or,
    /// before any frame, ran no inference).
    pub frames_reused: u64,
    /// Replies without touch data (not used as proprioception).
    pub replies_without_touch: u64,
}

/// What a run did: built by [`Metrics::summary`].
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Why it ended.
    pub stop_reason: StopReason,
    /// Wall time of the loop (calibration excluded).
    pub duration: Duration,
    /// The event counts.
    pub counts: RunCounts,
    /// `counts.commands_sent / duration`.
    pub command_rate_hz: f64,
    /// Shortest interval between consecutive commands, ms.
    pub command_interval_min_ms: f64,
    /// Longest interval between consecutive commands, ms.
    pub command_interval_max_ms: f64,
    /// 99th percentile of how late a step started after its tick, ms.
    pub tick_late_p99_ms: f64,
    /// Median inference time, ms (NaN if none).
    pub infer_p50_ms: f64,
    /// 99th percentile inference time, ms.
    pub infer_p99_ms: f64,
    /// Longest inference, ms.
    pub infer_max_ms: f64,
    /// Median age of the observation behind each command (its frame's
    /// capture → the command sent), ms (NaN if none).
    pub obs_age_p50_ms: f64,
    /// 99th percentile of that age, ms.
    pub obs_age_p99_ms: f64,
    /// Time from the last periodic command to the run's first open
    /// command, ms (also counted in the interval figures).
    pub stop_gap_ms: Option<f64>,
    /// The last time the policy was slower than its horizon, if it was.
    pub horizon_miss: Option<HorizonMiss>,
    /// What the command tick ran under (e.g. `SCHED_FIFO 40`).
    pub tick_priority: String,
    /// Whether a dead-man watchdog process watched the run.
    pub watchdog: bool,
    /// Link counters at the end.
    pub link: LinkStats,
    /// Calibration offsets (raw counts) and the replies they came from.
    pub calibration: ForceCalibration,
    /// The last command sent during the loop, degrees.
    pub last_command: Option<[f32; NUM_JOINTS]>,
    /// Whether the open command at the end was sent.
    pub opened_at_end: bool,
    /// The policy's device.
    pub device: String,
}

/// What the phases measure during a run; [`Metrics::summary`] turns it
/// into the [`RunSummary`].
#[derive(Debug)]
pub(super) struct Metrics {
    /// The event counts.
    pub counts: RunCounts,
    /// Wall time of the loop so far.
    pub duration: Duration,
    /// Intervals between consecutive commands, ms.
    pub intervals_ms: Samples,
    /// How late each step started after its tick, ms.
    pub late_ms: Samples,
    /// Every inference's time, ms.
    pub infer_ms: Samples,
    /// Inference times since the last status line, ms.
    pub window_infer_ms: Vec<f64>,
    /// Commands sent since the last status line.
    pub window_commands: u64,
    /// Failed inferences in a row.
    pub failures_in_a_row: u32,
    /// The last command sent, degrees.
    pub last_command: Option<[f32; NUM_JOINTS]>,
    /// Link counters, taken at the end.
    pub link: LinkStats,
    /// Whether the hand was commanded open at the end.
    pub opened_at_end: bool,
    /// The policy's device.
    pub device: String,
    /// The force calibration of the run.
    pub calibration: ForceCalibration,
    /// Observation ages of the commands, ms.
    pub obs_age_ms: Samples,
    /// Observation ages since the last status line, ms.
    pub window_obs_age_ms: Vec<f64>,
    /// Last periodic command → first open command, ms.
    pub stop_gap_ms: Option<f64>,
    /// The newest chunk arrived past its horizon (cleared by one in time).
    pub behind_horizon: Option<HorizonMiss>,
    /// The last horizon miss of the run.
    pub last_horizon_miss: Option<HorizonMiss>,
    /// What the command tick runs under.
    pub tick_priority: String,
    /// Whether a watchdog watches the run.
    pub watchdog: bool,
}

impl Metrics {
    /// Nothing measured yet, for a run on `device` with `calibration`.
    pub fn new(device: String, calibration: ForceCalibration) -> Self {
        Metrics {
            counts: RunCounts::default(),
            duration: Duration::ZERO,
            intervals_ms: Samples::new(),
            late_ms: Samples::new(),
            infer_ms: Samples::new(),
            window_infer_ms: Vec::new(),
            window_commands: 0,
            failures_in_a_row: 0,
            last_command: None,
            link: LinkStats::default(),
            opened_at_end: false,
            device,
            calibration,
            obs_age_ms: Samples::new(),
            window_obs_age_ms: Vec::new(),
            stop_gap_ms: None,
            behind_horizon: None,
            last_horizon_miss: None,
            tick_priority: "normal".into(),
            watchdog: false,
        }
    }

    /// The summary of what was measured, for a run that ended for
    /// `stop_reason`: the one place a summary is built.
    pub fn summary(&self, stop_reason: StopReason) -> RunSummary {
        RunSummary {
            stop_reason,
            duration: self.duration,
            counts: self.counts,
            command_rate_hz: if self.duration > Duration::ZERO {
                self.counts.commands_sent as f64 / self.duration.as_secs_f64()
            } else {
                0.0
            },
            command_interval_min_ms: self.intervals_ms.min(),
            command_interval_max_ms: self.intervals_ms.max(),
            tick_late_p99_ms: self.late_ms.percentile(0.99),
            infer_p50_ms: self.infer_ms.percentile(0.5),
            infer_p99_ms: self.infer_ms.percentile(0.99),
            infer_max_ms: self.infer_ms.max(),
            obs_age_p50_ms: self.obs_age_ms.percentile(0.5),
            obs_age_p99_ms: self.obs_age_ms.percentile(0.99),
            stop_gap_ms: self.stop_gap_ms,
            horizon_miss: self.last_horizon_miss,
            tick_priority: self.tick_priority.clone(),
            watchdog: self.watchdog,
            link: self.link,
            calibration: self.calibration.clone(),
            last_command: self.last_command,
            opened_at_end: self.opened_at_end,
            device: self.device.clone(),
        }
    }
}

/// Samples kept for a run's percentiles; a run of 30 days at 200 Hz would
/// otherwise keep half a billion per figure.
const RESERVOIR: usize = 1 << 16;

/// A run's timing samples in bounded memory: the exact count, minimum and
/// maximum, and a uniform sample of at most [`RESERVOIR`] values for the
/// percentiles (all of them while fewer came). The room is reserved at the
/// start, so pushing from the tick never allocates.
#[derive(Debug, Clone)]
pub(super) struct Samples {
    kept: Vec<f64>,
    seen: u64,
    min: f64,
    max: f64,
    rng: u64,
}

impl Samples {
    /// No samples yet.
    pub fn new() -> Self {
        Samples {
            kept: Vec::with_capacity(RESERVOIR),
            seen: 0,
            min: f64::NAN,
            max: f64::NAN,
            rng: 0x9E37_79B9_7F4A_7C15,
        }
    }

    /// Adds one sample (reservoir sampling, algorithm R).
    pub fn push(&mut self, v: f64) {
        self.seen += 1;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        if self.kept.len() < RESERVOIR {
            self.kept.push(v);
            return;
        }
        // xorshift64: a deterministic, allocation-free choice.
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        let j = self.rng % self.seen;
        if (j as usize) < RESERVOIR {
            self.kept[j as usize] = v;
        }
    }

    /// Smallest sample (NaN if none).
    pub fn min(&self) -> f64 {
        self.min
    }

    /// Largest sample (NaN if none).
    pub fn max(&self) -> f64 {
        self.max
    }

    /// Percentile `q` (0..1) of the kept samples, NaN if none.
    pub fn percentile(&self, q: f64) -> f64 {
        let mut v = self.kept.clone();
        percentile(&mut v, q)
    }
}

/// Percentile `q` (0..1) of `values` (sorted here), NaN when empty.
pub(super) fn percentile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let idx = ((values.len() - 1) as f64 * q).round() as usize;
    values[idx.min(values.len() - 1)]
}

impl fmt::Display for RunSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.counts;
        writeln!(
            f,
            "run ended ({}) after {} steps in {:.2} s on {}",
            self.stop_reason,
            c.steps,
            self.duration.as_secs_f64(),
            self.device
        )?;
        writeln!(
            f,
            "  commands: {} sent, {:.2} Hz, interval {:.1}..{:.1} ms, tick late p99 {:.2} ms, {} overruns",
            c.commands_sent,
            self.command_rate_hz,
            self.command_interval_min_ms,
            self.command_interval_max_ms,
            self.tick_late_p99_ms,
            c.overruns
        )?;
        writeln!(
            f,
            "  inference: {} done, {} failed, {} skipped, p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms, {} deadline misses, {} steps with an empty ensemble",
            c.inferences,
            c.inference_failures,
            c.inferences_skipped,
            self.infer_p50_ms,
            self.infer_p99_ms,
            self.infer_max_ms,
            c.deadline_misses,
            c.empty_ensemble_steps
        )?;
        writeln!(
            f,
            "  latency: observation age at the command p50 {:.1} ms, p99 {:.1} ms; last command → open {}",
            self.obs_age_p50_ms,
            self.obs_age_p99_ms,
            self.stop_gap_ms
                .map_or_else(|| "n/a".to_string(), |g| format!("{g:.1} ms"))
        )?;
        if let Some(h) = &self.horizon_miss {
            writeln!(
                f,
                "  POLICY TOO SLOW: {h}; {} chunks arrived with every entry in the past",
                c.stale_chunks
            )?;
        }
        writeln!(
            f,
            "  scheduling: tick {}, watchdog {}, {} job-control stops",
            self.tick_priority,
            if self.watchdog { "armed" } else { "off" },
            c.suspensions
        )?;
        writeln!(
            f,
            "  frames: {} failed (skipped), {} steps kept the previous frame",
            c.frames_failed, c.frames_reused
        )?;
        writeln!(
            f,
            "  safety: {} steps clamped, {} rate-limited",
            c.clamped_steps, c.rate_limited_steps
        )?;
        writeln!(
            f,
            "  link: {} replies ({} without touch data), {} stale steps, {} losses, {} steps without link, {}/{} reconnects, {} bad checksums",
            c.replies,
            c.replies_without_touch,
            c.stale_proprio_steps,
            c.link_losses,
            c.steps_without_link,
            c.reconnects,
            c.reconnect_attempts,
            self.link.decoder.bad_checksum
        )?;
        write!(
            f,
            "  hand {} at the end; {} steps recorded, {} record errors, {} steps not recorded (queue full)",
            if self.opened_at_end {
                "commanded open"
            } else {
                "NOT commanded open"
            },
            c.recorded_steps,
            c.record_errors,
            c.record_dropped
        )
    }
}

#[cfg(test)]
mod sample_tests {
    use super::*;

    #[test]
    fn samples_stay_bounded_and_keep_exact_extremes() {
        let mut s = Samples::new();
        assert!(s.min().is_nan() && s.percentile(0.5).is_nan());
        let n = 3 * RESERVOIR as u64;
        for i in 0..n {
            s.push(i as f64);
        }
        assert_eq!(s.kept.len(), RESERVOIR);
        assert_eq!(s.kept.capacity(), RESERVOIR, "never grew");
        assert_eq!((s.min(), s.max()), (0.0, (n - 1) as f64));
        // A uniform sample: the median within 2 % of the true one.
        let med = s.percentile(0.5);
        let true_med = (n / 2) as f64;
        assert!(
            (med - true_med).abs() < 0.02 * n as f64,
            "{med} vs {true_med}"
        );
    }

    #[test]
    fn few_samples_give_exact_percentiles() {
        let mut s = Samples::new();
        for v in [5.0, 1.0, 3.0] {
            s.push(v);
        }
        assert_eq!(s.percentile(0.5), 3.0);
        assert_eq!((s.min(), s.max()), (1.0, 5.0));
    }
}
