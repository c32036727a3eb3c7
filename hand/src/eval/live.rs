//! The evaluation's trials in real time, for `autograsp demo`: one trial
//! after another on the wall clock, the wrist view rendered as in
//! [`super::run_trial`] ([`TrialFrames`]), and the object of each trial
//! put between the simulated hand's fingers, loaded onto its grip when
//! lifted and dropped from a weak grip ([`ObjectHook`], a step hook that
//! drives [`SimHand::set_object`] and [`SimHand::set_load`]).

use std::time::Duration;

use autograsp_loaders::RgbFrame;

use super::grip::{ObjectSim, Place, grip_capacity_n};
use super::{Phase, TrialSpec, wrist_frame};
use crate::protocol::NUM_JOINTS;
use crate::scene::{FrameSource, SceneError};
use crate::sim::{SimConfig, SimHand, normal_forces_n};
use crate::teleop::scripted::EpisodeScene;
use crate::teleop::{ControlMode, StepDone, StepHook, TickView};

/// Which trial a control step falls in: trials of `seed` back to back.
#[derive(Debug, Clone)]
pub struct TrialSchedule {
    seed: u64,
    hz: f64,
    /// The current trial, its first step and its length in steps.
    current: (TrialSpec, u64, u64),
}

impl TrialSchedule {
    /// Trials of `seed` at `hz` steps a second, from trial 0 at step 0.
    pub fn new(seed: u64, hz: f64) -> Self {
        let spec = TrialSpec::draw(seed, 0);
        let len = EpisodeScene::new(spec.params, 1, 1, hz).steps().max(1);
        TrialSchedule {
            seed,
            hz,
            current: (spec, 0, len),
        }
    }

    /// The trial of `step` and the step's time into it, seconds (steps
    /// only go forward).
    pub fn at(&mut self, step: u64) -> (TrialSpec, f64) {
        while step >= self.current.1 + self.current.2 {
            let next = self.current.0.index + 1;
            let spec = TrialSpec::draw(self.seed, next);
            let len = EpisodeScene::new(spec.params, 1, 1, self.hz).steps().max(1);
            self.current = (spec, self.current.1 + self.current.2, len);
        }
        let local = step.saturating_sub(self.current.1);
        (self.current.0, local as f64 / self.hz)
    }
}

/// The wrist view of the trials, at the model's frame size.
#[derive(Debug, Clone)]
pub struct TrialFrames {
    schedule: TrialSchedule,
    width: usize,
    height: usize,
}

impl TrialFrames {
    /// Frames of `width×height` for the trials of `seed` at `hz`.
    pub fn new(seed: u64, width: usize, height: usize, hz: f64) -> Self {
        TrialFrames {
            schedule: TrialSchedule::new(seed, hz),
            width,
            height,
        }
    }
}

impl FrameSource for TrialFrames {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, step: u64, _t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        let (spec, t) = self.schedule.at(step);
        let scene = EpisodeScene::new(spec.params, 1, 1, self.schedule.hz);
        Ok(Some(wrist_frame(
            &spec.params,
            &scene.geometry(t),
            self.width,
            self.height,
        )))
    }
}

/// How a trial of the demo went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LiveTrial {
    /// The trial.
    pub index: u64,
    /// Held when the lift started.
    pub grasped: bool,
    /// Kept until it was back on the table.
    pub kept: bool,
    /// Let go before the hand withdrew.
    pub released: bool,
}

/// The step hook that keeps the simulated hand's object in step with the
/// trials, passing targets and steps on to `inner` (the override, when
/// there is one).
pub struct ObjectHook<'s, 'h> {
    inner: Option<&'h mut dyn StepHook>,
    sim: &'s SimHand,
    cfg: SimConfig,
    schedule: TrialSchedule,
    trial: Option<(u64, ObjectSim, Option<bool>)>,
    /// Finished trials.
    pub finished: Vec<LiveTrial>,
}

impl<'s, 'h> ObjectHook<'s, 'h> {
    /// The hook for `sim` (started with `cfg`) over the trials of `seed`.
    pub fn new(
        sim: &'s SimHand,
        cfg: SimConfig,
        seed: u64,
        hz: f64,
        inner: Option<&'h mut dyn StepHook>,
    ) -> Self {
        sim.set_object(None);
        sim.set_load(0.0);
        ObjectHook {
            inner,
            sim,
            cfg,
            schedule: TrialSchedule::new(seed, hz),
            trial: None,
            finished: Vec::new(),
        }
    }

    /// Ends the trial in progress (counted in [`ObjectHook::finished`]).
    pub fn finish(&mut self) {
        if let Some((index, o, grasped)) = self.trial.take() {
            let grasped = grasped.unwrap_or(false);
            let kept = grasped && o.touchdown_s.is_some() && o.dropped_s.is_none();
            let released = kept && o.released_s.is_some() && o.place != Place::CarriedOff;
            let t = LiveTrial {
                index,
                grasped,
                kept,
                released,
            };
            tracing::info!(
                "trial {index}: grasped {grasped}, kept through the lift {kept}, released {released}"
            );
            self.finished.push(t);
        }
    }
}

impl StepHook for ObjectHook<'_, '_> {
    fn target(&mut self, tick: &TickView<'_>) -> [f32; NUM_JOINTS] {
        match self.inner.as_mut() {
            Some(h) => h.target(tick),
            None => tick.policy,
        }
    }

    fn mode(&self) -> ControlMode {
        self.inner.as_ref().map_or(ControlMode::Auto, |h| h.mode())
    }

    fn done(&mut self, step: &StepDone<'_>) {
        if let Some(h) = self.inner.as_mut() {
            h.done(step);
        }
        // The object as the physics will see it until the next step.
        let (spec, t) = self.schedule.at(step.step + 1);
        if self.trial.as_ref().is_none_or(|(i, ..)| *i != spec.index) {
            self.finish();
            self.trial = Some((spec.index, ObjectSim::new(spec.params), None));
        }
        let scene = EpisodeScene::new(spec.params, 1, 1, self.schedule.hz);
        let g = scene.geometry(t);
        let phase = Phase::at(&scene, t);
        let snap = self.sim.snapshot();
        let Some((_, object, grasped)) = self.trial.as_mut() else {
            return;
        };
        let forces = normal_forces_n(&snap, &self.cfg, object.between_fingers());
        let touching = snap.in_contact[..5].iter().any(|c| *c);
        object.after_step(t, &g, grip_capacity_n(&forces), touching);
        object.before_step(t, &g, phase, &snap.positions_deg);
        if t >= scene.phase_start(2) && grasped.is_none() {
            let f = normal_forces_n(&snap, &self.cfg, object.between_fingers());
            *grasped =
                Some(object.place == Place::InReach && grip_capacity_n(&f) >= spec.params.weight_n);
        }
        self.sim.set_object(object.between_fingers());
        self.sim.set_load(object.load_n(&g));
    }
}
