//! Step 4: the token sequence `[latent] ++ [proprio × p] ++ [image × Hf·Wf]`
//! plus `pos_embed`.

use super::linear::{LinearWeights, linear};
use super::{need, same};
use crate::error::EngineError;

/// `hn = (h - mean) / std`, row by row over `width = mean.len()` columns.
/// An empty or mismatched `mean`/`std`, a history that is not whole rows or
/// a short `out` is an [`EngineError::Shape`] (nothing is written).
pub fn normalize_proprio(
    h: &[f32],
    mean: &[f32],
    std: &[f32],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let width = mean.len();
    need(
        "normalize_proprio",
        "mean values (at least)",
        Some(1),
        width,
    )?;
    same(
        "normalize_proprio",
        "std values (the mean's)",
        width,
        std.len(),
    )?;
    same(
        "normalize_proprio",
        "history values (whole rows)",
        0,
        h.len() % width,
    )?;
    need(
        "normalize_proprio",
        "output values (at least)",
        Some(h.len()),
        out.len(),
    )?;
    for (row, o) in h.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        for j in 0..width {
            o[j] = (row[j] - mean[j]) / std[j];
        }
    }
    Ok(())
}

/// Copy the feature vectors of `features` (`rows×cols×c`, HWC) in scan
/// order into `out` (`order.len()×c`). A cell outside the map or a short
/// `out` is an [`EngineError::Shape`] (nothing is written).
pub fn gather_scan(
    features: &[f32],
    cols: usize,
    c: usize,
    order: &[(usize, usize)],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let n = order.len().checked_mul(c);
    need("gather_scan", "output values (at least)", n, out.len())?;
    for &(r, col) in order {
        need(
            "gather_scan",
            "columns (beyond a cell's)",
            col.checked_add(1),
            cols,
        )?;
        let end = r
            .checked_mul(cols)
            .and_then(|v| v.checked_add(col + 1))
            .and_then(|v| v.checked_mul(c));
        need(
            "gather_scan",
            "feature values (at least)",
            end,
            features.len(),
        )?;
    }
    for (s, &(r, col)) in order.iter().enumerate() {
        out[s * c..(s + 1) * c].copy_from_slice(&features[(r * cols + col) * c..][..c]);
    }
    Ok(())
}

/// The projections and positional embedding of step 4.
pub struct TokenWeights<'a> {
    /// `latent_proj`.
    pub latent_proj: &'a LinearWeights,
    /// `proprio_proj`.
    pub proprio_proj: &'a LinearWeights,
    /// `image_proj`.
    pub image_proj: &'a LinearWeights,
    /// `[L1, d]`.
    pub pos_embed: &'a [f32],
}

/// Fill `out` (`L1×d`) with the projected tokens plus `pos_embed`, from the
/// latent `z`, the normalised history `hn` (`p` rows) and the scan-ordered
/// image features (`Hf·Wf` rows of 512). Projections of different widths,
/// image features that are not whole rows, or an `out` or `pos_embed` that
/// is not `(1 + p + Hf·Wf)×d` are an [`EngineError::Shape`].
pub fn assemble_tokens(
    w: &TokenWeights<'_>,
    z: &[f32],
    hn: &[f32],
    p: usize,
    image: &[f32],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let d = w.latent_proj.out_features;
    let n_img = check_layout(
        [d, w.proprio_proj.out_features, w.image_proj.out_features],
        w.image_proj.in_features,
        p,
        image.len(),
        out.len(),
        w.pos_embed.len(),
    )?;
    let (head, rest) = out.split_at_mut(d);
    linear(z, 1, w.latent_proj, head)?;
    let (prop, img) = rest.split_at_mut(p * d);
    linear(hn, p, w.proprio_proj, prop)?;
    linear(image, n_img, w.image_proj, img)?;
    out.iter_mut().zip(w.pos_embed).for_each(|(o, e)| *o += e);
    Ok(())
}

/// The checks of step 4 (its fast twin's too): the three projections'
/// `widths` equal, image features of `feat` values in whole rows, and an
/// output and `pos_embed` of `(1 + p + rows)×d` values. Returns the image
/// rows.
pub(super) fn check_layout(
    widths: [usize; 3],
    feat: usize,
    p: usize,
    image: usize,
    out: usize,
    pos_embed: usize,
) -> Result<usize, EngineError> {
    let op = "assemble_tokens";
    let [d, proprio, img] = widths;
    same(op, "proprio_proj width", d, proprio)?;
    same(op, "image_proj width", d, img)?;
    need(op, "image_proj input features (at least)", Some(1), feat)?;
    same(op, "image values (whole rows)", 0, image % feat)?;
    let n_img = image / feat;
    let tokens = p.checked_add(1).and_then(|v| v.checked_add(n_img));
    let values = tokens.and_then(|t| t.checked_mul(d)).unwrap_or(usize::MAX);
    same(op, "output values", values, out)?;
    same(op, "pos_embed values", values, pos_embed)?;
    Ok(n_img)
}
