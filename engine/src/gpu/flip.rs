//! Flips as index maps (the GPU side of `ops::flip`): the sequence is never
//! reversed in memory. Kernels that depend on token order (the causal conv1d
//! and the scan) read logical token `t` from physical row [`IndexMap::phys`]
//! and write their output at that row; per-token kernels need no map.

/// Logical → physical token order of one Mamba layer's sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexMap {
    /// Length of the reversible prefix (L1 in both the encoder, where it is
    /// the whole sequence, and the decoder, where the k action tokens after
    /// it never move).
    pub l_rev: usize,
    /// Whether the prefix is currently reversed.
    pub reversed: bool,
}

impl IndexMap {
    /// The identity over a prefix of `l_rev` tokens.
    pub fn identity(l_rev: usize) -> Self {
        Self {
            l_rev,
            reversed: false,
        }
    }

    /// The map after one more flip of the prefix.
    pub fn flipped(self) -> Self {
        Self {
            reversed: !self.reversed,
            ..self
        }
    }

    /// Physical row of logical token `t`.
    pub fn phys(&self, t: usize) -> usize {
        if self.reversed && t < self.l_rev {
            self.l_rev - 1 - t
        } else {
            t
        }
    }

    /// Reorder physical rows of width `width` into logical order (for
    /// traced stages read back from the device).
    pub fn to_logical(&self, rows: &[f32], width: usize) -> Vec<f32> {
        let n = rows.len() / width;
        (0..n)
            .flat_map(|t| {
                let p = self.phys(t);
                rows[p * width..(p + 1) * width].iter().copied()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::IndexMap;

    #[test]
    fn flip_twice_is_identity_and_suffix_never_moves() {
        let m = IndexMap::identity(5);
        assert_eq!(m.flipped().flipped(), m);
        let r = m.flipped();
        let order: Vec<usize> = (0..7).map(|t| r.phys(t)).collect();
        assert_eq!(order, vec![4, 3, 2, 1, 0, 5, 6]);
        let rows: Vec<f32> = (0..7).map(|v| v as f32).collect();
        assert_eq!(
            r.to_logical(&rows, 1),
            vec![4.0, 3.0, 2.0, 1.0, 0.0, 5.0, 6.0]
        );
    }
}
