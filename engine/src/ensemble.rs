//! The run-time temporal ensemble of `shared/spec/MODEL.md`.
//!
//! Every policy run at control step `s` yields a chunk of `k` actions for
//! steps `s, s+1, …, s+k-1`. The command for step `t` combines every chunk
//! that predicted step `t`: the chunk from step `t-i` contributes its entry
//! `i`. Contributions are weighted `exp(-m·rank)` where the *oldest*
//! prediction has rank 0 (ACT's convention), and the weights are normalised
//! to sum to 1.

use std::collections::VecDeque;

use thiserror::Error;

/// The most actions per chunk an ensemble accepts (MODEL.md's `k` is 20).
pub const MAX_CHUNK: usize = 4096;
/// The most values per action an ensemble accepts (the hand has 6 joints).
pub const MAX_JOINTS: usize = 4096;

/// Errors from building or feeding a [`TemporalEnsemble`].
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EnsembleError {
    /// Chunk length or joint count of zero or above [`MAX_CHUNK`] /
    /// [`MAX_JOINTS`], or an `m` that is negative or not finite.
    #[error(
        "invalid ensemble parameters: chunk {chunk}, joints {joints}, m {m} (expected chunk and joints in 1..=4096 and a finite m ≥ 0)"
    )]
    InvalidParameters {
        /// Actions per chunk.
        chunk: usize,
        /// Values per action.
        joints: usize,
        /// Weight decay.
        m: f32,
    },
    /// A chunk whose value count is not `chunk × joints`.
    #[error("chunk has {got} values, expected {expected} (chunk × joints)")]
    WrongChunkSize {
        /// `chunk × joints`.
        expected: usize,
        /// Values supplied.
        got: usize,
    },
    /// A chunk containing NaN or infinity.
    #[error("chunk predicted at step {step} contains a non-finite value")]
    NonFinite {
        /// Step the chunk was predicted at.
        step: u64,
    },
}

/// Whether a chunk of `k` actions starting at `start` ends before `step`
/// (covers none of `step`, `step + 1`, …), without overflow near `u64::MAX`.
fn ends_before(start: u64, k: u64, step: u64) -> bool {
    start <= step && step - start >= k
}

#[derive(Debug, Clone)]
struct Chunk {
    start: u64,
    values: Vec<f32>,
}

/// Combines overlapping action chunks into one command per control step.
#[derive(Debug, Clone)]
pub struct TemporalEnsemble {
    m: f32,
    chunk: usize,
    joints: usize,
    /// Chunks ordered by start step, oldest first.
    chunks: VecDeque<Chunk>,
    /// Start step and final action of the newest chunk pushed.
    last: Option<(u64, Vec<f32>)>,
}

impl TemporalEnsemble {
    /// An empty ensemble for chunks of `chunk` actions of `joints` values,
    /// with weight decay `m` (MODEL.md's default is 0.01). A negative `m`
    /// would weight the newest chunk most and an infinite one only the
    /// oldest: both are refused, as is NaN.
    pub fn new(m: f32, chunk: usize, joints: usize) -> Result<Self, EnsembleError> {
        let sizes_ok = (1..=MAX_CHUNK).contains(&chunk) && (1..=MAX_JOINTS).contains(&joints);
        if !sizes_ok || !m.is_finite() || m < 0.0 {
            return Err(EnsembleError::InvalidParameters { chunk, joints, m });
        }
        Ok(TemporalEnsemble {
            m,
            chunk,
            joints,
            chunks: VecDeque::with_capacity(chunk + 1),
            last: None,
        })
    }

    /// Actions per chunk (`k`).
    pub fn chunk_len(&self) -> usize {
        self.chunk
    }

    /// Values per action (`J`).
    pub fn joints(&self) -> usize {
        self.joints
    }

    /// Adds the chunk predicted from the observation of step `start`
    /// (`chunk × joints` values, row-major, entry 0 for step `start`). A
    /// chunk for a step already held replaces it. Chunks that end before
    /// the newest chunk's start are dropped. A refused chunk changes
    /// nothing.
    pub fn push(&mut self, start: u64, values: &[f32]) -> Result<(), EnsembleError> {
        let expected = self.chunk * self.joints;
        if values.len() != expected {
            return Err(EnsembleError::WrongChunkSize {
                expected,
                got: values.len(),
            });
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(EnsembleError::NonFinite { step: start });
        }
        if self.last.as_ref().is_none_or(|(s, _)| start >= *s) {
            let final_row = &values[(self.chunk - 1) * self.joints..];
            self.last = Some((start, final_row.to_vec()));
        }
        let chunk = Chunk {
            start,
            values: values.to_vec(),
        };
        match self.chunks.iter().position(|c| c.start >= start) {
            Some(i) if self.chunks[i].start == start => self.chunks[i] = chunk,
            Some(i) => self.chunks.insert(i, chunk),
            None => self.chunks.push_back(chunk),
        }
        // Commands are asked at or after the newest chunk's start, so a
        // chunk ending before it can never contribute: dropping it bounds
        // the held chunks to `k` even when no command is asked.
        if let Some(&(newest, _)) = self.last.as_ref() {
            let k = self.chunk as u64;
            while self
                .chunks
                .front()
                .is_some_and(|c| ends_before(c.start, k, newest))
            {
                self.chunks.pop_front();
            }
        }
        Ok(())
    }

    /// Number of held chunks that predict step `step`.
    pub fn contributors(&self, step: u64) -> usize {
        self.chunks.iter().filter(|c| self.covers(c, step)).count()
    }

    fn covers(&self, c: &Chunk, step: u64) -> bool {
        c.start <= step && step - c.start < self.chunk as u64
    }

    /// The ensembled action for step `step`, or `None` if no held chunk
    /// predicts it. Chunks that cannot contribute to `step` or any later
    /// step are dropped, so steps must be asked in non-decreasing order.
    pub fn command(&mut self, step: u64) -> Option<Vec<f32>> {
        let k = self.chunk as u64;
        while self
            .chunks
            .front()
            .is_some_and(|c| ends_before(c.start, k, step))
        {
            self.chunks.pop_front();
        }
        let mut out = vec![0f32; self.joints];
        let mut total = 0f64;
        let mut rank = 0u32;
        // Oldest first: rank 0 gets weight 1.
        for c in self.chunks.iter().filter(|c| self.covers(c, step)) {
            let w = (-f64::from(self.m) * f64::from(rank)).exp();
            let i = (step - c.start) as usize;
            let row = &c.values[i * self.joints..(i + 1) * self.joints];
            for (o, v) in out.iter_mut().zip(row) {
                *o += (w * f64::from(*v)) as f32;
            }
            total += w;
            rank += 1;
        }
        if rank == 0 {
            return None;
        }
        for o in &mut out {
            *o = (f64::from(*o) / total) as f32;
        }
        Some(out)
    }

    /// The final action of the newest chunk pushed (its furthest
    /// prediction), kept after the chunk expires: the target to hold when a
    /// slow policy leaves steps that no chunk covers.
    pub fn last_target(&self) -> Option<&[f32]> {
        self.last.as_ref().map(|(_, v)| v.as_slice())
    }

    /// Forgets every chunk.
    pub fn clear(&mut self) {
        self.chunks.clear();
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    /// k = 3, J = 2, m = ln 2: weights 1, 1/2, 1/4 before normalisation.
    #[test]
    fn hand_computed_example() {
        let m = std::f32::consts::LN_2;
        let mut e = TemporalEnsemble::new(m, 3, 2).unwrap();
        // Chunk from step 0: entries for steps 0, 1, 2.
        e.push(0, &[0.0, 10.0, 1.0, 11.0, 2.0, 12.0]).unwrap();
        assert_eq!(e.command(0), Some(vec![0.0, 10.0]));
        // Chunk from step 1: entries for steps 1, 2, 3.
        e.push(1, &[4.0, 20.0, 5.0, 21.0, 6.0, 22.0]).unwrap();
        // Step 1: chunk0[1] = (1, 11) rank 0 weight 1, chunk1[0] = (4, 20)
        // rank 1 weight 1/2 → ((1 + 2)/1.5, (11 + 10)/1.5) = (2, 14).
        let c = e.command(1).unwrap();
        assert!(close(c[0], 2.0) && close(c[1], 14.0), "{c:?}");
        // Chunk from step 2.
        e.push(2, &[8.0, 40.0, 9.0, 41.0, 10.0, 42.0]).unwrap();
        // Step 2: chunk0[2] = (2, 12) w 1, chunk1[1] = (5, 21) w 1/2,
        // chunk2[0] = (8, 40) w 1/4; total 7/4.
        // x = (2 + 2.5 + 2) / 1.75 = 3.7142857; y = (12 + 10.5 + 10) / 1.75 = 18.571428.
        let c = e.command(2).unwrap();
        assert!(close(c[0], 6.5 / 1.75) && close(c[1], 32.5 / 1.75), "{c:?}");
        assert_eq!(e.contributors(2), 3);
        // Step 3: chunk0 expired; chunk1[2] = (6, 22) w 1, chunk2[1] = (9, 41) w 1/2.
        let c = e.command(3).unwrap();
        assert!(
            close(c[0], (6.0 + 4.5) / 1.5) && close(c[1], (22.0 + 20.5) / 1.5),
            "{c:?}"
        );
        assert_eq!(e.contributors(3), 2);
        // Step 5: only chunk2 would have covered 2..=4: nothing left, but
        // the newest chunk's final action is still known.
        assert_eq!(e.command(5), None);
        assert_eq!(e.last_target(), Some(&[10.0, 42.0][..]));
    }

    #[test]
    fn default_m_weights_oldest_most() {
        let mut e = TemporalEnsemble::new(0.01, 20, 1).unwrap();
        e.push(0, &[0.0; 20]).unwrap();
        e.push(1, &[100.0; 20]).unwrap();
        // Weights 1 and e^-0.01: slightly below the midpoint.
        let w1 = (-0.01f64).exp();
        let want = (100.0 * w1 / (1.0 + w1)) as f32;
        let c = e.command(1).unwrap();
        assert!(close(c[0], want), "{c:?} vs {want}");
        assert!(c[0] < 50.0);
    }

    #[test]
    fn late_chunk_and_gaps() {
        let mut e = TemporalEnsemble::new(0.0, 4, 1).unwrap();
        // A chunk whose inference finished late still serves later steps.
        e.push(10, &[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(e.command(12), Some(vec![3.0]));
        // Out-of-order insertion keeps age order; same start replaces.
        e.push(11, &[7.0, 7.0, 7.0, 7.0]).unwrap();
        e.push(11, &[5.0, 5.0, 5.0, 5.0]).unwrap();
        assert_eq!(e.contributors(13), 2);
        assert_eq!(e.command(13), Some(vec![4.5]));
        assert_eq!(e.command(14), Some(vec![5.0]));
        assert_eq!(e.command(15), None);
        // An older chunk arriving late does not replace the newest target.
        e.push(20, &[1.0; 4]).unwrap();
        e.push(18, &[2.0; 4]).unwrap();
        assert_eq!(e.last_target(), Some(&[1.0][..]));
        e.clear();
        assert_eq!(e.command(20), None);
        assert_eq!(e.last_target(), None);
    }

    #[test]
    fn holds_at_most_k_chunks_without_commands() {
        let mut e = TemporalEnsemble::new(0.0, 3, 1).unwrap();
        for s in 0..1000 {
            e.push(s, &[s as f32; 3]).unwrap();
        }
        assert_eq!(e.chunks.len(), 3);
        // Steps 997..=999 cover 999: mean of the three held chunks.
        assert_eq!(e.contributors(999), 3);
        assert_eq!(e.command(999), Some(vec![998.0]));
        // u64 starts near the end of the range do not overflow.
        e.push(u64::MAX - 1, &[1.0; 3]).unwrap();
        assert_eq!(e.command(u64::MAX), Some(vec![1.0]));
    }

    #[test]
    fn rejects_bad_input() {
        assert!(TemporalEnsemble::new(0.01, 0, 6).is_err());
        assert!(TemporalEnsemble::new(0.01, 2, 0).is_err());
        assert!(TemporalEnsemble::new(0.01, MAX_CHUNK + 1, 6).is_err());
        assert!(TemporalEnsemble::new(0.01, 2, MAX_JOINTS + 1).is_err());
        assert!(TemporalEnsemble::new(0.01, MAX_CHUNK, MAX_JOINTS).is_ok());
        for m in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.01, -1e-30] {
            assert_eq!(
                TemporalEnsemble::new(m, 2, 6)
                    .map(|_| ())
                    .unwrap_err()
                    .to_string(),
                EnsembleError::InvalidParameters {
                    chunk: 2,
                    joints: 6,
                    m
                }
                .to_string(),
                "m = {m}"
            );
        }
        assert!(TemporalEnsemble::new(0.0, 2, 6).is_ok());
        let mut e = TemporalEnsemble::new(0.01, 2, 2).unwrap();
        assert_eq!(
            e.push(0, &[1.0; 3]),
            Err(EnsembleError::WrongChunkSize {
                expected: 4,
                got: 3
            })
        );
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert_eq!(
                e.push(3, &[1.0, 0.0, bad, 0.0]),
                Err(EnsembleError::NonFinite { step: 3 })
            );
        }
        // A refused chunk leaves the ensemble as it was.
        assert_eq!(e.command(3), None);
        assert_eq!(e.last_target(), None);
        assert_eq!(e.chunk_len(), 2);
        assert_eq!(e.joints(), 2);
    }
}
