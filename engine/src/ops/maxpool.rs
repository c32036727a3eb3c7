//! Step 2's pooling: 3×3 max-pool, stride 2, padding 1 (ResNet's stem), HWC.

use autograsp_loaders::plan::{MapShape, POOL_WINDOW};

use crate::error::EngineError;

/// Pool `input` (`h×w×c`) into `out`; padding never wins the max (it is
/// -∞, as in PyTorch). Returns `(oh, ow)`, or [`EngineError::Shape`]
/// when `input` or `out` does not hold the sizes the call needs.
pub fn maxpool_3x3_s2(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    let (oh, ow, out_len) = checked_shape(input.len(), h, w, c, out.len())?;
    let out = &mut out[..out_len];
    out.fill(f32::NEG_INFINITY);
    for oy in 0..oh {
        for ox in 0..ow {
            let dst = &mut out[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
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
    Ok((oh, ow))
}

/// The output `(oh, ow, oh·ow·c)` of ResNet's 3×3/2 pad-1 max pool on an
/// `h×w×c` input of `input_len` values, or an error naming the input, its
/// side or the output buffer (shared by the reference and the fast pool).
pub(crate) fn checked_shape(
    input_len: usize,
    h: usize,
    w: usize,
    c: usize,
    out_len: usize,
) -> Result<(usize, usize, usize), EngineError> {
    let bad = |operand, expected, actual| EngineError::shape("maxpool", operand, expected, actual);
    let Some((oh, ow)) = POOL_WINDOW.out_hw(h, w) else {
        return Err(bad("input side (at least)", 1, h.min(w)));
    };
    let in_len = h.checked_mul(w).and_then(|p| p.checked_mul(c));
    if in_len != Some(input_len) {
        return Err(bad("input values", in_len.unwrap_or(usize::MAX), input_len));
    }
    let needed = MapShape::new(oh, ow, c).checked_len().unwrap_or(usize::MAX);
    if out_len < needed {
        return Err(bad("output buffer values (at least)", needed, out_len));
    }
    Ok((oh, ow, needed))
}
