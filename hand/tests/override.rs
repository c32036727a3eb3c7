//! The direct-control override and the teleoperation hook end to end: the
//! control loop on the simulated hand over a real pty, modes switched from
//! the test and from UDP datagrams; each must reach the hand at the next
//! tick, through the safety clamps.

use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use autograsp_hand::control::{ControlConfig, ControlLoop, SafetyLimits, StopReason};
use autograsp_hand::protocol::{NUM_JOINTS, OPEN_POSITION_DEG};
use autograsp_hand::scene::SyntheticScene;
use autograsp_hand::sim::{SimConfig, SimHand, VirtualObject};
use autograsp_hand::teleop::HoldPolicy;
use autograsp_hand::teleop::udp::{UdpModes, UdpTargets};
use autograsp_hand::teleop::{
    CLOSE_GRIP_DEG, ControlMode, ModeSource, SourceCounts, Steering, StepDone, StepHook,
    TargetSource, TickView,
};
use autograsp_hand::transport::{SerialConfig, SerialLink};
use autograsp_loaders::ModelConfig;

/// What a step did, seen from the hook.
#[derive(Debug, Clone)]
struct Seen {
    at: Instant,
    mode: ControlMode,
    command: [f32; NUM_JOINTS],
    /// What the simulated hand held as its target at the step's start:
    /// the previous step's command, if it reached the hand.
    hand_target: [f32; NUM_JOINTS],
}

/// Wraps the real [`Steering`] and notes every step.
struct Watch<'a> {
    inner: Steering<'a>,
    sim: &'a SimHand,
    seen: Vec<Seen>,
    on_step: Box<dyn FnMut(u64) + 'a>,
}

impl StepHook for Watch<'_> {
    fn target(&mut self, tick: &TickView<'_>) -> [f32; NUM_JOINTS] {
        (self.on_step)(tick.step);
        let hand_target = self.sim.snapshot().targets_deg;
        let t = self.inner.target(tick);
        self.seen.push(Seen {
            at: Instant::now(),
            mode: self.inner.mode(),
            command: [f32::NAN; NUM_JOINTS],
            hand_target,
        });
        t
    }
    fn mode(&self) -> ControlMode {
        self.inner.mode()
    }
    fn done(&mut self, step: &StepDone<'_>) {
        assert!(step.sent);
        if let Some(s) = self.seen.last_mut() {
            s.command = step.command;
        }
        self.inner.done(step);
    }
}

/// Modes the test sets by step (the step the loop is at, shared).
struct Scripted(Vec<(u64, ControlMode)>, Arc<AtomicU64>);
impl ModeSource for Scripted {
    fn poll(&mut self) -> Option<ControlMode> {
        let step = self.1.load(Ordering::SeqCst);
        self.0.iter().find(|(s, _)| *s == step).map(|(_, m)| *m)
    }
    fn counts(&self) -> SourceCounts {
        SourceCounts::default()
    }
}

/// A teleoperator holding one target.
struct Fixed([f32; NUM_JOINTS]);
impl TargetSource for Fixed {
    fn target(&mut self, _step: u64) -> Option<[f32; NUM_JOINTS]> {
        Some(self.0)
    }
    fn counts(&self) -> SourceCounts {
        SourceCounts::default()
    }
}

const TELEOP: [f32; NUM_JOINTS] = [30.0, 30.0, 30.0, 30.0, 30.0, -30.0];

fn model() -> ModelConfig {
    ModelConfig::tiny()
}

fn run(
    sim: &SimHand,
    steps: u64,
    teleop: &mut dyn TargetSource,
    modes: &mut dyn ModeSource,
    on_step: Box<dyn FnMut(u64) + '_>,
) -> Vec<Seen> {
    let mut link = SerialLink::open(SerialConfig::new(sim.path().to_string_lossy())).unwrap();
    let m = model();
    let mut watch = Watch {
        inner: Steering::new(Some(teleop), Some(modes), None),
        sim,
        seen: vec![],
        on_step,
    };
    let cfg = ControlConfig {
        max_steps: Some(steps),
        rt_priority: 0,
        ..ControlConfig::default()
    };
    let scene = SyntheticScene::new(m.image_width, m.image_height, cfg.hz);
    let summary = ControlLoop::new(
        cfg,
        Box::new(HoldPolicy::new(m)),
        &mut link,
        Box::new(scene),
    )
    .with_step_hook(&mut watch)
    .run()
    .unwrap();
    assert_eq!(summary.stop_reason, StopReason::MaxSteps);
    watch.seen
}

/// The rate limit's largest step per tick at 30 Hz.
fn max_step() -> f32 {
    SafetyLimits::default().max_rate_deg_s / 30.0 + 1e-3
}

/// Each command moved from the previous one toward `goal` by as much as
/// the rate limit allows (or reached it).
fn moves_toward(
    prev: &[f32; NUM_JOINTS],
    cmd: &[f32; NUM_JOINTS],
    goal: &[f32; NUM_JOINTS],
) -> bool {
    (0..NUM_JOINTS).all(|j| {
        let want = (goal[j] - prev[j]).clamp(-max_step(), max_step());
        (cmd[j] - prev[j] - want).abs() < 1e-2
    })
}

/// Equal within the protocol's position resolution.
fn close(a: &[f32; NUM_JOINTS], b: &[f32; NUM_JOINTS]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 0.05)
}

#[test]
fn every_mode_reaches_the_hand_at_the_next_tick() {
    let sim = SimHand::spawn(SimConfig {
        object: Some(VirtualObject { size_mm: 60.0 }),
        ..SimConfig::default()
    })
    .unwrap();
    let plan = vec![
        (15, ControlMode::Close),
        (30, ControlMode::Hold),
        (40, ControlMode::Open),
        (55, ControlMode::Auto),
    ];
    let now = Arc::new(AtomicU64::new(0));
    let mut modes = Scripted(plan.clone(), Arc::clone(&now));
    let mut teleop = Fixed(TELEOP);
    let seen = run(
        &sim,
        70,
        &mut teleop,
        &mut modes,
        Box::new(move |s| now.store(s, Ordering::SeqCst)),
    );
    assert_eq!(seen.len(), 70);
    for (step, mode) in &plan {
        let s = *step as usize;
        assert_eq!(seen[s].mode, *mode, "step {s}");
        assert_ne!(seen[s - 1].mode, *mode, "changed at step {s}");
        let prev = seen[s - 1].command;
        let cmd = seen[s].command;
        let goal = match mode {
            ControlMode::Close => CLOSE_GRIP_DEG,
            ControlMode::Open => OPEN_POSITION_DEG,
            ControlMode::Hold => prev,
            ControlMode::Auto => TELEOP,
        };
        assert!(
            moves_toward(&prev, &cmd, &goal),
            "{mode} at step {s}: {prev:?} -> {cmd:?}"
        );
        // The command the mode produced is what the hand holds one tick on.
        assert!(
            close(&seen[s + 1].hand_target, &cmd),
            "{mode} at step {s} reached the hand"
        );
    }
    // Auto gives the teleoperator back at once, and hold stays still.
    assert!(seen[32..40].iter().all(|s| s.command == seen[30].command));
    assert!(
        seen[69]
            .command
            .iter()
            .zip(&TELEOP)
            .all(|(a, b)| (a - b).abs() < 1e-3)
    );
    let snap = sim.shutdown().unwrap();
    assert_eq!(snap.bad_checksums, 0);
}

#[test]
fn udp_modes_and_targets_reach_the_hand_within_a_tick() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let mut modes = UdpModes::bind("127.0.0.1:0").unwrap();
    let mut targets = UdpTargets::bind("127.0.0.1:0").unwrap();
    let (mode_to, target_to) = (modes.local_addr(), targets.local_addr());
    let counts = modes.counts();
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let pack = |v: [f32; 6]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let mut sent_at: Vec<(u64, Instant, ControlMode)> = vec![];
    let plan = [
        (5, None, Some(TELEOP)),
        (10, Some("close"), None),
        (25, Some("garbage"), None),
        (30, Some("open"), None),
        (45, Some("hold"), None),
        (55, Some("auto"), None),
    ];
    let seen = run(
        &sim,
        70,
        &mut targets,
        &mut modes,
        Box::new(|step| {
            for (at, mode, target) in &plan {
                if *at == step {
                    if let Some(t) = target {
                        tx.send_to(&pack(*t), target_to).unwrap();
                    }
                    if let Some(m) = mode {
                        tx.send_to(m.as_bytes(), mode_to).unwrap();
                        if let Some(cm) = ControlMode::parse(m) {
                            sent_at.push((step, Instant::now(), cm));
                        }
                    }
                }
            }
        }),
    );
    assert_eq!(counts.malformed(), 1, "the garbage datagram is counted");
    for (step, at, mode) in &sent_at {
        // Sent during step `step`'s tick: the next tick (one period later)
        // has it; allow one more for a loaded host's thread hand-off.
        let applied = seen
            .iter()
            .position(|s| s.at > *at && s.mode == *mode)
            .unwrap_or_else(|| panic!("{mode} never applied"));
        assert!(
            applied as u64 <= step + 2,
            "{mode} sent at step {step}, applied at {applied}"
        );
        assert!(seen[applied].at.duration_since(*at) < Duration::from_millis(80));
        assert!(
            close(&seen[applied + 1].hand_target, &seen[applied].command),
            "{mode} reached the hand"
        );
    }
    // The garbage did not change the mode (close until open).
    assert!(seen[12..30].iter().all(|s| s.mode == ControlMode::Close));
    // The teleop target came through and is held while the source is silent.
    let last = seen.last().unwrap().command;
    assert!(
        last.iter().zip(&TELEOP).all(|(a, b)| (a - b).abs() < 1e-3),
        "{last:?}"
    );
    sim.shutdown().unwrap();
}
