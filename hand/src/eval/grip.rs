//! The object of one evaluation trial: whether it is between the fingers,
//! grasped, held, dropped or released, decided from the simulated hand's
//! contact forces against the object's weight.
//!
//! The grip holds the object while the friction of an opposed grasp,
//! `2 μ min(F_thumb, F_fingers)` ([`FRICTION`], the thumb flexor's normal
//! force against the sum of the four fingers'), is at least its weight.
//! On the table the object needs no grip; lifted off it (the scripted arm
//! raised the hand) without that grip it falls.

use super::Phase;
use crate::sim::VirtualObject;
use crate::teleop::scripted::{EpisodeParams, Geometry, OFF_TABLE_EDGE};

/// Friction coefficient between the fingertips and the object.
pub const FRICTION: f32 = 0.5;
/// The object is between the fingers while its image is at least this
/// fraction of its grasp size (the arm has brought the hand to it, and has
/// not withdrawn it yet).
pub const REACH_FRACTION: f64 = 0.85;
/// A finger more than this far past the contact angle when the object
/// comes into reach has closed on air: the object is pushed away.
pub const BLOCK_MARGIN_DEG: f32 = 2.0;

/// What the grip can carry, newtons, from the five fingers' normal forces.
pub fn grip_capacity_n(normal_n: &[f32; 5]) -> f32 {
    let fingers: f32 = normal_n[..4].iter().sum();
    let thumb = normal_n[4];
    2.0 * FRICTION * fingers.min(thumb)
}

/// Where the object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// Not between the fingers yet.
    Away,
    /// Between the fingers (on the table or in the grip).
    InReach,
    /// Pushed away by a hand that was closed when it came.
    Blocked,
    /// Fell from the grip while lifted.
    Dropped,
    /// Left behind on the table by the withdrawing hand.
    LeftBehind,
    /// Carried off by a hand that withdrew without letting go.
    CarriedOff,
}

/// One trial's object and its events.
#[derive(Debug, Clone)]
pub struct ObjectSim {
    params: EpisodeParams,
    /// Where it is now.
    pub place: Place,
    /// Whether it was lifted in the grip at some point.
    pub was_lifted: bool,
    /// Seconds into the trial of the first step it was held.
    pub first_held_s: Option<f64>,
    /// Seconds into the trial of its set-down on the table after a lift.
    pub touchdown_s: Option<f64>,
    /// Seconds into the trial when the hand let go after the set-down.
    pub released_s: Option<f64>,
    /// Seconds into the trial when it fell.
    pub dropped_s: Option<f64>,
}

impl ObjectSim {
    /// The object of `params`, away from the hand.
    pub fn new(params: EpisodeParams) -> Self {
        ObjectSim {
            params,
            place: Place::Away,
            was_lifted: false,
            first_held_s: None,
            touchdown_s: None,
            released_s: None,
            dropped_s: None,
        }
    }

    /// The simulator's object while it is between the fingers.
    pub fn between_fingers(&self) -> Option<VirtualObject> {
        (self.place == Place::InReach).then(|| self.params.object())
    }

    /// Before the physics step at `t` s with the arm at `g`: moves the
    /// object into or out of reach given the fingers' `positions_deg`.
    pub fn before_step(&mut self, t: f64, g: &Geometry, phase: Phase, positions_deg: &[f32]) {
        let reach = g.radius >= REACH_FRACTION * self.params.radius;
        match self.place {
            Place::Away if reach && phase == Phase::Reach => {
                let contact = self.params.object().contact_angle_deg(0).unwrap_or(100.0);
                let closed = positions_deg
                    .iter()
                    .take(5)
                    .any(|p| *p > contact + BLOCK_MARGIN_DEG);
                self.place = if closed {
                    Place::Blocked
                } else {
                    Place::InReach
                };
            }
            Place::InReach if !reach && phase == Phase::Withdraw => {
                // The hand leaves: the object stays on the table unless the
                // grip still holds it.
                self.place = if self.released_s.is_some() {
                    Place::LeftBehind
                } else {
                    Place::CarriedOff
                };
            }
            _ => {}
        }
        let _ = t;
    }

    /// The load the grip carries at `g`, newtons: the weight while the
    /// object is in reach and the hand is off the table.
    pub fn load_n(&self, g: &Geometry) -> f32 {
        if self.place == Place::InReach && g.edge > OFF_TABLE_EDGE {
            self.params.weight_n
        } else {
            0.0
        }
    }

    /// After the physics step ending at `t` s: the grip's `capacity_n`
    /// and whether any finger touches decide what happened.
    pub fn after_step(&mut self, t: f64, g: &Geometry, capacity_n: f32, touching: bool) {
        if self.place != Place::InReach {
            return;
        }
        let held = capacity_n >= self.params.weight_n;
        let lifted = g.edge > OFF_TABLE_EDGE;
        if held && self.first_held_s.is_none() {
            self.first_held_s = Some(t);
        }
        if lifted {
            if held {
                self.was_lifted = true;
            } else {
                self.place = Place::Dropped;
                self.dropped_s = Some(t);
            }
            return;
        }
        if self.was_lifted && self.touchdown_s.is_none() {
            self.touchdown_s = Some(t);
        }
        if self.touchdown_s.is_some() && self.released_s.is_none() && !touching {
            self.released_s = Some(t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capacity_needs_thumb_and_fingers() {
        assert_eq!(grip_capacity_n(&[3.0, 3.0, 0.0, 0.0, 0.0]), 0.0);
        assert_eq!(grip_capacity_n(&[0.0, 0.0, 0.0, 0.0, 4.0]), 0.0);
        assert_eq!(grip_capacity_n(&[1.0, 1.0, 1.0, 1.0, 5.0]), 4.0);
        assert_eq!(grip_capacity_n(&[2.0, 2.0, 2.0, 2.0, 5.0]), 5.0);
    }
}
