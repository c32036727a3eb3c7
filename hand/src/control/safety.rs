//! Command safety: joint-range clamping and a rate limit on commanded
//! positions.

use crate::protocol::{JOINT_RANGES_DEG, NUM_JOINTS};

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
    /// `max_rate_deg_s × dt_s`.
    pub fn apply(
        &self,
        target: &[f32; NUM_JOINTS],
        previous: &[f32; NUM_JOINTS],
        dt_s: f32,
    ) -> ([f32; NUM_JOINTS], Limited) {
        let mut out = [0f32; NUM_JOINTS];
        let mut limited = Limited::default();
        let max_step = (self.max_rate_deg_s * dt_s).max(0.0);
        for j in 0..NUM_JOINTS {
            let (lo, hi) = self.ranges_deg[j];
            let mut v = target[j];
            if !v.is_finite() {
                v = previous[j];
                limited.clamped = true;
            }
            if v < lo || v > hi {
                v = v.clamp(lo, hi);
                limited.clamped = true;
            }
            let prev = previous[j].clamp(lo, hi);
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
}
