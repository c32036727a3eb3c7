//! The one tolerance comparison of the workspace: a candidate tensor
//! against a reference, as the largest absolute difference relative to the
//! reference's largest magnitude. `verify` (the CLI), the fixture and
//! kernel tests and the GPU tests all judge numbers with it.

/// How far `candidate` is from `reference`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Comparison {
    /// `max |candidate - reference|`; infinite where a value on either side
    /// is not finite, or the lengths differ.
    pub max_abs: f32,
    /// `max |reference|` (0 for an empty or all-zero reference).
    pub scale: f32,
    /// `max_abs / scale`, or `max_abs` itself where the reference is all
    /// zeros; infinite where `max_abs` is.
    pub relative: f32,
    /// The index of the (first) largest difference; `None` for empty
    /// tensors or different lengths.
    pub worst: Option<usize>,
}

impl Comparison {
    /// True when the relative error is at most `rel_to_max` (never for an
    /// infinite or NaN error).
    pub fn within(&self, rel_to_max: f32) -> bool {
        self.relative <= rel_to_max
    }
}

/// Compare `candidate` with `reference` ([`Comparison`]).
pub fn compare(candidate: &[f32], reference: &[f32]) -> Comparison {
    let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    if candidate.len() != reference.len() {
        return Comparison {
            max_abs: f32::INFINITY,
            scale,
            relative: f32::INFINITY,
            worst: None,
        };
    }
    let mut worst = None;
    let mut max_abs = 0f32;
    for (i, (c, r)) in candidate.iter().zip(reference).enumerate() {
        // A non-finite value on either side is an infinite difference.
        let d = if c.is_finite() && r.is_finite() {
            (c - r).abs()
        } else {
            f32::INFINITY
        };
        if worst.is_none() || d > max_abs {
            max_abs = d;
            worst = Some(i);
        }
    }
    let relative = if !max_abs.is_finite() {
        f32::INFINITY
    } else if scale > 0.0 {
        max_abs / scale
    } else {
        max_abs
    };
    Comparison {
        max_abs,
        scale,
        relative,
        worst,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_to_the_largest_reference_magnitude() {
        let c = compare(&[1.0, 2.5, -4.0], &[1.0, 2.0, -4.0]);
        assert_eq!((c.max_abs, c.scale, c.relative), (0.5, 4.0, 0.125));
        assert_eq!(c.worst, Some(1));
        assert!(c.within(0.125) && !c.within(0.1));
    }

    #[test]
    fn an_all_zero_reference_is_judged_absolutely() {
        let c = compare(&[0.0, -1e-3], &[0.0, 0.0]);
        assert_eq!((c.relative, c.worst), (1e-3, Some(1)));
        let same = compare(&[], &[]);
        assert_eq!((same.relative, same.worst), (0.0, None));
    }

    #[test]
    fn non_finite_values_and_other_lengths_never_pass() {
        for (cand, refr) in [
            (vec![f32::NAN, 1.0], vec![0.0, 1.0]),
            (vec![0.0, 1.0], vec![f32::INFINITY, 1.0]),
            (vec![0.0], vec![0.0, 1.0]),
        ] {
            let c = compare(&cand, &refr);
            assert!(c.relative.is_infinite(), "{cand:?} against {refr:?}");
            assert!(!c.within(f32::MAX));
        }
        assert_eq!(compare(&[f32::NAN, 1.0], &[0.0, 1.0]).worst, Some(0));
    }
}
