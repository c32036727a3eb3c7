//! `--teleop scripted` (with `--synthetic --hand sim` only): a scripted
//! demonstrator on a simulated wrist-camera scene whose object size,
//! approach, timing and position vary per episode from a seed.
//!
//! The scene ([`EpisodeScene`]) is a wall and a table with a shaded ball:
//! the ball comes from one side toward a point near the image centre and
//! grows (approach), stays (hold), is lifted (the table edge falls away in
//! the image), lowered back, and left (it shrinks away). The demonstrator
//! ([`Demonstrator`]) watches the scene's geometry at each step: it closes
//! the hand once the ball is near (at least 90 % of its grasp size) and
//! centred (within 8 % of the frame of the centre), holds while it is
//! lifted, and opens once it is back on the table after a lift. Its grip
//! closes 20° past where the fingers meet the ball (the simulator's
//! contact angle for the episode's object size), so the fingers press on
//! it and the force sensors read.

use std::time::Duration;

use autograsp_loaders::RgbFrame;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{SourceCounts, TargetSource};
use crate::protocol::{NUM_JOINTS, OPEN_POSITION_DEG};
use crate::scene::{FrameSource, SceneError, ScenePhase};
use crate::sim::VirtualObject;

/// What varies from one episode to the next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeParams {
    /// Object size between the fingers, mm (the simulator's object).
    pub object_mm: f32,
    /// Object weight, newtons (the load the grip carries once lifted).
    pub weight_n: f32,
    /// Ball colour at full light, RGB 0..255.
    pub colour: [f32; 3],
    /// Ball radius at grasp distance, fraction of the frame height.
    pub radius: f64,
    /// Where the approach starts, fractions of the frame.
    pub start: (f64, f64),
    /// Where the ball is held, fractions of the frame.
    pub centre: (f64, f64),
    /// Phase lengths, seconds: approach, wait (on the table), lift, hold
    /// (in the air), lower, withdraw.
    pub durations: [f64; 6],
    /// How long the simulated fingers stay stalled when the demonstrator
    /// closes and when it opens, seconds (0: not at all). The recorded
    /// commands then say "close" while the hand is still open (and "open"
    /// while it is still closed): the states a policy that reacts a little
    /// late finds itself in, with the demonstrator's answer (DART-style
    /// perturbed demonstrations). `collect` applies them
    /// ([`Demonstrator::stalled`]); evaluation trials have none.
    pub stall_s: [f64; 2],
    /// A sag of the grip while the demonstrator holds the object: from
    /// `start_s` after it closes, for `duration_s`, the simulated fingers
    /// fall short of the command by up to `depth_deg` (ramped in over
    /// 0.2 s), so the touch sensors read less while the recorded command
    /// still says "grip" (`collect --grip-sag`; [`Demonstrator::slack_deg`]).
    /// A policy whose own command drifts open while it holds finds itself
    /// in those states, with the demonstrator's answer. None: no sag.
    pub grip_sag: Option<GripSag>,
}

/// One sag of the grip ([`EpisodeParams::grip_sag`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripSag {
    /// When it starts, seconds after the demonstrator closes.
    pub start_s: f64,
    /// How long it lasts, seconds.
    pub duration_s: f64,
    /// How far the fingers fall short of the command, degrees.
    pub depth_deg: f32,
}

/// The ball's colour for a hue in degrees (full saturation, the red of the
/// synthetic scene at hue 0).
pub fn ball_colour(hue_deg: f64) -> [f32; 3] {
    let h = hue_deg.rem_euclid(360.0) / 60.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    // 210 at full light, 35..40 floor as the synthetic scene's red.
    [r, g, b].map(|c| (35.0 + 175.0 * c) as f32)
}

impl EpisodeParams {
    /// The parameters of episode `episode` of a collection seeded `seed`.
    pub fn draw(seed: u64, episode: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ episode.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let object_mm = rng.random_range(40.0..90.0f32);
        let left = rng.random_bool(0.5);
        let sx = rng.random_range(0.08..0.22);
        let start = (if left { sx } else { 1.0 - sx }, rng.random_range(0.6..0.8));
        let centre = (rng.random_range(0.45..0.55), rng.random_range(0.45..0.55));
        let durations = [
            rng.random_range(2.0..3.5),
            rng.random_range(0.8..1.4),
            rng.random_range(1.5..2.2),
            rng.random_range(0.5..1.5),
            rng.random_range(1.5..2.2),
            rng.random_range(1.0..1.4),
        ];
        let weight_n = rng.random_range(0.5..3.0f32);
        // Reds to magentas, around the synthetic scene's red.
        let colour = ball_colour(rng.random_range(-40.0..15.0));
        let mut stall = |max: f64| {
            if rng.random_bool(0.3) {
                0.0
            } else {
                rng.random_range(0.05..max)
            }
        };
        let stall_s = [stall(0.6), stall(0.3)];
        EpisodeParams {
            stall_s,
            grip_sag: None,
            object_mm,
            weight_n,
            colour,
            radius: Self::radius_for(object_mm),
            start,
            centre,
            durations,
        }
    }

    /// The same episode with its wait at the object (phase 1, on the
    /// table before the lift) drawn from `min_s..=max_s` instead, from
    /// `seed` and `episode` (so it repeats). Demonstrations that dwell
    /// longer show a closed hand resting on the object for longer than
    /// the policy's proprioception history, the state in which a policy
    /// trained on short waits forgets it has closed.
    pub fn with_wait(mut self, seed: u64, episode: u64, min_s: f64, max_s: f64) -> Self {
        let mut rng = StdRng::seed_from_u64(
            seed ^ episode.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x5741_4954_5f53_4543,
        );
        // A range that is not one (non-finite or not positive) leaves the
        // drawn wait.
        if min_s.is_finite() && max_s.is_finite() && min_s > 0.0 {
            self.durations[1] = if max_s > min_s {
                rng.random_range(min_s..=max_s)
            } else {
                min_s
            };
        }
        self
    }

    /// The same episode with a sag of the grip in 8 of 10 episodes (drawn
    /// from `seed` and `episode`, so it repeats): 0.2–1.6 s after the
    /// close, 0.3–0.9 s long, 5–18° short (the fingers stay on the object;
    /// they only press less).
    pub fn with_grip_sag(mut self, seed: u64, episode: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(
            seed ^ episode.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x4752_4950_5f53_4147,
        );
        self.grip_sag = rng.random_bool(0.8).then(|| GripSag {
            start_s: rng.random_range(0.2..1.6),
            duration_s: rng.random_range(0.3..0.9),
            depth_deg: rng.random_range(5.0..18.0),
        });
        self
    }

    /// Ball radius at grasp distance for an object of `object_mm`.
    pub fn radius_for(object_mm: f32) -> f64 {
        0.18 + 0.12 * f64::from((object_mm - 40.0) / 50.0)
    }

    /// The episode's length.
    pub fn total(&self) -> Duration {
        Duration::from_secs_f64(self.durations.iter().sum())
    }

    /// The simulator's object for the episode.
    pub fn object(&self) -> VirtualObject {
        VirtualObject {
            size_mm: self.object_mm,
        }
    }
}

/// The scene's geometry at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    /// The phase.
    pub phase: ScenePhase,
    /// Ball centre, fractions of width and height.
    pub centre: (f64, f64),
    /// Ball radius, fraction of the height.
    pub radius: f64,
    /// Table edge, fraction of the height from the top.
    pub edge: f64,
}

/// The table edge when the object rests on it.
pub const REST_EDGE: f64 = 0.55;
/// How far the edge moves when lifted.
pub const LIFT_EDGE: f64 = 0.35;
/// The edge above which the object is off the table (lifted).
pub const OFF_TABLE_EDGE: f64 = REST_EDGE + 0.02;

/// One episode's scene; also its [`FrameSource`].
#[derive(Debug, Clone)]
pub struct EpisodeScene {
    params: EpisodeParams,
    width: usize,
    height: usize,
    hz: f64,
}

impl EpisodeScene {
    /// The scene of `params`, `width×height` frames at `hz` steps a second.
    pub fn new(params: EpisodeParams, width: usize, height: usize, hz: f64) -> Self {
        EpisodeScene {
            params,
            width,
            height,
            hz,
        }
    }

    /// The episode's parameters.
    pub fn params(&self) -> &EpisodeParams {
        &self.params
    }

    /// Steps the episode lasts at the scene's rate.
    pub fn steps(&self) -> u64 {
        (self.params.total().as_secs_f64() * self.hz).ceil() as u64
    }

    /// The geometry at `t` seconds into the episode (the last pose after
    /// the end).
    pub fn geometry(&self, t: f64) -> Geometry {
        let p = &self.params;
        let smooth = |x: f64| {
            let x = x.clamp(0.0, 1.0);
            x * x * (3.0 - 2.0 * x)
        };
        let mut t = t.max(0.0);
        let mut phase = 0;
        while phase < 5 && t >= p.durations[phase] {
            t -= p.durations[phase];
            phase += 1;
        }
        let s = (t / p.durations[phase].max(1e-3)).min(1.0);
        let (cx, cy) = p.centre;
        let r = p.radius;
        match phase {
            0 => {
                let a = smooth(s);
                Geometry {
                    phase: ScenePhase::Approach,
                    centre: (
                        p.start.0 + (cx - p.start.0) * a,
                        p.start.1 + (cy - p.start.1) * a,
                    ),
                    radius: 0.3 * r + 0.7 * r * a,
                    edge: REST_EDGE,
                }
            }
            1 => Geometry {
                phase: ScenePhase::Hold,
                centre: (cx, cy),
                radius: r,
                edge: REST_EDGE,
            },
            2 | 3 => Geometry {
                phase: ScenePhase::Lift,
                centre: (cx, cy),
                radius: r,
                edge: REST_EDGE + LIFT_EDGE * if phase == 2 { smooth(s) } else { 1.0 },
            },
            4 => Geometry {
                phase: ScenePhase::Lower,
                centre: (cx, cy),
                radius: r,
                edge: REST_EDGE + LIFT_EDGE * (1.0 - smooth(s)),
            },
            _ => {
                let a = smooth(s);
                Geometry {
                    phase: ScenePhase::Release,
                    centre: (cx, cy + 0.1 * a),
                    radius: r * (1.0 - 0.5 * a),
                    edge: REST_EDGE,
                }
            }
        }
    }

    /// When phase `phase` (0 approach … 5 withdraw) starts, seconds.
    pub fn phase_start(&self, phase: usize) -> f64 {
        self.params.durations.iter().take(phase).sum()
    }

    /// Renders the frame at `t` seconds.
    pub fn render(&self, t: f64) -> RgbFrame {
        self.render_geometry(&self.geometry(t))
    }

    /// Renders the scene with the ball and table at `g`.
    pub fn render_geometry(&self, g: &Geometry) -> RgbFrame {
        let (w, h) = (self.width, self.height);
        let base = self.params.colour.map(f64::from);
        let (cx, cy, r) = (
            g.centre.0 * w as f64,
            g.centre.1 * h as f64,
            g.radius * h as f64,
        );
        let edge = g.edge * h as f64;
        let mut data = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                let mut rgb = if fy < edge {
                    let k = fy / edge.max(1.0);
                    [170.0 + 30.0 * k, 180.0 + 25.0 * k, 195.0 + 15.0 * k]
                } else {
                    let stripe = ((fx * 0.15 + fy * 0.05).sin() * 8.0).round();
                    [140.0 + stripe, 95.0 + stripe * 0.6, 60.0]
                };
                let (dx, dy) = ((fx - cx) / r.max(1.0), (fy - cy) / r.max(1.0));
                let d2 = dx * dx + dy * dy;
                if d2 <= 1.0 {
                    let nz = (1.0 - d2).sqrt();
                    let shade = (0.35 + 0.65 * (nz * 0.8 - dx * 0.3 - dy * 0.4)).clamp(0.15, 1.0);
                    rgb = base.map(|c| c * shade + 10.0);
                }
                let i = (y * w + x) * 3;
                for c in 0..3 {
                    data[i + c] = rgb[c].clamp(0.0, 255.0) as u8;
                }
            }
        }
        RgbFrame {
            width: w,
            height: h,
            data,
        }
    }
}

impl FrameSource for EpisodeScene {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, step: u64, _t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        Ok(Some(self.render(step as f64 / self.hz)))
    }
}

/// The demonstrator's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Grasp {
    /// Hand open, waiting for the object.
    Waiting,
    /// Closed on the object, not lifted yet.
    Closed,
    /// Closed, the object lifted.
    Lifted,
    /// Opened after the object came back to the table.
    Released,
}

/// The scripted demonstrator of one episode.
#[derive(Debug, Clone)]
pub struct Demonstrator {
    scene: EpisodeScene,
    state: Grasp,
    counts: SourceCounts,
    /// When it closed and opened, seconds into the episode.
    closed_at: Option<f64>,
    opened_at: Option<f64>,
}

impl Demonstrator {
    /// Watches `scene`.
    pub fn new(scene: EpisodeScene) -> Self {
        Demonstrator {
            scene,
            state: Grasp::Waiting,
            counts: SourceCounts::default(),
            closed_at: None,
            opened_at: None,
        }
    }

    /// Where it is in the episode.
    pub fn state(&self) -> Grasp {
        self.state
    }

    /// The load its grip carries at `step`, newtons: the object's weight
    /// while it is gripped and off the table, else 0 (for
    /// [`crate::sim::SimHand::set_load`]).
    pub fn load_n(&self, step: u64) -> f32 {
        let g = self.scene.geometry(step as f64 / self.scene.hz);
        let gripping = matches!(self.state, Grasp::Closed | Grasp::Lifted);
        if gripping && g.edge > OFF_TABLE_EDGE {
            self.scene.params.weight_n
        } else {
            0.0
        }
    }

    /// Whether the hand's fingers are to be stalled at `step`: for
    /// [`EpisodeParams::stall_s`] after the demonstrator closes and after
    /// it opens.
    pub fn stalled(&self, step: u64) -> bool {
        let t = step as f64 / self.scene.hz;
        [self.closed_at, self.opened_at]
            .iter()
            .zip(self.scene.params.stall_s)
            .any(|(at, d)| at.is_some_and(|a| t >= a && t < a + d))
    }

    /// How far the simulated fingers fall short of the command at `step`,
    /// degrees ([`EpisodeParams::grip_sag`]; 0 outside a sag, and once the
    /// demonstrator has opened).
    pub fn slack_deg(&self, step: u64) -> f32 {
        let (Some(sag), Some(closed)) = (self.scene.params.grip_sag, self.closed_at) else {
            return 0.0;
        };
        if self.opened_at.is_some() {
            return 0.0;
        }
        let into = step as f64 / self.scene.hz - closed - sag.start_s;
        if !(0.0..sag.duration_s).contains(&into) {
            return 0.0;
        }
        sag.depth_deg * (into / 0.2).min(1.0) as f32
    }

    /// The grip for the episode's object: 20° past the contact angle on
    /// the fingers and the thumb flexor, the thumb rotator in opposition.
    pub fn grip(&self) -> [f32; NUM_JOINTS] {
        let contact = self
            .scene
            .params
            .object()
            .contact_angle_deg(0)
            .unwrap_or(60.0);
        let close = (contact + 20.0).min(95.0);
        [close, close, close, close, close, -60.0]
    }
}

impl TargetSource for Demonstrator {
    fn target(&mut self, step: u64) -> Option<[f32; NUM_JOINTS]> {
        let g = self.scene.geometry(step as f64 / self.scene.hz);
        let near = g.radius >= 0.9 * self.scene.params.radius;
        let centred = (g.centre.0 - 0.5).abs() < 0.08 && (g.centre.1 - 0.5).abs() < 0.08;
        let lifted = g.edge > REST_EDGE + 0.1;
        let on_table = g.edge <= OFF_TABLE_EDGE;
        let before = self.state;
        self.state = match self.state {
            Grasp::Waiting if near && centred => Grasp::Closed,
            Grasp::Closed if lifted => Grasp::Lifted,
            Grasp::Lifted if on_table => Grasp::Released,
            s => s,
        };
        let t = step as f64 / self.scene.hz;
        match (before, self.state) {
            (Grasp::Waiting, Grasp::Closed) => self.closed_at = Some(t),
            (Grasp::Lifted, Grasp::Released) => self.opened_at = Some(t),
            _ => {}
        }
        self.counts.accept();
        Some(match self.state {
            Grasp::Waiting | Grasp::Released => OPEN_POSITION_DEG,
            Grasp::Closed | Grasp::Lifted => self.grip(),
        })
    }

    fn counts(&self) -> SourceCounts {
        self.counts.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_vary_and_repeat_from_the_seed() {
        let a = EpisodeParams::draw(7, 0);
        assert_eq!(a, EpisodeParams::draw(7, 0));
        assert_ne!(a, EpisodeParams::draw(7, 1));
        assert_ne!(a, EpisodeParams::draw(8, 0));
        for e in 0..50 {
            let p = EpisodeParams::draw(3, e);
            assert!((40.0..90.0).contains(&p.object_mm));
            let t = p.total().as_secs_f64();
            assert!((7.3..12.3).contains(&t), "{t}");
        }
    }

    #[test]
    fn a_wait_range_changes_only_the_wait_and_repeats() {
        for e in 0..20 {
            let p = EpisodeParams::draw(5, e);
            let w = p.with_wait(5, e, 2.0, 3.0);
            assert!((2.0..=3.0).contains(&w.durations[1]), "{}", w.durations[1]);
            assert_eq!(w, p.with_wait(5, e, 2.0, 3.0));
            let mut back = w;
            back.durations[1] = p.durations[1];
            assert_eq!(back, p);
            assert_eq!(p.with_wait(5, e, 1.5, 1.5).durations[1], 1.5);
            assert_eq!(p.with_wait(5, e, f64::NAN, 2.0), p);
            assert_eq!(p.with_wait(5, e, 0.0, 2.0), p);
        }
        assert_ne!(
            EpisodeParams::draw(5, 0)
                .with_wait(5, 0, 1.0, 3.0)
                .durations[1],
            EpisodeParams::draw(5, 1)
                .with_wait(5, 1, 1.0, 3.0)
                .durations[1]
        );
    }

    #[test]
    fn a_grip_sag_comes_only_while_the_demonstrator_holds() {
        let mut sagged = 0;
        for e in 0..20 {
            let p = EpisodeParams::draw(4, e).with_grip_sag(4, e);
            assert_eq!(p, EpisodeParams::draw(4, e).with_grip_sag(4, e));
            let mut plain = p;
            plain.grip_sag = None;
            assert_eq!(plain, EpisodeParams::draw(4, e));
            let scene = EpisodeScene::new(p, 80, 64, 30.0);
            let mut d = Demonstrator::new(scene.clone());
            let mut most = 0f32;
            for s in 0..scene.steps() {
                d.target(s);
                let slack = d.slack_deg(s);
                if slack > 0.0 {
                    assert!(
                        matches!(d.state(), Grasp::Closed | Grasp::Lifted),
                        "{e} {s}"
                    );
                }
                most = most.max(slack);
            }
            match p.grip_sag {
                Some(g) => {
                    assert!((5.0..18.0).contains(&g.depth_deg));
                    assert!(most > 0.0 && most <= g.depth_deg, "{e}: {most}");
                    sagged += 1;
                }
                None => assert_eq!(most, 0.0),
            }
        }
        assert!((10..20).contains(&sagged), "{sagged} of 20");
    }

    #[test]
    fn demonstrator_grasps_holds_and_releases_once() {
        for e in 0..10 {
            let scene = EpisodeScene::new(EpisodeParams::draw(11, e), 80, 64, 30.0);
            let steps = scene.steps();
            let mut d = Demonstrator::new(scene.clone());
            let mut states = vec![];
            for s in 0..steps {
                let t = d.target(s).unwrap();
                let st = d.state();
                if states.last() != Some(&st) {
                    states.push(st);
                }
                if st == Grasp::Closed {
                    let g = scene.geometry(s as f64 / 30.0);
                    assert!(matches!(
                        g.phase,
                        ScenePhase::Approach | ScenePhase::Hold | ScenePhase::Lift
                    ));
                    assert!(t[0] > 30.0);
                }
            }
            assert_eq!(
                states,
                [
                    Grasp::Waiting,
                    Grasp::Closed,
                    Grasp::Lifted,
                    Grasp::Released
                ],
                "episode {e}"
            );
        }
        let scene = EpisodeScene::new(EpisodeParams::draw(1, 0), 80, 64, 30.0);
        let f = scene.render(0.0);
        assert_eq!(f.data.len(), 80 * 64 * 3);
        assert_ne!(scene.render(0.0), scene.render(3.0));
    }
}
