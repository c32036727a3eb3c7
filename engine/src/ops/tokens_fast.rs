//! The fast twin of [`super::tokens::assemble_tokens`]: the latent, proprio
//! and image projections on the packed kernels of [`super::conv2d_fast`]
//! (weights packed once at load; the reference repacks them per call in the
//! gemm crate), with the reference's checks.

use super::conv2d_fast::{PackedConv, linear_fast};
use super::isa::Isa;
use super::tokens::check_layout;
use crate::error::EngineError;

/// The projections of step 4, packed, and the positional embedding.
pub struct TokenWeightsFast<'a> {
    /// `latent_proj`.
    pub latent_proj: &'a PackedConv,
    /// `proprio_proj`.
    pub proprio_proj: &'a PackedConv,
    /// `image_proj`.
    pub image_proj: &'a PackedConv,
    /// `[L1, d]`.
    pub pos_embed: &'a [f32],
}

/// [`super::tokens::assemble_tokens`] on the `isa` path: the same result
/// to within rounding, and the same errors (nothing is written on one).
pub fn assemble_tokens_fast(
    isa: Isa,
    w: &TokenWeightsFast<'_>,
    z: &[f32],
    hn: &[f32],
    p: usize,
    image: &[f32],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let d = w.latent_proj.cout;
    let feat = w.image_proj.cin;
    let n_img = check_layout(
        [d, w.proprio_proj.cout, w.image_proj.cout],
        feat,
        p,
        image.len(),
        out.len(),
        w.pos_embed.len(),
    )?;
    let (head, rest) = out.split_at_mut(d);
    let (prop, img) = rest.split_at_mut(p * d);
    let (lat, pro) = (w.latent_proj, w.proprio_proj);
    linear_fast(isa, z, 1, lat.cin, lat, head, d, false)?;
    linear_fast(isa, hn, p, pro.cin, pro, prop, d, false)?;
    linear_fast(isa, image, n_img, feat, w.image_proj, img, d, false)?;
    out.iter_mut().zip(w.pos_embed).for_each(|(o, e)| *o += e);
    Ok(())
}
