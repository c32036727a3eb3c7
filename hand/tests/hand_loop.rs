//! The control loop end to end over a real pseudo-terminal against the
//! simulated hand, and its fault cases. Rates are asserted with generous
//! bounds: CI is a loaded 2-core machine.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use autograsp_engine::{Actions, EngineError, Policy, PolicyInput, Trace};
use autograsp_hand::control::{
    ControlConfig, ControlError, ControlLoop, RunSummary, StatusLine, StopFlag, StopReason,
};
use autograsp_hand::protocol::{JOINT_RANGES_DEG, NUM_JOINTS};
use autograsp_hand::scene::SyntheticScene;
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
}

impl TestPolicy {
    fn new(close_deg: f32) -> Self {
        TestPolicy {
            cfg: model(),
            sleep: Duration::ZERO,
            close_deg,
            calls: Arc::new(AtomicU64::new(0)),
            fail_after: None,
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
        if self.fail_after.is_some_and(|f| n >= f) {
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
    let path = sim.path().to_string_lossy().into_owned();
    let mut link = SerialLink::open(SerialConfig::new(path)).expect("open pty");
    let m = policy.cfg.clone();
    let mut scene = SyntheticScene::new(m.image_width, m.image_height, config.hz);
    let stop = StopFlag::new();
    let mut statuses = Vec::new();
    let result = std::thread::scope(|s| {
        s.spawn(|| during(&sim, &stop));
        ControlLoop::new(config, Box::new(policy), &mut link, &mut scene)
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
    assert!((45..=62).contains(&s.steps), "{} steps in 2 s", s.steps);
    assert_rate(&s, 30.0);
    assert!(s.command_interval_max_ms < 120.0, "{s}");
    assert_eq!(s.commands_sent, s.steps);
    assert!(s.inferences >= s.steps * 8 / 10, "{s}");
    assert!(s.deadline_misses <= s.steps / 5, "{s}");
    assert_eq!(s.link_losses, 0);
    assert!(s.opened_at_end);
    assert_eq!(s.link.decoder.bad_checksum, 0);
    // Calibration removed the sensors' drift.
    assert!(s.calibration.samples >= 5);
    assert!(s.calibration.offsets.iter().all(|o| (o - 25.0).abs() < 0.5));
    assert_valid_and_opened(&run.sim);
    assert!(run.sim.control_frames >= s.commands_sent);
    assert!(!run.statuses.is_empty(), "status lines");
    assert!(run.statuses.iter().all(|l| l.link.to_string() == "up"));

    // The recording: one line per step, every frame there, and the loop
    // reacting to the replies: fingers close to the object (contact at
    // 50°) and the calibrated forces rise from 0.
    let lines = read_lines(&rec);
    assert_eq!(lines.len() as u64, s.steps);
    assert_eq!(s.recorded_steps, s.steps);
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
    assert!(chunks as u64 >= s.inferences.saturating_sub(2));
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
    assert_eq!(s.link_losses, 0, "{s}");
    assert!(run.sim.garbage_bursts > 5 && run.sim.replies_corrupted > 2);
    let d = s.link.decoder;
    assert!(d.bad_checksum + d.bad_escape + d.short_skipped > 0, "{d:?}");
    assert!(s.stale_proprio_steps > 0);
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
    assert!(s.stale_proprio_steps > s.steps / 5, "{s}");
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
        });
    });
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert_in_range(&s.last_command.unwrap());
    // The stalled joints stopped early; the others closed further.
    assert!(
        run.sim.positions_deg[0] < run.sim.positions_deg[2] - 5.0 || run.sim.positions_deg[2] < 1.0
    );
    assert_eq!(s.link_losses, 0);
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
    assert!(s.link_losses >= 1, "{s}");
    assert!(
        s.reconnects >= 1 && s.reconnect_attempts >= s.reconnects,
        "{s}"
    );
    assert!(s.steps_without_link >= 5, "{s}");
    // Commanding resumed after the reconnect.
    assert!(s.commands_sent + s.steps_without_link >= s.steps - 2);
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
    assert_eq!(s.link_losses, 1, "{s}");
    assert_eq!(s.reconnects, 0);
    assert!(s.reconnect_attempts >= 3, "{s}");
    assert!(s.steps_without_link > 10);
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
    assert!(s.deadline_misses >= s.steps / 2, "{s}");
    assert!(s.inferences <= s.steps / 2, "{s}");
    assert!(s.inferences >= 5);
    assert!(s.inferences_skipped > 0);
    assert!(s.infer_p50_ms >= 95.0, "{s}");
    assert!(s.clamped_steps > 0, "{s}");
    assert!(s.rate_limited_steps > 0, "{s}");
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
        lines.iter().filter(|l| l["deadline_miss"] == true).count() as u64 == s.deadline_misses
    );
    assert_valid_and_opened(&run.sim);
}

#[test]
fn policy_slower_than_its_horizon_holds_the_final_target() {
    // k = 5 at 30 Hz is a 167 ms horizon; the policy takes 300 ms.
    let mut policy = TestPolicy::new(60.0);
    policy.cfg.chunk = 5;
    policy.sleep = Duration::from_millis(300);
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let run = run_loop(sim, policy, config(2500), |_, _| {});
    let s = run.result.expect("run");
    assert_rate(&s, 30.0);
    assert!(s.empty_ensemble_steps > s.steps / 3, "{s}");
    let last = s.last_command.unwrap();
    assert!(
        (last[0] - 60.0).abs() < 1.0,
        "holds the final target: {last:?}"
    );
    assert!((last[5] + 60.0).abs() < 1.0, "{last:?}");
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
            assert!(matches!(*error, ControlError::Inference(_)), "{error}");
            assert_eq!(summary.stop_reason, StopReason::Fatal);
            assert!(summary.opened_at_end);
            assert!(summary.steps >= 9);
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
    let mut scene = SyntheticScene::new(32, 32, 30.0);
    let err = ControlLoop::new(
        config(100),
        Box::new(TestPolicy::new(0.0)),
        &mut link,
        &mut scene,
    )
    .run()
    .unwrap_err();
    assert!(matches!(err, ControlError::ModelMismatch(_)), "{err}");
}
