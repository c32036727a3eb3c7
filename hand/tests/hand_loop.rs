//! The control loop end to end over a real pseudo-terminal against the
//! simulated hand, and its fault cases. Rates are asserted with generous
//! bounds: CI is a loaded 2-core machine.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use autograsp_engine::{Actions, EngineError, Policy, PolicyInput, Trace};
use autograsp_hand::control::{
    ControlConfig, ControlError, ControlLoop, FsStorage, RecordStorage, RunSummary, StatusLine,
    StopFlag, StopReason,
};
use autograsp_hand::protocol::{JOINT_RANGES_DEG, NUM_JOINTS, ReplyVariant};
use autograsp_hand::scene::{DirectoryFrames, FrameSource, SceneError, SyntheticScene};
use autograsp_hand::sim::{Faults, SimConfig, SimHand, SimSnapshot, VirtualObject};
use autograsp_hand::transport::{SerialConfig, SerialLink};
use autograsp_loaders::ModelConfig;

/// Small frames, the paper's p = 30 and k = 20.
fn model() -> ModelConfig {
    ModelConfig {
        history: 30,
        chunk: 20,
        ..ModelConfig::tiny()
    }
}

/// A stand-in policy: checks its inputs, optionally sleeps, and predicts
/// a grasp that closes every finger toward `close_deg` from where the hand
/// is (so it reacts to the replies), or out-of-range values.
struct TestPolicy {
    cfg: ModelConfig,
    sleep: Duration,
    close_deg: f32,
    calls: Arc<AtomicU64>,
    fail_after: Option<u64>,
    /// Every odd call fails with an engine error.
    fail_odd: bool,
    /// Every odd call returns a chunk with a NaN in it.
    nan_odd: bool,
}

impl TestPolicy {
    fn new(close_deg: f32) -> Self {
        TestPolicy {
            cfg: model(),
            sleep: Duration::ZERO,
            close_deg,
            calls: Arc::new(AtomicU64::new(0)),
            fail_after: None,
            fail_odd: false,
            nan_odd: false,
        }
    }
}

impl Policy for TestPolicy {
    fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    fn device(&self) -> String {
        "test".into()
    }
    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        input.validate(&self.cfg)?;
        let n = self.calls.fetch_add(1, Ordering::SeqCst);
        if self.fail_after.is_some_and(|f| n >= f) || (self.fail_odd && n % 2 == 1) {
            return Err(EngineError::Gpu("injected failure".into()));
        }
        std::thread::sleep(self.sleep);
        let width = self.cfg.joints + self.cfg.forces;
        let newest = &input.proprio[input.proprio.len() - width..];
        let k = self.cfg.chunk;
        let mut values = Vec::with_capacity(k * NUM_JOINTS);
        for i in 0..k {
            for (j, at) in newest.iter().take(NUM_JOINTS).enumerate() {
                let sign = if j == 5 { -1.0 } else { 1.0 };
                let from = at * sign;
                let v = from + (self.close_deg - from) * (i + 1) as f32 / k as f32;
                values.push(v * sign);
            }
        }
        if self.nan_odd && n % 2 == 1 {
            values[3] = f32::NAN;
        }
        Ok(Actions {
            chunk: k,
            joints: NUM_JOINTS,
            values,
        })
    }
    fn infer_traced(&mut self, _input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        Err(EngineError::DeviceUnavailable("not traced".into()))
    }
}

struct Run {
    result: Result<RunSummary, ControlError>,
    sim: SimSnapshot,
    statuses: Vec<StatusLine>,
}

fn run_loop(
    sim: SimHand,
    policy: TestPolicy,
    config: ControlConfig,
    during: impl FnOnce(&SimHand, &StopFlag) + Send,
) -> Run {
    let m = policy.cfg.clone();
    let scene = SyntheticScene::new(m.image_width, m.image_height, config.hz);
    run_loop_with(sim, policy, config, Box::new(scene), during)
}

fn run_loop_with(
    sim: SimHand,
    policy: TestPolicy,
    config: ControlConfig,
    frames: Box<dyn FrameSource>,
    during: impl FnOnce(&SimHand, &StopFlag) + Send,
) -> Run {
    let path = sim.path().to_string_lossy().into_owned();
    let mut link = SerialLink::open(SerialConfig::new(path)).expect("open pty");
    let stop = StopFlag::new();
    let mut statuses = Vec::new();
    let result = std::thread::scope(|s| {
        s.spawn(|| during(&sim, &stop));
        ControlLoop::new(config, Box::new(policy), &mut link, frames)
            .with_stop_flag(stop.clone())
            .on_status(|l| statuses.push(l.clone()))
            .run()
    });
    std::thread::sleep(Duration::from_millis(50));
    let sim = sim.shutdown().expect("sim shutdown");
    Run {
        result,
        sim,
        statuses,
    }
}

fn config(duration_ms: u64) -> ControlConfig {
    ControlConfig {
        duration: Some(Duration::from_millis(duration_ms)),
        status_interval: Duration::from_millis(500),
        ..ControlConfig::default()
    }
}

fn assert_rate(s: &RunSummary, hz: f64) {
    assert!(
        s.command_rate_hz > 0.7 * hz && s.command_rate_hz < 1.1 * hz,
        "command rate {:.1} Hz, wanted about {hz}",
        s.command_rate_hz
    );
}

fn assert_in_range(cmd: &[f32; NUM_JOINTS]) {
    for (j, v) in cmd.iter().enumerate() {
        let (lo, hi) = JOINT_RANGES_DEG[j];
        assert!(
            *v >= lo - 1e-3 && *v <= hi + 1e-3,
            "joint {j} commanded {v}"
        );
    }
}

/// Every frame the loop sent was valid, and the last one opened the hand.
fn assert_valid_and_opened(sim: &SimSnapshot) {
    assert_eq!(sim.bad_checksums, 0, "the loop sent a bad frame");
    assert_eq!(sim.unknown_frames, 0);
    assert_eq!(sim.wrong_address, 0);
    let last = sim
        .last_command
        .and_then(|c| c.position_targets_deg())
        .expect("a position command");
    assert_eq!(
        last, [0.0; NUM_JOINTS],
        "hand not commanded open at the end"
    );
}

fn read_lines(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("steps.jsonl")).expect("steps.jsonl");
    text.lines()
        .map(|l| serde_json::from_str(l).expect("a complete JSON line"))
        .collect()
}

#[test]
fn end_to_end_with_recording() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig {
        object: Some(VirtualObject { size_mm: 60.0 }),
        touch_offset: 25,
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(2000)
    };
    let run = run_loop(sim, TestPolicy::new(80.0), cfg, |_, _| {});
    let s = run.result.expect("run");
    assert_eq!(s.stop_reason, StopReason::Duration);
    assert!(
        (45..=62).contains(&s.counts.steps),
        "{} steps in 2 s",
        s.counts.steps
    );
    assert_rate(&s, 30.0);
    assert!(s.command_interval_max_ms < 120.0, "{s}");
    assert_eq!(s.counts.commands_sent, s.counts.steps);
    assert!(s.counts.inferences >= s.counts.steps * 8 / 10, "{s}");
    assert!(s.counts.deadline_misses <= s.counts.steps / 5, "{s}");
    assert_eq!(s.counts.link_losses, 0);
    assert!(s.opened_at_end);
    assert_eq!(s.link.decoder.bad_checksum, 0);
    // Calibration removed the sensors' drift.
    assert!(s.calibration.samples >= 5);
    assert!(s.calibration.offsets.iter().all(|o| (o - 25.0).abs() < 0.5));
    assert_valid_and_opened(&run.sim);
    assert!(run.sim.control_frames >= s.counts.commands_sent);
    assert!(!run.statuses.is_empty(), "status lines");
    assert!(run.statuses.iter().all(|l| l.link.to_string() == "up"));

    // The recording: one line per step, every frame there, and the loop
    // reacting to the replies: fingers close to the object (contact at
    // 50°) and the calibrated forces rise from 0.
    let lines = read_lines(&rec);
    assert_eq!(lines.len() as u64, s.counts.steps);
    assert_eq!(s.counts.recorded_steps, s.counts.steps);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["format"], "autograsp-recording");
    assert_eq!(meta["history"], 30);
    assert_eq!(meta["image_width"], 80);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["step"], i as u64);
        let frame = rec.join(l["frame"].as_str().unwrap());
        let img = image::open(&frame).expect("frame PNG").to_rgb8();
        assert_eq!((img.width(), img.height()), (80, 64));
        assert_eq!(l["proprio"].as_array().unwrap().len(), 36);
        let cmd = l["command"].as_array().expect("command sent");
        assert_eq!(cmd.len(), 6);
    }
    let chunks = lines.iter().filter(|l| !l["chunk"].is_null()).count();
    assert!(chunks as u64 >= s.counts.inferences.saturating_sub(2));
    let first_chunk = lines.iter().find(|l| !l["chunk"].is_null()).unwrap();
    assert_eq!(first_chunk["chunk"]["values"].as_array().unwrap().len(), 20);
    let first = &lines[0]["proprio"];
    assert!(
        first[6].as_f64().unwrap().abs() < 1e-6,
        "calibrated force 0 when open"
    );
    let last = &lines.last().unwrap()["proprio"];
    assert!(
        (last[0].as_f64().unwrap() - 50.0).abs() < 1.0,
        "index at the object: {last}"
    );
    assert!(
        last[6].as_f64().unwrap() > 100.0,
        "force on contact: {last}"
    );
    assert!(
        std::fs::read_dir(rec.join("frames")).unwrap().all(|e| !e
            .unwrap()
            .path()
            .to_string_lossy()
            .ends_with(".tmp"))
    );
}

#[test]
fn garbage_and_corrupted_replies() {
    let sim = SimHand::spawn(SimConfig {
        faults: Faults {
            garbage_prob: 0.5,
            corrupt_reply_prob: 0.2,
            ..Faults::default()
        },
        ..SimConfig::default()
    })
    .unwrap();
    let run = run_loop(sim, TestPolicy::new(40.0), config(1500), |_, _| {});
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert_eq!(s.counts.link_losses, 0, "{s}");
    assert!(run.sim.garbage_bursts > 5 && run.sim.replies_corrupted > 2);
    let d = s.link.decoder;
    assert!(d.bad_checksum + d.bad_escape + d.short_skipped > 0, "{d:?}");
    assert!(s.counts.stale_proprio_steps > 0);
    assert_valid_and_opened(&run.sim);
}

#[test]
fn dropped_replies() {
    let sim = SimHand::spawn(SimConfig {
        faults: Faults {
            drop_reply_prob: 0.5,
            ..Faults::default()
        },
        ..SimConfig::default()
    })
    .unwrap();
    let run = run_loop(sim, TestPolicy::new(40.0), config(1500), |_, _| {});
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert!(s.counts.stale_proprio_steps > s.counts.steps / 5, "{s}");
    assert!(run.sim.replies_dropped > 5);
    assert_valid_and_opened(&run.sim);
}

#[test]
fn stalled_hand() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop(sim, TestPolicy::new(60.0), config(1500), |sim, _| {
        std::thread::sleep(Duration::from_millis(300));
        sim.set_faults(Faults {
            stalled: [true, true, false, false, false, false],
            ..Faults::default()
        })
        .unwrap();
    });
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert_in_range(&s.last_command.unwrap());
    // The stalled joints stopped early; the others closed further.
    assert!(
        run.sim.positions_deg[0] < run.sim.positions_deg[2] - 5.0 || run.sim.positions_deg[2] < 1.0
    );
    assert_eq!(s.counts.link_losses, 0);
    assert_valid_and_opened(&run.sim);
}

#[test]
fn disconnect_then_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let sim = SimHand::spawn(SimConfig {
        link_path: Some(dir.path().join("hand")),
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        retry_interval: Duration::from_millis(100),
        ..config(2500)
    };
    let run = run_loop(sim, TestPolicy::new(40.0), cfg, |sim, _| {
        std::thread::sleep(Duration::from_millis(700));
        sim.disconnect(Some(Duration::from_millis(500)));
    });
    let s = run.result.expect("run");
    assert!(s.counts.link_losses >= 1, "{s}");
    assert!(
        s.counts.reconnects >= 1 && s.counts.reconnect_attempts >= s.counts.reconnects,
        "{s}"
    );
    assert!(s.counts.steps_without_link >= 5, "{s}");
    // Commanding resumed after the reconnect.
    assert!(s.counts.commands_sent + s.counts.steps_without_link >= s.counts.steps - 2);
    assert!(run.sim.ptys_opened == 2 && run.sim.connected);
    assert!(run.sim.control_frames > 5);
    assert!(s.opened_at_end);
    assert_valid_and_opened(&run.sim);
}

#[test]
fn disconnect_for_good() {
    // Through a symlink: the bare pty number may be reused by another pty.
    let dir = tempfile::tempdir().unwrap();
    let sim = SimHand::spawn(SimConfig {
        link_path: Some(dir.path().join("hand")),
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        retry_interval: Duration::from_millis(100),
        ..config(1500)
    };
    let run = run_loop(sim, TestPolicy::new(40.0), cfg, |sim, _| {
        std::thread::sleep(Duration::from_millis(500));
        sim.disconnect(None);
    });
    let s = run.result.expect("the loop survives a lost hand");
    assert_eq!(s.stop_reason, StopReason::Duration);
    assert_eq!(s.counts.link_losses, 1, "{s}");
    assert_eq!(s.counts.reconnects, 0);
    assert!(s.counts.reconnect_attempts >= 3, "{s}");
    assert!(s.counts.steps_without_link > 10);
    assert!(!s.opened_at_end, "nothing to open through");
    assert!(!run.sim.connected);
}

#[test]
fn slow_inference_keeps_the_command_rate() {
    let mut policy = TestPolicy::new(150.0); // asks for more than the range
    policy.sleep = Duration::from_millis(100);
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(2000)
    };
    let run = run_loop(sim, policy, cfg, |_, _| {});
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert!(s.counts.deadline_misses >= s.counts.steps / 2, "{s}");
    assert!(s.counts.inferences <= s.counts.steps / 2, "{s}");
    assert!(s.counts.inferences >= 5);
    assert!(s.counts.inferences_skipped > 0);
    assert!(s.infer_p50_ms >= 95.0, "{s}");
    assert!(s.counts.clamped_steps > 0, "{s}");
    assert!(s.counts.rate_limited_steps > 0, "{s}");
    // Every command in range and within the rate limit (300°/s at 30 Hz).
    let lines = read_lines(&rec);
    let mut prev: Option<Vec<f64>> = None;
    for l in &lines {
        let c: Vec<f64> = l["command"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let arr: [f32; 6] = std::array::from_fn(|j| c[j] as f32);
        assert_in_range(&arr);
        if let Some(p) = &prev {
            for j in 0..6 {
                assert!((c[j] - p[j]).abs() <= 10.0 + 1e-3, "step too large");
            }
        }
        prev = Some(c);
    }
    assert!(
        lines.iter().filter(|l| l["deadline_miss"] == true).count() as u64
            == s.counts.deadline_misses
    );
    assert_valid_and_opened(&run.sim);
}

#[test]
fn policy_slower_than_its_horizon_is_a_reported_state_and_the_hand_holds() {
    // k = 5 at 30 Hz is a 167 ms horizon; the policy takes 300 ms, so every
    // chunk arrives with all its entries in the past.
    let mut policy = TestPolicy::new(60.0);
    policy.cfg.chunk = 5;
    policy.sleep = Duration::from_millis(300);
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(2500)
    };
    let run = run_loop(sim, policy, cfg, |_, _| {});
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    // Reported: every chunk was stale, the summary names the state.
    assert!(s.counts.inferences >= 3, "{s}");
    assert_eq!(s.counts.stale_chunks, s.counts.inferences, "{s}");
    let miss = s.horizon_miss.expect("the horizon miss is reported");
    assert_eq!(miss.chunk, 5);
    assert!(miss.late_steps >= 5 && miss.infer_ms >= 290.0, "{miss:?}");
    assert!(s.to_string().contains("POLICY TOO SLOW"), "{s}");
    assert!(
        run.statuses
            .iter()
            .any(|l| l.behind_horizon.is_some() && l.to_string().contains("the hand holds")),
        "no status line says so"
    );
    // The hand holds: no stale target is replayed, it stays where it was
    // (open) at every step.
    assert_eq!(s.counts.empty_ensemble_steps, s.counts.steps, "{s}");
    let last = s.last_command.unwrap();
    assert!(last.iter().all(|v| v.abs() < 0.5), "moved: {last:?}");
    // Recorded: the steps after the first stale chunk are marked.
    let lines = read_lines(&rec);
    let marked = lines.iter().filter(|l| l["behind_horizon"] == true).count();
    assert!(
        marked > lines.len() / 2,
        "{marked} of {} marked",
        lines.len()
    );
    assert_valid_and_opened(&run.sim);
}

#[test]
fn stop_flag_opens_the_hand() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let t0 = Instant::now();
    let run = run_loop(sim, TestPolicy::new(70.0), config(10_000), |_, stop| {
        std::thread::sleep(Duration::from_millis(600));
        stop.stop();
    });
    let s = run.result.expect("run");
    assert_eq!(s.stop_reason, StopReason::Interrupted);
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert!(s.opened_at_end);
    assert_valid_and_opened(&run.sim);
}

#[test]
fn fatal_policy_error_opens_the_hand() {
    let mut policy = TestPolicy::new(70.0);
    policy.fail_after = Some(10);
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop(sim, policy, config(10_000), |_, _| {});
    match run.result {
        Err(ControlError::Aborted { error, summary }) => {
            // Failures are failed steps until too many come in a row.
            match &*error {
                ControlError::InferenceFailures { count, last } => {
                    assert_eq!(*count, 30);
                    assert!(matches!(**last, ControlError::Inference(_)), "{last}");
                }
                other => panic!("expected InferenceFailures, got {other}"),
            }
            assert_eq!(summary.counts.inference_failures, 30);
            assert_eq!(summary.stop_reason, StopReason::Fatal);
            assert!(summary.opened_at_end);
            assert!(summary.counts.steps >= 39);
        }
        other => panic!("expected an abort, got {other:?}"),
    }
    assert_valid_and_opened(&run.sim);
}

#[test]
fn silent_hand_fails_calibration() {
    let sim = SimHand::spawn(SimConfig {
        faults: Faults {
            drop_reply_prob: 1.0,
            ..Faults::default()
        },
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        calibration_timeout: Duration::from_millis(400),
        ..config(1000)
    };
    let run = run_loop(sim, TestPolicy::new(40.0), cfg, |_, _| {});
    assert!(
        matches!(run.result, Err(ControlError::NoHand { .. })),
        "{:?}",
        run.result
    );
}

#[test]
fn mismatched_frames_are_rejected() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let path = sim.path().to_string_lossy().into_owned();
    let mut link = SerialLink::open(SerialConfig::new(path)).unwrap();
    let scene = SyntheticScene::new(32, 32, 30.0);
    let err = ControlLoop::new(
        config(100),
        Box::new(TestPolicy::new(0.0)),
        &mut link,
        Box::new(scene),
    )
    .run()
    .unwrap_err();
    assert!(matches!(err, ControlError::ModelMismatch(_)), "{err}");
}

#[test]
fn inference_errors_are_failed_steps_and_control_goes_on() {
    let mut policy = TestPolicy::new(60.0);
    policy.fail_odd = true;
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop(sim, policy, config(1500), |_, _| {});
    let s = run.result.expect("failed inferences do not end the run");
    assert_eq!(s.stop_reason, StopReason::Duration);
    assert!(s.counts.inference_failures > 0, "{s}");
    assert!(s.counts.inferences > 0, "{s}");
    assert_eq!(
        s.counts.commands_sent, s.counts.steps,
        "every step still commanded"
    );
    assert_valid_and_opened(&run.sim);
}

#[test]
fn non_finite_actions_are_failed_steps() {
    let mut policy = TestPolicy::new(60.0);
    policy.nan_odd = true;
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(1500)
    };
    let run = run_loop(sim, policy, cfg, |_, _| {});
    let s = run.result.expect("run");
    assert!(s.counts.inference_failures > 0, "{s}");
    assert!(s.counts.inferences > 0, "{s}");
    // No recorded chunk holds a NaN (serde writes it as null) and every
    // command is a finite number.
    for l in read_lines(&rec) {
        if let Some(values) = l["chunk"]["values"].as_array() {
            for row in values {
                assert!(row.as_array().unwrap().iter().all(|v| v.is_f64()), "{l}");
            }
        }
        if let Some(c) = l["command"].as_array() {
            assert!(c.iter().all(|v| v.as_f64().is_some_and(f64::is_finite)));
        }
    }
    assert_valid_and_opened(&run.sim);
}

#[test]
fn a_hand_without_touch_data_is_refused_at_calibration() {
    let sim = SimHand::spawn(SimConfig {
        faults: Faults {
            force_variant: Some(ReplyVariant::V3),
            ..Faults::default()
        },
        ..SimConfig::default()
    })
    .unwrap();
    let run = run_loop(sim, TestPolicy::new(60.0), config(1000), |_, _| {});
    match run.result {
        Err(ControlError::NoTouchData { variant, .. }) => assert_eq!(variant, ReplyVariant::V3),
        other => panic!("expected NoTouchData, got {other:?}"),
    }
    assert_valid_and_opened(&run.sim);
}

#[test]
fn replies_without_touch_once_running_are_counted_not_zeros() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig {
        object: Some(VirtualObject { size_mm: 60.0 }),
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(2500)
    };
    let run = run_loop(sim, TestPolicy::new(80.0), cfg, |sim, _| {
        // Wait until the fingers press on the object (forces > 0), then
        // make the hand answer V3 for a while.
        let t0 = Instant::now();
        while sim.snapshot().touch.iter().all(|t| *t == 0) && t0.elapsed() < Duration::from_secs(2)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        sim.set_faults(Faults {
            force_variant: Some(ReplyVariant::V3),
            ..Faults::default()
        })
        .unwrap();
        std::thread::sleep(Duration::from_millis(400));
        sim.set_faults(Faults::default()).unwrap();
    });
    let s = run.result.expect("run");
    assert!(s.counts.replies_without_touch > 0, "{s}");
    assert!(
        s.counts.stale_proprio_steps >= s.counts.replies_without_touch,
        "{s}"
    );
    // While the hand pressed on the object no step saw forces drop to 0
    // because of a reply without touch data.
    let lines = read_lines(&rec);
    let pressed: Vec<_> = lines
        .iter()
        .skip_while(|l| l["proprio"][6].as_f64().unwrap() <= 100.0)
        .collect();
    assert!(!pressed.is_empty());
    assert!(
        pressed
            .iter()
            .all(|l| l["proprio"][6].as_f64().unwrap() > 0.0),
        "a force read as 0"
    );
    assert_valid_and_opened(&run.sim);
}

/// A frame source that blocks at frame 10 until the test releases it.
struct StallingFrames {
    scene: SyntheticScene,
    stalled: std::sync::mpsc::Sender<()>,
    release: std::sync::mpsc::Receiver<()>,
}

impl FrameSource for StallingFrames {
    fn size(&self) -> (usize, usize) {
        self.scene.size()
    }
    fn next_frame(
        &mut self,
        step: u64,
        t: Duration,
    ) -> Result<Option<autograsp_loaders::RgbFrame>, SceneError> {
        if step == 10 {
            let _ = self.stalled.send(());
            let _ = self.release.recv();
        }
        self.scene.next_frame(step, t)
    }
}

#[test]
fn a_stalled_frame_source_does_not_stop_the_commands() {
    let (stalled_tx, stalled_rx) = std::sync::mpsc::channel();
    let (release_tx, release_rx) = std::sync::mpsc::channel();
    let m = model();
    let frames = StallingFrames {
        scene: SyntheticScene::new(m.image_width, m.image_height, 30.0),
        stalled: stalled_tx,
        release: release_rx,
    };
    let counts = std::sync::Mutex::new(None);
    let counts_ref = &counts;
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop_with(
        sim,
        TestPolicy::new(60.0),
        config(10_000),
        Box::new(frames),
        move |sim, stop| {
            stalled_rx.recv().expect("the source stalls");
            let before = sim.snapshot().control_frames;
            std::thread::sleep(Duration::from_millis(1500));
            let during = sim.snapshot().control_frames - before;
            *counts_ref.lock().unwrap() = Some(during);
            release_tx.send(()).unwrap();
            std::thread::sleep(Duration::from_millis(300));
            stop.stop();
        },
    );
    let s = run.result.expect("run");
    let during = counts.lock().unwrap().expect("measured");
    assert!(during > 0, "no command while the frame source was blocked");
    assert!(s.counts.frames_reused > 0, "{s}");
    assert_eq!(s.counts.commands_sent, s.counts.steps);
    assert_valid_and_opened(&run.sim);
}

/// A frame source whose first frame takes 1.5 s (a camera starting up).
struct SlowFirstFrame(SyntheticScene);

impl FrameSource for SlowFirstFrame {
    fn size(&self) -> (usize, usize) {
        self.0.size()
    }
    fn next_frame(
        &mut self,
        step: u64,
        t: Duration,
    ) -> Result<Option<autograsp_loaders::RgbFrame>, SceneError> {
        if step == 0 {
            std::thread::sleep(Duration::from_millis(1500));
        }
        self.0.next_frame(step, t)
    }
}

#[test]
fn a_slow_first_frame_does_not_pause_the_command_stream_after_calibration() {
    let m = model();
    let frames = SlowFirstFrame(SyntheticScene::new(m.image_width, m.image_height, 30.0));
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop_with(
        sim,
        TestPolicy::new(60.0),
        config(2500),
        Box::new(frames),
        |_, _| {},
    );
    let s = run.result.expect("run");
    eprintln!("{s}");
    // The calibration's last open command counts as step 0's previous
    // command: a wait for the first frame after it would show here (it was
    // 1.5 s minus the calibration: the link's lost-link window passed and
    // the hand's 300 ms keep-alive too).
    assert_eq!(s.counts.link_losses, 0, "{s}");
    assert_eq!(s.counts.steps_without_link, 0, "{s}");
    assert!(s.command_interval_max_ms < 200.0, "{s}");
    // The loop held until the frame came, then the policy acted.
    assert!(s.counts.frames_reused > 0, "{s}");
    assert!(s.counts.inferences > 0, "{s}");
    assert_valid_and_opened(&run.sim);
}

#[test]
fn a_corrupt_frame_is_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    for i in 0..12 {
        let path = dir.path().join(format!("{i:03}.png"));
        if i == 5 {
            std::fs::write(&path, b"\x89PNG\r\n\x1a\nthis is not a PNG").unwrap();
        } else {
            image::RgbImage::from_pixel(80, 64, image::Rgb([i as u8 * 10, 50, 50]))
                .save(&path)
                .unwrap();
        }
    }
    let frames = DirectoryFrames::open(dir.path(), 80, 64).unwrap();
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop_with(
        sim,
        TestPolicy::new(60.0),
        config(10_000),
        Box::new(frames),
        |_, _| {},
    );
    let s = run.result.expect("a corrupt frame does not abort the run");
    assert_eq!(s.stop_reason, StopReason::FramesExhausted);
    assert_eq!(s.counts.frames_failed, 1, "{s}");
    assert!(s.opened_at_end);
    assert_valid_and_opened(&run.sim);
}

/// Files whose writes fail with "no space left" once `left` bytes are used.
struct FullDisk {
    left: Arc<AtomicI64>,
}

struct FullDiskFile {
    inner: Box<dyn std::io::Write + Send>,
    left: Arc<AtomicI64>,
}

impl std::io::Write for FullDiskFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = buf.len() as i64;
        if self.left.fetch_sub(n, Ordering::SeqCst) < n {
            return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
        }
        self.inner.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl RecordStorage for FullDisk {
    fn create_new(&self, path: &Path) -> std::io::Result<Box<dyn std::io::Write + Send>> {
        let inner = FsStorage.create_new(path)?;
        Ok(Box::new(FullDiskFile {
            inner,
            left: Arc::clone(&self.left),
        }))
    }
}

#[test]
fn a_full_disk_stops_the_recording_and_control_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let path = sim.path().to_string_lossy().into_owned();
    let mut link = SerialLink::open(SerialConfig::new(path)).unwrap();
    let m = model();
    let scene = SyntheticScene::new(m.image_width, m.image_height, 30.0);
    let cfg = ControlConfig {
        record_dir: Some(rec.clone()),
        ..config(2000)
    };
    let s = ControlLoop::new(
        cfg,
        Box::new(TestPolicy::new(60.0)),
        &mut link,
        Box::new(scene),
    )
    .with_record_storage(Box::new(FullDisk {
        left: Arc::new(AtomicI64::new(40_000)),
    }))
    .run()
    .expect("a full disk does not abort the run");
    std::thread::sleep(Duration::from_millis(50));
    let snap = sim.shutdown().unwrap();
    assert_eq!(s.stop_reason, StopReason::Duration);
    assert_eq!(s.counts.record_errors, 1, "{s}");
    assert!(
        s.counts.recorded_steps > 0 && s.counts.recorded_steps < s.counts.steps,
        "{s}"
    );
    assert_eq!(s.counts.commands_sent, s.counts.steps, "control went on");
    assert!(s.opened_at_end);
    // What was written is consistent: every line names a complete frame.
    for l in read_lines(&rec) {
        let frame = rec.join(l["frame"].as_str().unwrap());
        image::open(&frame).expect("complete PNG");
    }
    assert_valid_and_opened(&snap);
}

#[test]
fn settings_out_of_range_are_errors() {
    for hz in [
        1.0,
        3.0,
        4.99,
        1e-300,
        0.0,
        -5.0,
        f64::NAN,
        f64::INFINITY,
        201.0,
    ] {
        let c = ControlConfig {
            hz,
            ..ControlConfig::default()
        };
        match c.validate() {
            Err(ControlError::Setting { name, .. }) => assert_eq!(name, "hz"),
            other => panic!("hz {hz}: {other:?}"),
        }
    }
    for m in [-0.01, f32::NAN, f32::INFINITY] {
        let c = ControlConfig {
            ensemble_m: m,
            ..ControlConfig::default()
        };
        assert!(
            matches!(
                c.validate(),
                Err(ControlError::Setting {
                    name: "ensemble_m",
                    ..
                })
            ),
            "m {m}"
        );
    }
    for d in [1e20, f64::NAN, -1.0, 0.0, f64::INFINITY] {
        assert!(
            autograsp_hand::control::run_duration("--duration", d).is_err(),
            "{d}"
        );
    }
    assert!(autograsp_hand::control::run_duration("--duration", 2.5).is_ok());
    let v3 = ControlConfig {
        reply_variant: ReplyVariant::V3,
        ..ControlConfig::default()
    };
    assert!(v3.validate().is_err());
    for hz in [5.0, 30.0, 200.0] {
        let c = ControlConfig {
            hz,
            ..ControlConfig::default()
        };
        c.validate().unwrap();
    }
}

#[test]
fn a_rate_below_the_keep_alive_does_not_succeed() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let cfg = ControlConfig {
        hz: 3.0,
        ..config(1000)
    };
    let run = run_loop(sim, TestPolicy::new(60.0), cfg, |_, _| {});
    assert!(
        matches!(run.result, Err(ControlError::Setting { name: "hz", .. })),
        "{:?}",
        run.result
    );
    assert_eq!(run.sim.control_frames, 0, "nothing was commanded");
}

#[test]
fn a_stop_during_calibration_ends_it() {
    let sim = SimHand::spawn(SimConfig {
        faults: Faults {
            drop_reply_prob: 1.0,
            ..Faults::default()
        },
        ..SimConfig::default()
    })
    .unwrap();
    let cfg = ControlConfig {
        hz: 5.0,
        calibration_timeout: Duration::from_secs(30),
        ..config(1000)
    };
    let run = run_loop(sim, TestPolicy::new(40.0), cfg, |_, stop| {
        std::thread::sleep(Duration::from_millis(300));
        stop.stop();
    });
    // A clean stop, not "no reply from the hand".
    match run.result {
        Err(ControlError::Stopped) => {}
        other => panic!("expected Stopped, got {other:?}"),
    }
}

/// Busy loops at normal priority on every core, for as long as `stop` is
/// not set.
fn busy_loops(stop: &std::sync::atomic::AtomicBool) -> Vec<std::thread::JoinHandle<()>> {
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    (0..cores * 2)
        .map(|_| {
            // SAFETY: the reference outlives the threads (joined below).
            let stop: &'static std::sync::atomic::AtomicBool = unsafe { &*(stop as *const _) };
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    std::hint::black_box(x);
                }
            })
        })
        .collect()
}

#[test]
fn the_command_stream_keeps_its_period_beside_busy_loops_on_every_core() {
    let hog_stop = std::sync::atomic::AtomicBool::new(false);
    let hogs = busy_loops(&hog_stop);
    let mut policy = TestPolicy::new(50.0);
    policy.sleep = Duration::from_millis(40);
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop(sim, policy, config(3000), |_, _| {});
    hog_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    let s = run.result.expect("run");
    eprintln!("{s}");
    // The stop's open command counts as an interval too.
    assert!(s.stop_gap_ms.is_some(), "{s}");
    if s.tick_priority.starts_with("SCHED_FIFO") {
        // The tick preempts the busy loops: a command every period.
        assert!(s.command_interval_max_ms < 50.0, "{s}");
        assert_rate(&s, 30.0);
    } else {
        // Real-time priority refused here (not root, no rtprio limit):
        // only the hand's keep-alive is guaranteed.
        eprintln!("SCHED_FIFO refused: {}", s.tick_priority);
        assert!(s.command_interval_max_ms < 300.0, "{s}");
    }
    assert_valid_and_opened(&run.sim);
}

#[test]
fn a_watched_loop_arms_its_watchdog_and_leaves_it_quiet() {
    use autograsp_hand::control::{Watchdog, WatchdogConfig};
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let path = sim.path().to_string_lossy().into_owned();
    let watchdog = std::sync::Arc::new(Watchdog::spawn(WatchdogConfig::default()).unwrap());
    let mut link = SerialLink::open(SerialConfig::new(path)).expect("open pty");
    let policy = TestPolicy::new(40.0);
    let m = policy.cfg.clone();
    let scene = SyntheticScene::new(m.image_width, m.image_height, 30.0);
    let mut statuses = Vec::new();
    let s = ControlLoop::new(config(1500), Box::new(policy), &mut link, Box::new(scene))
        .with_watchdog(std::sync::Arc::clone(&watchdog))
        .on_status(|l| statuses.push(l.clone()))
        .run()
        .expect("run");
    assert!(s.watchdog, "{s}");
    assert!(statuses.iter().all(|l| l.watchdog_armed), "status lines");
    assert!(statuses[0].to_string().contains("watchdog=armed"));
    // It never acted while the loop was beating.
    assert!(!watchdog.has_fired());
    watchdog.beat().expect("still alive after the run");
    watchdog.end();
    std::thread::sleep(Duration::from_millis(50));
    let sim = sim.shutdown().unwrap();
    assert_valid_and_opened(&sim);
}
