//! Sequence flips: the encoder's full flip and the decoder's conditional
//! flip of the first L1 tokens.

use super::need;
use crate::error::EngineError;

/// Reverse the order of the `rows` tokens (each `d` wide) of `x` in place;
/// an `x` shorter than `rows×d` is an [`EngineError::Shape`].
pub fn flip(x: &mut [f32], rows: usize, d: usize) -> Result<(), EngineError> {
    need("flip", "values (at least)", rows.checked_mul(d), x.len())?;
    let (mut i, mut j) = (0, rows);
    while i + 1 < j {
        j -= 1;
        let (a, b) = x.split_at_mut(j * d);
        a[i * d..(i + 1) * d].swap_with_slice(&mut b[..d]);
        i += 1;
    }
    Ok(())
}

/// Reverse the first `l1` tokens only; the rest keep their place (the
/// checks of [`flip`]).
pub fn conditional_flip(x: &mut [f32], l1: usize, d: usize) -> Result<(), EngineError> {
    flip(x, l1, d)
}

/// Where token `i < rows` of a flipped sequence of `rows` came from (the
/// index map kernels use instead of copying), for tests (cargo feature
/// `testing`).
#[cfg(any(test, feature = "testing"))]
pub fn flipped_index(i: usize, rows: usize) -> usize {
    rows - 1 - i
}
