//! Step 1: ImageNet normalisation of an RGB8 frame.

use super::{need, same};
use crate::error::EngineError;

/// ImageNet channel means.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `out[y,x,c] = (frame[y,x,c]/255 - mean[c]) / std[c]`, HWC in and out.
/// A frame that is not whole RGB pixels, or a shorter `out`, is an
/// [`EngineError::Shape`] (nothing is written).
pub fn normalize_imagenet(frame: &[u8], out: &mut [f32]) -> Result<(), EngineError> {
    check(frame, out)?;
    for (px, o) in frame.chunks_exact(3).zip(out.chunks_exact_mut(3)) {
        for c in 0..3 {
            o[c] = (px[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    Ok(())
}

/// The checks [`normalize_imagenet`] and its fast twin make: whole RGB
/// pixels, and an output of at least as many values.
pub(super) fn check(frame: &[u8], out: &[f32]) -> Result<(), EngineError> {
    same(
        "normalize_imagenet",
        "frame bytes (whole pixels)",
        0,
        frame.len() % 3,
    )?;
    need(
        "normalize_imagenet",
        "output values (at least)",
        Some(frame.len()),
        out.len(),
    )
}
