//! Step 7: the action head, `a = action_head(LN_head(x_act)) · std + mean`.

use super::layer_norm::{NormParams, layer_norm};
use super::linear::{LinearWeights, linear};

/// `a = a_norm · std + mean` per joint, row by row.
pub fn unnormalize_actions(a_norm: &[f32], mean: &[f32], std: &[f32], out: &mut [f32]) {
    let j = mean.len();
    for (a, o) in a_norm.chunks_exact(j).zip(out.chunks_exact_mut(j)) {
        for i in 0..j {
            o[i] = a[i] * std[i] + mean[i];
        }
    }
}

/// `a_norm = action_head(LN_head(x_act))` for the `k` action tokens.
/// `normed` is scratch of `k×d`.
pub fn action_head(
    x_act: &[f32],
    k: usize,
    norm: NormParams<'_>,
    eps: f32,
    head: &LinearWeights,
    normed: &mut [f32],
    a_norm: &mut [f32],
) {
    layer_norm(x_act, k, norm.gamma, norm.beta, eps, normed);
    linear(normed, k, head, a_norm);
}
