//! The fast twin of [`super::maxpool`]: output rows split across threads,
//! each compiled for the selected instruction set.

use rayon::prelude::*;

use super::isa::{Isa, dispatch};
use crate::error::EngineError;

/// [`super::maxpool::maxpool_3x3_s2`] on the `isa` path, with the same
/// checks and result.
pub fn maxpool_3x3_s2_fast(
    isa: Isa,
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    let size = |n| super::conv2d::checked_out_size(n, 3, 2, 1);
    let bad = |name, expected, actual| EngineError::InputShape {
        name,
        expected,
        actual,
    };
    let (Some(oh), Some(ow)) = (size(h), size(w)) else {
        return Err(bad("maxpool input side", 1, h.min(w)));
    };
    let in_len = h.checked_mul(w).and_then(|p| p.checked_mul(c));
    if in_len != Some(input.len()) {
        return Err(bad(
            "maxpool input",
            in_len.unwrap_or(usize::MAX),
            input.len(),
        ));
    }
    let out_len = oh * ow * c;
    if out.len() < out_len {
        return Err(bad("maxpool output buffer", out_len, out.len()));
    }
    if c == 0 {
        return Ok((oh, ow));
    }
    out[..out_len]
        .par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(oy, row)| pool_row(isa, input, h, w, c, oy, row));
    Ok((oh, ow))
}

dispatch!(
    pool_row,
    pool_row_body,
    (input: &[f32], h: usize, w: usize, c: usize, oy: usize, row: &mut [f32])
);

#[inline(always)]
fn pool_row_body(input: &[f32], h: usize, w: usize, c: usize, oy: usize, row: &mut [f32]) {
    row.fill(f32::NEG_INFINITY);
    for (ox, dst) in row.chunks_exact_mut(c).enumerate() {
        for ky in 0..3 {
            let iy = (2 * oy + ky) as isize - 1;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            for kx in 0..3 {
                let ix = (2 * ox + kx) as isize - 1;
                if ix < 0 || ix >= w as isize {
                    continue;
                }
                let src = &input[(iy as usize * w + ix as usize) * c..][..c];
                dst.iter_mut().zip(src).for_each(|(d, s)| *d = d.max(*s));
            }
        }
    }
}
