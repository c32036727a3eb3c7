//! Proprioception from the hand's replies: the zero-drift force calibration
//! and the ring buffer of the last `p` samples the policy sees.

use std::collections::VecDeque;

use crate::protocol::{NUM_JOINTS, NUM_TOUCH, Reply};

/// Width of one proprioception sample: 6 joint positions (degrees) then 30
/// force-sensor readings.
pub const PROPRIO_WIDTH: usize = NUM_JOINTS + NUM_TOUCH;

/// Per-site force-sensor offsets measured with the hand open and
/// subtracted from every later reading (the seed's zero-drift calibration).
#[derive(Debug, Clone, PartialEq)]
pub struct ForceCalibration {
    /// Offset per touch site, in raw sensor counts.
    pub offsets: [f32; NUM_TOUCH],
    /// Replies the offsets were averaged over (0 = uncalibrated).
    pub samples: usize,
}

impl Default for ForceCalibration {
    fn default() -> Self {
        ForceCalibration {
            offsets: [0.0; NUM_TOUCH],
            samples: 0,
        }
    }
}

impl ForceCalibration {
    /// Averages the touch readings of `replies` (those without touch data
    /// are ignored).
    pub fn from_replies<'a>(replies: impl IntoIterator<Item = &'a Reply>) -> Self {
        let mut sum = [0f64; NUM_TOUCH];
        let mut n = 0usize;
        for touch in replies.into_iter().filter_map(Reply::touch_raw) {
            for (s, t) in sum.iter_mut().zip(touch) {
                *s += f64::from(*t);
            }
            n += 1;
        }
        let mut offsets = [0f32; NUM_TOUCH];
        if n > 0 {
            for (o, s) in offsets.iter_mut().zip(sum) {
                *o = (s / n as f64) as f32;
            }
        }
        ForceCalibration {
            offsets,
            samples: n,
        }
    }

    /// One proprioception sample from a reply: joint degrees, then the
    /// calibrated force readings (raw counts minus offset, never below 0).
    /// `None` when the reply carries no touch data (a V3 reply): the policy
    /// needs the forces, and zeros in their place would mislead it.
    pub fn sample(&self, reply: &Reply) -> Option<[f32; PROPRIO_WIDTH]> {
        let touch = reply.touch_raw()?;
        let mut out = [0f32; PROPRIO_WIDTH];
        out[..NUM_JOINTS].copy_from_slice(&reply.positions_deg());
        for (i, t) in touch.iter().enumerate() {
            out[NUM_JOINTS + i] = (f32::from(*t) - self.offsets[i]).max(0.0);
        }
        Some(out)
    }
}

/// The last `p` proprioception samples, oldest first. Until `p` samples
/// exist the first one is repeated in front, as the model expects a full
/// history from the first step.
#[derive(Debug, Clone)]
pub struct ProprioHistory {
    capacity: usize,
    samples: VecDeque<[f32; PROPRIO_WIDTH]>,
}

impl ProprioHistory {
    /// An empty history of `p` samples (`p ≥ 1`).
    pub fn new(p: usize) -> Self {
        let capacity = p.max(1);
        ProprioHistory {
            capacity,
            samples: VecDeque::with_capacity(capacity),
        }
    }

    /// Appends the newest sample, dropping the oldest beyond `p`.
    pub fn push(&mut self, sample: [f32; PROPRIO_WIDTH]) {
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(sample);
    }

    /// The newest sample, if any.
    pub fn latest(&self) -> Option<&[f32; PROPRIO_WIDTH]> {
        self.samples.back()
    }

    /// Samples pushed so far, at most `p`.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no sample was pushed yet.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The `p×36` window, oldest row first, padded at the front with the
    /// first sample; `None` before any sample.
    pub fn window(&self) -> Option<Vec<f32>> {
        let first = self.samples.front()?;
        let mut out = Vec::with_capacity(self.capacity * PROPRIO_WIDTH);
        for _ in self.samples.len()..self.capacity {
            out.extend_from_slice(first);
        }
        for s in &self.samples {
            out.extend_from_slice(s);
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{ReplyData, position_to_raw};

    fn reply(pos: f32, touch: u16) -> Reply {
        Reply {
            header: 0x10,
            positions: [position_to_raw(pos); NUM_JOINTS],
            data: ReplyData::V1 {
                currents: [0; NUM_JOINTS],
                touch: [touch; NUM_TOUCH],
            },
            status: 0,
        }
    }

    #[test]
    fn calibration_removes_drift() {
        let open = [reply(0.0, 10), reply(0.0, 14), reply(0.0, 12)];
        let cal = ForceCalibration::from_replies(&open);
        assert_eq!(cal.samples, 3);
        assert!(cal.offsets.iter().all(|o| (*o - 12.0).abs() < 1e-6));
        let s = cal.sample(&reply(30.0, 112)).unwrap();
        assert!((s[0] - 30.0).abs() < 0.01);
        assert!(s[NUM_JOINTS..].iter().all(|f| (*f - 100.0).abs() < 1e-4));
        // Below the offset reads 0, not negative.
        assert!(
            cal.sample(&reply(0.0, 3)).unwrap()[NUM_JOINTS..]
                .iter()
                .all(|f| *f == 0.0)
        );
    }

    #[test]
    fn a_reply_without_touch_gives_no_sample() {
        let mut r = reply(10.0, 50);
        r.data = ReplyData::V3 {
            currents: [0; NUM_JOINTS],
            rotor_velocities: [0; NUM_JOINTS],
        };
        assert!(ForceCalibration::default().sample(&r).is_none());
    }

    #[test]
    fn history_repeats_first_until_full() {
        let mut h = ProprioHistory::new(3);
        assert!(h.window().is_none());
        let mk = |v: f32| [v; PROPRIO_WIDTH];
        h.push(mk(1.0));
        let w = h.window().unwrap();
        assert_eq!(w.len(), 3 * PROPRIO_WIDTH);
        assert!(w.iter().all(|v| *v == 1.0));
        h.push(mk(2.0));
        let w = h.window().unwrap();
        assert_eq!(w[0], 1.0);
        assert_eq!(w[PROPRIO_WIDTH], 1.0);
        assert_eq!(w[2 * PROPRIO_WIDTH], 2.0);
        h.push(mk(3.0));
        h.push(mk(4.0));
        let w = h.window().unwrap();
        let rows: Vec<f32> = w.chunks(PROPRIO_WIDTH).map(|r| r[0]).collect();
        assert_eq!(rows, vec![2.0, 3.0, 4.0]);
        assert_eq!(h.len(), 3);
        assert_eq!(h.latest().unwrap()[0], 4.0);
    }
}
