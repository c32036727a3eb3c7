//! Step 7: the action head, `a = action_head(LN_head(x_act)) · std + mean`.

use super::layer_norm::{NormParams, layer_norm};
use super::linear::{LinearWeights, linear};
use super::{need, same};
use crate::error::EngineError;

/// `a = a_norm · std + mean` per joint, row by row over `J = mean.len()`.
/// An empty or mismatched `mean`/`std`, actions that are not whole rows or
/// a short `out` is an [`EngineError::Shape`] (nothing is written).
pub fn unnormalize_actions(
    a_norm: &[f32],
    mean: &[f32],
    std: &[f32],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let j = mean.len();
    let op = "unnormalize_actions";
    need(op, "mean values (at least)", Some(1), j)?;
    same(op, "std values (the mean's)", j, std.len())?;
    same(op, "action values (whole rows)", 0, a_norm.len() % j)?;
    need(
        op,
        "output values (at least)",
        Some(a_norm.len()),
        out.len(),
    )?;
    for (a, o) in a_norm.chunks_exact(j).zip(out.chunks_exact_mut(j)) {
        for i in 0..j {
            o[i] = a[i] * std[i] + mean[i];
        }
    }
    Ok(())
}

/// `a_norm = action_head(LN_head(x_act))` for the `k` action tokens.
/// `normed` is scratch of `k×d`; the checks of [`layer_norm`] and
/// [`linear`] apply.
pub fn action_head(
    x_act: &[f32],
    k: usize,
    norm: NormParams<'_>,
    eps: f32,
    head: &LinearWeights,
    normed: &mut [f32],
    a_norm: &mut [f32],
) -> Result<(), EngineError> {
    layer_norm(x_act, k, norm.gamma, norm.beta, eps, normed)?;
    linear(normed, k, head, a_norm)
}
