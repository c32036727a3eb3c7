//! The fast twin of [`super::image_norm`]: each channel's `(x/255 - mean)/std`
//! folded into one multiply-add, `x·scale + offset`, over pieces of the
//! frame split across threads and compiled for the selected instruction
//! set (the reference divides twice per value, on one thread).

use rayon::prelude::*;

use super::image_norm::{IMAGENET_MEAN, IMAGENET_STD, check};
use super::isa::Isa;
use super::kernels::kernels;
use crate::error::EngineError;

/// Values per task: a whole number of pixels (about 0.1 ms of the
/// reference's work).
const PIECE: usize = 3 << 14;

/// Values per pass of the folded constants: 16 pixels, three 16-lane
/// vectors.
const PERIOD: usize = 48;

/// [`super::image_norm::normalize_imagenet`] on the `isa` path, with the
/// same checks (nothing is written on an error) and a result within an
/// ulp or two of it.
pub fn normalize_imagenet_fast(isa: Isa, frame: &[u8], out: &mut [f32]) -> Result<(), EngineError> {
    check(frame, out)?;
    let out = &mut out[..frame.len()];
    let k = kernels(isa);
    // SAFETY: the table's ISA runs here.
    let normalize_piece = |src: &[u8], dst: &mut [f32]| unsafe { (k.image_norm)(src, dst) };
    if frame.len() > PIECE {
        frame
            .par_chunks(PIECE)
            .zip(out.par_chunks_mut(PIECE))
            .for_each(|(src, dst)| normalize_piece(src, dst));
    } else {
        normalize_piece(frame, out);
    }
    Ok(())
}

/// `scale[c] = 1/(255·std[c])` and `offset[c] = -mean[c]/std[c]` (in f64),
/// repeated over [`PERIOD`] values so that value `i` of a run that starts
/// on a pixel uses entry `i`.
fn folded() -> ([f32; PERIOD], [f32; PERIOD]) {
    let scale = std::array::from_fn(|i| (1.0 / (255.0 * f64::from(IMAGENET_STD[i % 3]))) as f32);
    let offset = std::array::from_fn(|i| {
        (-f64::from(IMAGENET_MEAN[i % 3]) / f64::from(IMAGENET_STD[i % 3])) as f32
    });
    (scale, offset)
}

/// One piece (starting on a pixel): whole periods as fixed-size loops the
/// compiler vectorises, then the tail.
#[inline(always)]
pub(crate) fn piece_body(src: &[u8], dst: &mut [f32]) {
    let (scale, offset) = folded();
    let mut src_periods = src.chunks_exact(PERIOD);
    let mut dst_periods = dst.chunks_exact_mut(PERIOD);
    for (x, o) in (&mut src_periods).zip(&mut dst_periods) {
        for i in 0..PERIOD {
            o[i] = f32::from(x[i]) * scale[i] + offset[i];
        }
    }
    let (x, o) = (src_periods.remainder(), dst_periods.into_remainder());
    for (i, (x, o)) in x.iter().zip(o).enumerate() {
        *o = f32::from(*x) * scale[i] + offset[i];
    }
}
