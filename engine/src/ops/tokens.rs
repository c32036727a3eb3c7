//! Step 4: the token sequence `[latent] ++ [proprio × p] ++ [image × Hf·Wf]`
//! plus `pos_embed`.

use super::linear::{LinearWeights, linear};

/// `hn = (h - mean) / std`, row by row over `width` columns.
pub fn normalize_proprio(h: &[f32], mean: &[f32], std: &[f32], out: &mut [f32]) {
    let width = mean.len();
    for (row, o) in h.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        for j in 0..width {
            o[j] = (row[j] - mean[j]) / std[j];
        }
    }
}

/// Copy the feature vectors of `features` (`rows×cols×c`, HWC) in scan
/// order into `out` (`order.len()×c`).
pub fn gather_scan(
    features: &[f32],
    cols: usize,
    c: usize,
    order: &[(usize, usize)],
    out: &mut [f32],
) {
    for (s, &(r, col)) in order.iter().enumerate() {
        out[s * c..(s + 1) * c].copy_from_slice(&features[(r * cols + col) * c..][..c]);
    }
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
/// image features (`Hf·Wf` rows of 512).
pub fn assemble_tokens(
    w: &TokenWeights<'_>,
    z: &[f32],
    hn: &[f32],
    p: usize,
    image: &[f32],
    out: &mut [f32],
) {
    let d = w.latent_proj.out_features;
    let n_img = image.len() / w.image_proj.in_features;
    let (head, rest) = out.split_at_mut(d);
    linear(z, 1, w.latent_proj, head);
    let (prop, img) = rest.split_at_mut(p * d);
    linear(hn, p, w.proprio_proj, prop);
    linear(image, n_img, w.image_proj, img);
    out.iter_mut().zip(w.pos_embed).for_each(|(o, e)| *o += e);
}
