//! `autograsp eval` and its core (`autograsp_hand::eval`): the grip
//! physics and criteria on controllers whose outcome is known, the
//! command's JSON on a tiny random-weight model, and the shipped policy in
//! closed loop. A few trials each (about 20 s of CPU in a debug build).

use std::process::Command;

use autograsp_engine::policy::{Actions, Policy, PolicyInput};
use autograsp_engine::{EngineError, Trace};
use autograsp_hand::eval::grip::Place;
use autograsp_hand::eval::{Controller, EvalConfig, Rates, TrialSpec, run_trial, run_trials};
use autograsp_loaders::ModelConfig;

/// A policy that ignores the frame: from step `close_at` on it commands
/// `grip` on the fingers and the thumb flexor (the rotator in opposition),
/// until step `open_at`.
struct Timed {
    cfg: ModelConfig,
    step: u64,
    close_at: u64,
    open_at: u64,
    grip: f32,
}

impl Timed {
    fn new(close_at: u64, open_at: u64, grip: f32) -> Self {
        Timed {
            cfg: ModelConfig::tiny(),
            step: 0,
            close_at,
            open_at,
            grip,
        }
    }
}

impl Policy for Timed {
    fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    fn device(&self) -> String {
        "test".into()
    }
    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        input.validate(&self.cfg)?;
        let s = self.step;
        self.step += 1;
        let mut values = Vec::new();
        for i in 0..self.cfg.chunk as u64 {
            let closed = (self.close_at..self.open_at).contains(&(s + i));
            let g = if closed { self.grip } else { 0.0 };
            values.extend_from_slice(&[g, g, g, g, g, if closed { -60.0 } else { 0.0 }]);
        }
        Ok(Actions {
            chunk: self.cfg.chunk,
            joints: 6,
            values,
        })
    }
    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        let a = self.infer(input)?;
        let mut t = Trace::default();
        t.push("actions", vec![a.chunk, a.joints], a.values);
        Ok(t)
    }
}

/// The step at which the scripted demonstrator would close, and the
/// contact angle, for `spec`.
fn close_step(spec: &TrialSpec) -> (u64, f32) {
    let scene = autograsp_hand::teleop::scripted::EpisodeScene::new(spec.params, 80, 64, 30.0);
    let mut d = autograsp_hand::teleop::scripted::Demonstrator::new(scene.clone());
    use autograsp_hand::teleop::TargetSource;
    for s in 0..scene.steps() {
        d.target(s);
        if d.state() != autograsp_hand::teleop::scripted::Grasp::Waiting {
            let c = spec.params.object().contact_angle_deg(0).unwrap();
            return (s, c);
        }
    }
    panic!("the demonstrator never closed");
}

#[test]
fn the_scripted_demonstrator_succeeds() {
    let cfg = EvalConfig::default();
    let results = run_trials(&mut Controller::Scripted, 7, 6, &cfg, &mut |_| {}).unwrap();
    let r = Rates::of(&results);
    assert_eq!(r.trials, 6);
    assert_eq!(r.sr_trial, 1.0, "{results:#?}");
    for t in &results {
        assert_eq!(t.place, Place::LeftBehind);
        let ttg = t.time_to_grasp_s.unwrap();
        assert!(ttg > 0.5 && ttg < t.spec.params.durations[0] + 0.5, "{ttg}");
        assert!(t.time_to_release_s.unwrap() < 0.5);
    }
}

#[test]
fn a_hand_that_never_closes_grasps_nothing() {
    let cfg = EvalConfig::default();
    let mut p = Timed::new(u64::MAX, u64::MAX, 0.0);
    let spec = TrialSpec::draw(3, 0);
    let r = run_trial(&mut Controller::Policy(&mut p), &spec, &cfg).unwrap();
    assert!(!r.grasped && !r.kept && !r.released && !r.success());
    assert_eq!(r.time_to_grasp_s, None);
}

#[test]
fn a_hand_closed_before_the_reach_pushes_the_object_away() {
    let cfg = EvalConfig::default();
    let mut p = Timed::new(0, u64::MAX, 90.0);
    let r = run_trial(
        &mut Controller::Policy(&mut p),
        &TrialSpec::draw(3, 1),
        &cfg,
    )
    .unwrap();
    assert_eq!(r.place, Place::Blocked);
    assert!(!r.grasped);
}

#[test]
fn a_grip_that_never_opens_carries_the_object_off() {
    let cfg = EvalConfig::default();
    let spec = TrialSpec::draw(3, 0);
    let (at, contact) = close_step(&spec);
    let mut p = Timed::new(at, u64::MAX, (contact + 20.0).min(95.0));
    let r = run_trial(&mut Controller::Policy(&mut p), &spec, &cfg).unwrap();
    assert!(r.grasped && r.kept, "{r:#?}");
    assert!(!r.released);
    assert_eq!(r.place, Place::CarriedOff);
}

#[test]
fn a_weak_grip_drops_a_heavy_object() {
    let cfg = EvalConfig::default();
    // A trial whose object weighs more than a 3° squeeze can carry
    // (2 μ F_thumb = 0.86 N).
    let spec = (0..60)
        .map(|i| TrialSpec::draw(11, i))
        .find(|s| s.params.weight_n > 1.5)
        .unwrap();
    let (at, contact) = close_step(&spec);
    let mut p = Timed::new(at, u64::MAX, contact + 3.0);
    let r = run_trial(&mut Controller::Policy(&mut p), &spec, &cfg).unwrap();
    assert!(!r.grasped, "{r:#?}");
    // Firmer, it holds.
    let mut p = Timed::new(at, u64::MAX, (contact + 20.0).min(95.0));
    let r = run_trial(&mut Controller::Policy(&mut p), &spec, &cfg).unwrap();
    assert!(r.grasped && r.kept, "{r:#?}");
}

/// `autograsp eval ARGS --device cpu --json` (the shipped policy unless
/// ARGS name another, whatever `AUTOGRASP_POLICY` says), which must
/// succeed: its JSON.
fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .arg("eval")
        .args(args)
        .args(["--device", "cpu", "--json"])
        .env_remove("AUTOGRASP_POLICY")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn eval_json_reports_the_rates_and_every_trial() {
    let v = eval_json(&["--random", "--trials", "2", "--seed", "4"]);
    assert_eq!(v["trials"], 2);
    for k in ["sr_rg", "sr_trial"] {
        let x = v[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&x), "{k} {x}");
    }
    assert_eq!(v["per_trial"].as_array().unwrap().len(), 2);
    assert_eq!(v["per_trial"][0]["index"], 0);
    assert!(v["per_trial"][1]["weight_n"].as_f64().unwrap() > 0.0);
    assert_eq!(v["upper_bound"]["sr_trial"], 1.0);
    assert!(
        v.get("lower_bound").is_none(),
        "--random is the lower bound itself"
    );
}

#[test]
fn eval_names_a_missing_shipped_policy() {
    let out = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["eval", "--trials", "1"])
        .env("AUTOGRASP_POLICY", "/nonexistent/sim-grasp.safetensors")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("AUTOGRASP_POLICY=/nonexistent/sim-grasp.safetensors: no such file"),
        "{err}"
    );
}

/// The shipped policy (`train/policies/sim-grasp.safetensors`, what `demo`
/// and `eval` run by default) in closed loop: on the first six trials of
/// the reported seed it grasps as the object comes near, keeps it through
/// the lift, hold and lower, and lets go after the set-down, in most
/// trials. Random weights grasp nothing (the lower bound is 0), so a
/// broken, untrained or mis-loaded policy fails here.
#[test]
fn the_shipped_policy_grasps_holds_and_releases() {
    let v = eval_json(&["--trials", "6", "--seed", "1", "--no-bounds"]);
    let policy = v["policy"].as_str().unwrap();
    assert!(policy.contains("sim-grasp"), "{policy}");
    let trials = v["per_trial"].as_array().unwrap();
    assert_eq!(trials.len(), 6);
    let mut succeeded = 0;
    for t in trials {
        if t["success"] == true {
            succeeded += 1;
            assert!(t["grasped"] == true && t["kept"] == true && t["released"] == true);
            let grasp = t["time_to_grasp_s"].as_f64().unwrap();
            let release = t["time_to_release_s"].as_f64().unwrap();
            assert!(grasp > 0.0 && (0.0..1.0).contains(&release), "{t}");
        }
    }
    assert!(
        succeeded >= 4,
        "{succeeded} of 6 trials succeeded: {}",
        serde_json::to_string_pretty(&v).unwrap()
    );
}
