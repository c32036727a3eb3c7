//! LayerNorm over the `d` features of each token (biased variance), and the
//! decoder's two-norm: separate LayerNorms for the first L1 tokens and the
//! last k.

use super::{need, same};
use crate::error::EngineError;

/// `out[r] = (x[r] - mean) / sqrt(var + eps) * gamma + beta` for each of
/// `rows` rows of `d = gamma.len()` features. An empty gain, a bias of
/// another width or operands too small for `rows` are an
/// [`EngineError::Shape`] (nothing is written).
pub fn layer_norm(
    x: &[f32],
    rows: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let d = gamma.len();
    let n = check(x.len(), rows, gamma, beta, out.len())?;
    for (xr, or) in x[..n].chunks_exact(d).zip(out[..n].chunks_exact_mut(d)) {
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for j in 0..d {
            or[j] = (xr[j] - mean) * inv * gamma[j] + beta[j];
        }
    }
    Ok(())
}

/// The checks of [`layer_norm`] (shared with its fast twin): the number
/// of values `rows` rows of `gamma.len()` features hold.
pub(super) fn check(
    x_len: usize,
    rows: usize,
    gamma: &[f32],
    beta: &[f32],
    out_len: usize,
) -> Result<usize, EngineError> {
    let d = gamma.len();
    need("layer_norm", "gain values (at least)", Some(1), d)?;
    same("layer_norm", "bias values (the gain's)", d, beta.len())?;
    let n = rows.checked_mul(d);
    need("layer_norm", "input values (at least)", n, x_len)?;
    need("layer_norm", "output values (at least)", n, out_len)?;
    Ok(n.unwrap_or(0))
}

/// The checks of [`two_norm`] (shared with its fast twin), both norms'
/// widths included: the index of the first action value and the number
/// of values.
pub(super) fn check_two(
    x_len: usize,
    rows: usize,
    l1: usize,
    feat: NormParams<'_>,
    act: NormParams<'_>,
    out_len: usize,
) -> Result<(usize, usize), EngineError> {
    let d = feat.gamma.len();
    need("two_norm", "rows (at least the prefix)", Some(l1), rows)?;
    need("two_norm", "gain values (at least)", Some(1), d)?;
    same("two_norm", "action norm width", d, act.gamma.len())?;
    same(
        "two_norm",
        "feature bias values (the gain's)",
        d,
        feat.beta.len(),
    )?;
    same(
        "two_norm",
        "action bias values (the gain's)",
        d,
        act.beta.len(),
    )?;
    let n = rows.checked_mul(d);
    need("two_norm", "input values (at least)", n, x_len)?;
    need("two_norm", "output values (at least)", n, out_len)?;
    Ok((l1 * d, n.unwrap_or(0)))
}

/// One LayerNorm's gain and bias.
#[derive(Debug, Clone, Copy)]
pub struct NormParams<'a> {
    /// Gain `[d]`.
    pub gamma: &'a [f32],
    /// Bias `[d]`.
    pub beta: &'a [f32],
}

/// `u = [LN_feat(x[..l1]) ++ LN_act(x[l1..])]` over `rows` tokens, with
/// the checks of [`layer_norm`] (and `l1 ≤ rows`, both norms `d` wide).
pub fn two_norm(
    x: &[f32],
    rows: usize,
    l1: usize,
    feat: NormParams<'_>,
    act: NormParams<'_>,
    eps: f32,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let (split, n) = check_two(x.len(), rows, l1, feat, act, out.len())?;
    let (of, oa) = out[..n].split_at_mut(split);
    layer_norm(&x[..split], l1, feat.gamma, feat.beta, eps, of)?;
    layer_norm(&x[split..n], rows - l1, act.gamma, act.beta, eps, oa)
}
