//! The fast twin of [`super::maxpool`]: output rows split across threads,
//! each compiled for the selected instruction set.

use rayon::prelude::*;

use super::isa::Isa;
use super::kernels::kernels;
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
    let (oh, ow, out_len) = super::maxpool::checked_shape(input.len(), h, w, c, out.len())?;
    if c == 0 {
        return Ok((oh, ow));
    }
    let k = kernels(isa);
    out[..out_len]
        .par_chunks_mut(ow * c)
        .enumerate()
        // SAFETY: the table's ISA runs here.
        .for_each(|(oy, row)| unsafe { (k.maxpool_row)(input, h, w, c, oy, row) });
    Ok((oh, ow))
}

#[inline(always)]
pub(crate) fn pool_row_body(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    oy: usize,
    row: &mut [f32],
) {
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
