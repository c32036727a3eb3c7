//! Command safety: joint-range clamping and a rate limit on commanded
//! positions.

use crate::protocol::{JOINT_RANGES_DEG, NUM_JOINTS, OPEN_POSITION_DEG};

/// Limits applied to every commanded position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    /// Allowed range per joint in degrees.
    pub ranges_deg: [(f32, f32); NUM_JOINTS],
    /// Largest commanded change per second, per joint.
    pub max_rate_deg_s: f32,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        SafetyLimits {
            ranges_deg: JOINT_RANGES_DEG,
            max_rate_deg_s: 300.0,
        }
    }
}

/// What [`SafetyLimits::apply`] had to change.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Limited {
    /// Some joint was outside its range (or not finite).
    pub clamped: bool,
    /// Some joint moved faster than the rate limit allows.
    pub rate_limited: bool,
}

impl SafetyLimits {
    /// Clamps `target` to the joint ranges (a non-finite value becomes the
    /// previous command) and limits its change from `previous` to
    /// `max_rate_deg_s × dt_s`. The result is always finite and in range:
    /// a non-finite `previous` counts as the open position, and a
    /// non-finite rate or `dt_s` as no movement.
    pub fn apply(
        &self,
        target: &[f32; NUM_JOINTS],
        previous: &[f32; NUM_JOINTS],
        dt_s: f32,
    ) -> ([f32; NUM_JOINTS], Limited) {
        let mut out = [0f32; NUM_JOINTS];
        let mut limited = Limited::default();
        let max_step = self.max_rate_deg_s * dt_s;
        let max_step = if max_step.is_finite() {
            max_step.max(0.0)
        } else {
            0.0
        };
        for j in 0..NUM_JOINTS {
            let (lo, hi) = self.ranges_deg[j];
            let prev = if previous[j].is_finite() {
                previous[j].clamp(lo, hi)
            } else {
                OPEN_POSITION_DEG[j].clamp(lo, hi)
            };
            let mut v = target[j];
            if !v.is_finite() {
                v = prev;
                limited.clamped = true;
            }
            if v < lo || v > hi {
                v = v.clamp(lo, hi);
                limited.clamped = true;
            }
            if (v - prev).abs() > max_step {
                v = prev + (v - prev).signum() * max_step;
                limited.rate_limited = true;
            }
            out[j] = v;
        }
        (out, limited)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamps_and_rate_limits() {
        let s = SafetyLimits::default();
        let prev = [0.0; 6];
        let (out, l) = s.apply(&[5.0, 200.0, -10.0, f32::NAN, 1.0, 20.0], &prev, 0.1);
        assert_eq!(out, [5.0, 30.0, 0.0, 0.0, 1.0, 0.0]);
        assert!(l.clamped && l.rate_limited);
        let (out, l) = s.apply(&[5.0, 5.0, 5.0, 5.0, 5.0, -5.0], &prev, 0.1);
        assert_eq!(out, [5.0, 5.0, 5.0, 5.0, 5.0, -5.0]);
        assert_eq!(l, Limited::default());
        let (out, _) = s.apply(
            &[0.0; 6],
            &[90.0, 90.0, 90.0, 90.0, 90.0, -90.0],
            1.0 / 30.0,
        );
        assert!((out[0] - 80.0).abs() < 1e-4);
        assert!((out[5] + 80.0).abs() < 1e-4);
    }

    #[test]
    fn never_returns_a_non_finite_command() {
        let s = SafetyLimits::default();
        let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 5.0];
        for dt in [f32::NAN, f32::INFINITY, 0.0, 0.033] {
            for prev in [[0.0; 6], bad] {
                let (out, _) = s.apply(&bad, &prev, dt);
                for (j, v) in out.iter().enumerate() {
                    let (lo, hi) = JOINT_RANGES_DEG[j];
                    assert!(v.is_finite() && *v >= lo && *v <= hi, "joint {j}: {v}");
                }
            }
        }
        let wild = SafetyLimits {
            max_rate_deg_s: f32::NAN,
            ..s
        };
        let (out, _) = wild.apply(&[50.0; 6], &[f32::NAN; 6], 0.033);
        assert!(out.iter().all(|v| v.is_finite()), "{out:?}");
    }
}
