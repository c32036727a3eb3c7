//! LayerNorm over the `d` features of each token (biased variance), and the
//! decoder's two-norm: separate LayerNorms for the first L1 tokens and the
//! last k.

/// `out[r] = (x[r] - mean) / sqrt(var + eps) * gamma + beta` for each row.
pub fn layer_norm(x: &[f32], rows: usize, gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    let d = gamma.len();
    for (xr, or) in x[..rows * d].chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for j in 0..d {
            or[j] = (xr[j] - mean) * inv * gamma[j] + beta[j];
        }
    }
}

/// One LayerNorm's gain and bias.
#[derive(Debug, Clone, Copy)]
pub struct NormParams<'a> {
    /// Gain `[d]`.
    pub gamma: &'a [f32],
    /// Bias `[d]`.
    pub beta: &'a [f32],
}

/// `u = [LN_feat(x[..l1]) ++ LN_act(x[l1..])]` over `rows` tokens.
pub fn two_norm(
    x: &[f32],
    rows: usize,
    l1: usize,
    feat: NormParams<'_>,
    act: NormParams<'_>,
    eps: f32,
    out: &mut [f32],
) {
    let d = feat.gamma.len();
    layer_norm(
        &x[..l1 * d],
        l1,
        feat.gamma,
        feat.beta,
        eps,
        &mut out[..l1 * d],
    );
    layer_norm(
        &x[l1 * d..rows * d],
        rows - l1,
        act.gamma,
        act.beta,
        eps,
        &mut out[l1 * d..rows * d],
    );
}
