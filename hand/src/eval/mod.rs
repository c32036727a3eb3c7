//! `autograsp eval`: closed-loop success rates in simulation, in simulated
//! time.
//!
//! Each trial is one scripted arm trajectory over a randomised object (the
//! scene of `collect`'s scripted demonstrations, [`EpisodeScene`]): the arm
//! brings the hand to the object (reach), waits, lifts it, holds it up,
//! lowers it to the table and withdraws. At every control step the
//! simulator renders the wrist view from the scene, the controller (a
//! policy through the temporal ensemble, or the scripted demonstrator)
//! gives a target, the loop's safety clamps and rate limit apply, and the
//! simulated hand's physics ([`SimPhysics`]) advance one period; no pty,
//! no wall clock, so a trial repeats exactly. [`grip`] decides from the
//! contact forces against the object's weight whether it is grasped,
//! held, dropped or released.
//!
//! The study's criteria, each over the trials that reached its stage:
//! - SR_r-g: the object is held (grip ≥ weight) when the lift starts;
//! - SR_l-h-l: of those, it stays in the grip through lift, hold and lower
//!   until it is back on the table;
//! - SR_r-r: of those, the hand lets go (no finger touching) before it
//!   withdraws from the object;
//! - SR_trial: all three, over all trials.

pub mod grip;
pub mod live;

use autograsp_engine::Policy;
use autograsp_engine::ensemble::TemporalEnsemble;
use autograsp_loaders::RgbFrame;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use thiserror::Error;

use crate::control::safety::SafetyLimits;
use crate::control::{ForceCalibration, ProprioHistory};
use crate::protocol::NUM_JOINTS;
use crate::sim::{SimConfig, SimError, SimPhysics};
use crate::teleop::TargetSource;
use crate::teleop::scripted::{Demonstrator, EpisodeParams, EpisodeScene, ball_colour};
use grip::{ObjectSim, Place, grip_capacity_n};

/// The wrist camera's frame size in the demonstrations (`collect` records
/// the paper's 320×240); the policy gets it area-averaged to its own size,
/// as the training package resizes the recorded frames.
pub const CAMERA_SIZE: (usize, usize) = (320, 240);
/// Most trials one evaluation runs.
pub const MAX_TRIALS: u64 = 100_000;

/// Errors of an evaluation.
#[derive(Debug, Error)]
pub enum EvalError {
    /// The simulated hand's settings were refused.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The temporal ensemble refused the policy's sizes.
    #[error(transparent)]
    Ensemble(#[from] autograsp_engine::ensemble::EnsembleError),
    /// A setting is out of range.
    #[error("{name} = {value}: expected {expected}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        expected: &'static str,
    },
}

/// The evaluation's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    /// Control rate, Hz (the demonstrations' rate).
    pub hz: f64,
    /// The loop's clamps and rate limit.
    pub safety: SafetyLimits,
    /// Temporal ensemble decay `m`.
    pub ensemble_m: f32,
    /// Replies averaged for the force calibration before a trial.
    pub calibration_samples: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        let c = crate::control::ControlConfig::default();
        EvalConfig {
            hz: 30.0,
            safety: c.safety,
            ensemble_m: c.ensemble_m,
            calibration_samples: c.calibration_samples,
        }
    }
}

impl EvalConfig {
    /// Checks the settings; the error names the bad one.
    pub fn validate(&self) -> Result<(), EvalError> {
        if !(self.hz.is_finite() && (5.0..=200.0).contains(&self.hz)) {
            return Err(EvalError::Setting {
                name: "hz",
                value: self.hz.to_string(),
                expected: "5 to 200",
            });
        }
        if !(1..=1000).contains(&self.calibration_samples) {
            return Err(EvalError::Setting {
                name: "calibration_samples",
                value: self.calibration_samples.to_string(),
                expected: "1 to 1000",
            });
        }
        Ok(())
    }
}

/// The arm's phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// The arm brings the hand to the object.
    Reach,
    /// It waits there, the object on the table.
    Wait,
    /// It lifts.
    Lift,
    /// It holds the object up.
    Hold,
    /// It lowers it back onto the table.
    Lower,
    /// It withdraws.
    Withdraw,
}

impl Phase {
    const ALL: [Phase; 6] = [
        Phase::Reach,
        Phase::Wait,
        Phase::Lift,
        Phase::Hold,
        Phase::Lower,
        Phase::Withdraw,
    ];

    /// The phase at `t` seconds into `scene`.
    pub fn at(scene: &EpisodeScene, t: f64) -> Phase {
        let mut p = Phase::Reach;
        for (i, ph) in Phase::ALL.iter().enumerate() {
            if t >= scene.phase_start(i) {
                p = *ph;
            }
        }
        p
    }
}

/// One trial's object and arm trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialSpec {
    /// Trial number.
    pub index: u64,
    /// Object and trajectory.
    pub params: EpisodeParams,
    /// Whether some setting lies outside the ranges of `collect`'s
    /// demonstrations (which of them: [`TrialSpec::held_out`]).
    pub held_out: bool,
    /// Which settings are held out: size, weight, colour, approach speed,
    /// approach offset, hold time.
    pub held_out_settings: [bool; 6],
}

/// Names of [`TrialSpec::held_out_settings`].
pub const HELD_OUT_NAMES: [&str; 6] = ["size", "weight", "colour", "speed", "offset", "hold"];

impl TrialSpec {
    /// Trial `index` of an evaluation seeded `seed`. Every third trial
    /// (index 2, 5, …) holds out at least one setting from the training
    /// demonstrations' ranges ([`EpisodeParams::draw`]): a size of 32–40
    /// or 90–100 mm, a weight of 3–4 N, an orange or violet ball, an
    /// approach of 1.6–2 s or 3.5–4.2 s, a start 22–30 % from the side, a
    /// hold of 1.5–2.2 s. The other trials draw from the training ranges
    /// with another stream than `collect`'s.
    pub fn draw(seed: u64, index: u64) -> TrialSpec {
        let mut rng = StdRng::seed_from_u64(
            (seed ^ 0x6576_616c_7472_6961).wrapping_add(index.wrapping_mul(0xd134_2543_de82_ef95)),
        );
        let held_out = index % 3 == 2;
        let mut which = [false; 6];
        if held_out {
            for w in which.iter_mut() {
                *w = rng.random_bool(0.4);
            }
            if !which.iter().any(|w| *w) {
                which[rng.random_range(0..6)] = true;
            }
        }
        let object_mm = if which[0] {
            if rng.random_bool(0.5) {
                rng.random_range(32.0..40.0f32)
            } else {
                rng.random_range(90.0..100.0f32)
            }
        } else {
            rng.random_range(40.0..90.0f32)
        };
        let weight_n = if which[1] {
            rng.random_range(3.0..4.0f32)
        } else {
            rng.random_range(0.5..3.0f32)
        };
        let hue = if which[2] {
            if rng.random_bool(0.5) {
                rng.random_range(15.0..30.0)
            } else {
                rng.random_range(-60.0..-40.0)
            }
        } else {
            rng.random_range(-40.0..15.0)
        };
        let approach = if which[3] {
            if rng.random_bool(0.5) {
                rng.random_range(1.6..2.0)
            } else {
                rng.random_range(3.5..4.2)
            }
        } else {
            rng.random_range(2.0..3.5)
        };
        let left = rng.random_bool(0.5);
        let sx = if which[4] {
            rng.random_range(0.22..0.30)
        } else {
            rng.random_range(0.08..0.22)
        };
        let start = (if left { sx } else { 1.0 - sx }, rng.random_range(0.6..0.8));
        let centre = (rng.random_range(0.45..0.55), rng.random_range(0.45..0.55));
        let hold = if which[5] {
            rng.random_range(1.5..2.2)
        } else {
            rng.random_range(0.5..1.5)
        };
        let durations = [
            approach,
            rng.random_range(0.8..1.4),
            rng.random_range(1.5..2.2),
            hold,
            rng.random_range(1.5..2.2),
            rng.random_range(1.0..1.4),
        ];
        TrialSpec {
            index,
            params: EpisodeParams {
                object_mm,
                weight_n,
                colour: ball_colour(hue),
                radius: EpisodeParams::radius_for(object_mm),
                start,
                centre,
                durations,
                stall_s: [0.0; 2],
                grip_sag: None,
            },
            held_out,
            held_out_settings: which,
        }
    }
}

/// What drives the hand in a trial.
pub enum Controller<'a> {
    /// A policy through the temporal ensemble, `z = 0`.
    Policy(&'a mut dyn Policy),
    /// `collect`'s scripted demonstrator, which sees the scene's geometry
    /// (the upper bound).
    Scripted,
}

/// One trial's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialResult {
    /// The trial.
    pub spec: TrialSpec,
    /// Held when the lift started (SR_r-g).
    pub grasped: bool,
    /// Kept through lift, hold and lower (SR_l-h-l).
    pub kept: bool,
    /// Let go after the set-down, before the hand withdrew (SR_r-r).
    pub released: bool,
    /// Where the object ended.
    pub place: Place,
    /// Seconds from the start of the reach to the first step it was held.
    pub time_to_grasp_s: Option<f64>,
    /// Seconds from the set-down to the release.
    pub time_to_release_s: Option<f64>,
    /// Seconds into the trial when it fell.
    pub dropped_s: Option<f64>,
    /// Steps the trial ran.
    pub steps: u64,
    /// Policy steps that failed (the previous command was held).
    pub inference_failures: u64,
    /// Wall time of the policy's steps, milliseconds (largest).
    pub max_infer_ms: f64,
    /// Wall time of the policy's steps, milliseconds (mean).
    pub mean_infer_ms: f64,
}

impl TrialResult {
    /// All three criteria.
    pub fn success(&self) -> bool {
        self.grasped && self.kept && self.released
    }
}

/// Renders the wrist view of `scene` at `t` at the camera's size and
/// area-averages it to `width×height`.
pub fn wrist_frame(
    params: &EpisodeParams,
    g: &crate::teleop::scripted::Geometry,
    width: usize,
    height: usize,
) -> RgbFrame {
    let (cw, ch) = CAMERA_SIZE;
    let cam = EpisodeScene::new(*params, cw, ch, 30.0).render_geometry(g);
    area_resize(&cam, width, height)
}

/// Area-average resize (each output pixel the mean of the input area it
/// covers, fractional edges weighted): for an integer ratio it is the
/// box filter of the training package's frame resize (PIL's `BOX`).
pub fn area_resize(src: &RgbFrame, width: usize, height: usize) -> RgbFrame {
    if (src.width, src.height) == (width, height) || src.width == 0 || src.height == 0 {
        return src.clone();
    }
    let (sx, sy) = (
        src.width as f64 / width.max(1) as f64,
        src.height as f64 / height.max(1) as f64,
    );
    let mut data = vec![0u8; width * height * 3];
    for y in 0..height {
        let (y0, y1) = (y as f64 * sy, (y + 1) as f64 * sy);
        for x in 0..width {
            let (x0, x1) = (x as f64 * sx, (x + 1) as f64 * sx);
            let mut acc = [0f64; 3];
            let mut wsum = 0.0;
            let mut yy = y0.floor() as usize;
            while (yy as f64) < y1 && yy < src.height {
                let wy = (y1.min(yy as f64 + 1.0) - y0.max(yy as f64)).max(0.0);
                let mut xx = x0.floor() as usize;
                while (xx as f64) < x1 && xx < src.width {
                    let wx = (x1.min(xx as f64 + 1.0) - x0.max(xx as f64)).max(0.0);
                    let i = (yy * src.width + xx) * 3;
                    for (a, v) in acc.iter_mut().zip(&src.data[i..i + 3]) {
                        *a += wx * wy * f64::from(*v);
                    }
                    wsum += wx * wy;
                    xx += 1;
                }
                yy += 1;
            }
            let o = (y * width + x) * 3;
            for (d, a) in data[o..o + 3].iter_mut().zip(acc) {
                *d = (a / wsum.max(1e-9)).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbFrame {
        width,
        height,
        data,
    }
}

/// Runs one trial with `controller`.
pub fn run_trial(
    controller: &mut Controller<'_>,
    spec: &TrialSpec,
    cfg: &EvalConfig,
) -> Result<TrialResult, EvalError> {
    cfg.validate()?;
    let dt = 1.0 / cfg.hz;
    let mut sim = SimPhysics::new(SimConfig::default())?;
    // Calibration, as the loop does it: the hand open, the force sensors
    // zeroed over a few replies.
    let open = crate::protocol::OPEN_POSITION_DEG;
    let mut replies = Vec::with_capacity(cfg.calibration_samples);
    for _ in 0..cfg.calibration_samples {
        sim.command_positions(&open);
        sim.step(dt as f32, None, 0.0);
        replies.push(sim.reply());
    }
    let calibration = ForceCalibration::from_replies(&replies);
    let (history_len, chunk, model) = match controller {
        Controller::Policy(p) => {
            let c = p.config().clone();
            (c.history, c.chunk, Some(c))
        }
        Controller::Scripted => (1, 1, None),
    };
    let mut history = ProprioHistory::new(history_len);
    if let Some(s) = replies.last().and_then(|r| calibration.sample(r)) {
        history.push(s);
    }
    let mut ensemble = TemporalEnsemble::new(cfg.ensemble_m, chunk, NUM_JOINTS)?;
    let scene = EpisodeScene::new(spec.params, CAMERA_SIZE.0, CAMERA_SIZE.1, cfg.hz);
    let mut demonstrator = Demonstrator::new(scene.clone());
    let latent = vec![0f32; model.as_ref().map_or(0, |m| m.latent_dim)];
    let mut object = ObjectSim::new(spec.params);
    let mut previous = sim.reply().positions_deg();
    let steps = scene.steps();
    let lift_start = scene.phase_start(2);
    let mut grasped_at_lift = None;
    let (mut failures, mut infer_total, mut infer_max, mut infers) = (0u64, 0f64, 0f64, 0u64);
    for step in 0..steps {
        let t = step as f64 * dt;
        let g = scene.geometry(t);
        let phase = Phase::at(&scene, t);
        let target = match controller {
            Controller::Scripted => demonstrator.target(step).unwrap_or(previous),
            Controller::Policy(policy) => {
                let m = model.as_ref().expect("a policy has a model");
                let frame = wrist_frame(&spec.params, &g, m.image_width, m.image_height);
                let window = history.window().unwrap_or_default();
                let started = std::time::Instant::now();
                let out = policy.infer(&autograsp_engine::PolicyInput {
                    frame: &frame.data,
                    proprio: &window,
                    latent: &latent,
                });
                let ms = started.elapsed().as_secs_f64() * 1e3;
                infer_total += ms;
                infer_max = infer_max.max(ms);
                infers += 1;
                match out
                    .map_err(|e| e.to_string())
                    .and_then(|a| ensemble.push(step, &a.values).map_err(|e| e.to_string()))
                {
                    Ok(()) => {}
                    Err(e) => {
                        failures += 1;
                        if failures == 1 {
                            tracing::warn!("trial {}: step {step}: {e}", spec.index);
                        }
                    }
                }
                let mut t = previous;
                if let Some(v) = ensemble.command(step) {
                    t.copy_from_slice(&v);
                }
                t
            }
        };
        let (command, _) = cfg.safety.apply(&target, &previous, dt as f32);
        previous = command;
        sim.command_positions(&command);
        object.before_step(t, &g, phase, &sim.snapshot().positions_deg);
        if t >= lift_start && grasped_at_lift.is_none() {
            let forces = sim.normal_forces_n(object.between_fingers());
            grasped_at_lift = Some(
                object.place == Place::InReach && grip_capacity_n(&forces) >= spec.params.weight_n,
            );
        }
        let load = object.load_n(&g);
        sim.step(dt as f32, object.between_fingers(), load);
        let forces = sim.normal_forces_n(object.between_fingers());
        let touching = sim.snapshot().in_contact[..5].iter().any(|c| *c);
        object.after_step(t + dt, &g, grip_capacity_n(&forces), touching);
        if let Some(s) = calibration.sample(&sim.reply()) {
            history.push(s);
        }
        tracing::debug!(
            "trial {} step {step} t {t:.2} {phase:?}: command {:?}, grip {:.2} N of {:.2} N, {:?}; \
             proprio: positions {:?}, touch sum {:.0}",
            spec.index,
            command.map(|c| c.round()),
            grip_capacity_n(&forces),
            spec.params.weight_n,
            object.place,
            history.latest().map(|h| h[..NUM_JOINTS]
                .iter()
                .map(|p| p.round())
                .collect::<Vec<_>>()),
            history
                .latest()
                .map_or(0.0, |h| h[NUM_JOINTS..].iter().sum::<f32>())
        );
    }
    let grasped = grasped_at_lift.unwrap_or(false);
    let kept = grasped && object.touchdown_s.is_some() && object.dropped_s.is_none();
    let released = kept && object.released_s.is_some() && object.place != Place::CarriedOff;
    Ok(TrialResult {
        spec: *spec,
        grasped,
        kept,
        released,
        place: object.place,
        time_to_grasp_s: object.first_held_s,
        time_to_release_s: match (object.touchdown_s, object.released_s) {
            (Some(a), Some(b)) if released => Some(b - a),
            _ => None,
        },
        dropped_s: object.dropped_s,
        steps,
        inference_failures: failures,
        max_infer_ms: infer_max,
        mean_infer_ms: if infers > 0 {
            infer_total / infers as f64
        } else {
            0.0
        },
    })
}

/// The rates over a set of trials.
#[derive(Debug, Clone, PartialEq)]
pub struct Rates {
    /// Trials.
    pub trials: usize,
    /// Grasped after the reach, over all trials.
    pub sr_rg: f64,
    /// Kept through lift, hold and lower, over the grasped ones (`None`
    /// when none was).
    pub sr_lhl: Option<f64>,
    /// Released after lowering, over the kept ones.
    pub sr_rr: Option<f64>,
    /// All three, over all trials.
    pub sr_trial: f64,
    /// Mean time from the start of the reach to the grasp, s.
    pub mean_time_to_grasp_s: Option<f64>,
    /// Mean time from the set-down to the release, s.
    pub mean_time_to_release_s: Option<f64>,
}

impl Rates {
    /// The rates of `results` (all, or the held-out ones, …).
    pub fn of<'a>(results: impl IntoIterator<Item = &'a TrialResult>) -> Rates {
        let r: Vec<&TrialResult> = results.into_iter().collect();
        let n = r.len();
        let count = |f: &dyn Fn(&TrialResult) -> bool| r.iter().filter(|t| f(t)).count();
        let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
        let (g, k, rel, s) = (
            count(&|t| t.grasped),
            count(&|t| t.kept),
            count(&|t| t.released),
            count(&|t| t.success()),
        );
        let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        Rates {
            trials: n,
            sr_rg: ratio(g, n).unwrap_or(0.0),
            sr_lhl: ratio(k, g),
            sr_rr: ratio(rel, k),
            sr_trial: ratio(s, n).unwrap_or(0.0),
            mean_time_to_grasp_s: mean(
                r.iter()
                    .filter(|t| t.grasped)
                    .filter_map(|t| t.time_to_grasp_s)
                    .collect(),
            ),
            mean_time_to_release_s: mean(r.iter().filter_map(|t| t.time_to_release_s).collect()),
        }
    }
}

/// Runs trials `0..trials` of `seed` with `controller`, calling
/// `on_trial` after each.
pub fn run_trials(
    controller: &mut Controller<'_>,
    seed: u64,
    trials: u64,
    cfg: &EvalConfig,
    on_trial: &mut dyn FnMut(&TrialResult),
) -> Result<Vec<TrialResult>, EvalError> {
    if !(1..=MAX_TRIALS).contains(&trials) {
        return Err(EvalError::Setting {
            name: "trials",
            value: trials.to_string(),
            expected: "1 to 100000",
        });
    }
    let mut out = Vec::with_capacity(trials as usize);
    for i in 0..trials {
        let r = run_trial(controller, &TrialSpec::draw(seed, i), cfg)?;
        on_trial(&r);
        out.push(r);
    }
    Ok(out)
}

/// One trial as a JSON object (for `--json`'s `per_trial`).
pub fn trial_json(r: &TrialResult) -> serde_json::Value {
    let p = &r.spec.params;
    let held: Vec<&str> = HELD_OUT_NAMES
        .iter()
        .zip(r.spec.held_out_settings)
        .filter(|(_, h)| *h)
        .map(|(n, _)| *n)
        .collect();
    serde_json::json!({
        "index": r.spec.index,
        "held_out": r.spec.held_out,
        "held_out_settings": held,
        "object_mm": p.object_mm,
        "weight_n": p.weight_n,
        "colour": p.colour,
        "approach_s": p.durations[0],
        "start": [p.start.0, p.start.1],
        "hold_s": p.durations[3],
        "grasped": r.grasped,
        "kept": r.kept,
        "released": r.released,
        "success": r.success(),
        "end": format!("{:?}", r.place),
        "time_to_grasp_s": r.time_to_grasp_s,
        "time_to_release_s": r.time_to_release_s,
        "dropped_s": r.dropped_s,
        "steps": r.steps,
        "inference_failures": r.inference_failures,
        "mean_infer_ms": r.mean_infer_ms,
        "max_infer_ms": r.max_infer_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trials_repeat_from_the_seed_and_every_third_is_held_out() {
        assert_eq!(TrialSpec::draw(5, 3), TrialSpec::draw(5, 3));
        assert_ne!(TrialSpec::draw(5, 3), TrialSpec::draw(6, 3));
        for i in 0..30 {
            let s = TrialSpec::draw(1, i);
            assert_eq!(s.held_out, i % 3 == 2);
            assert_eq!(s.held_out, s.held_out_settings.iter().any(|h| *h));
        }
    }

    #[test]
    fn area_resize_averages_blocks() {
        let src = RgbFrame {
            width: 4,
            height: 2,
            data: (0..24).map(|i| (i * 10) as u8).collect(),
        };
        let out = area_resize(&src, 2, 1);
        // Pixels (0,0),(1,0),(0,1),(1,1): channel 0 values 0,30,120,150.
        assert_eq!(out.data[0], 75);
    }
}
