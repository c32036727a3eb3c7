//! The Mamba layer's causal depthwise 1-D convolution, followed by SiLU.

use super::activation::silu;

/// `out[t,c] = silu(bias[c] + Σ_{j<K} weight[c,j] · x[t-K+1+j, c])` with
/// `x[<0] = 0`. `x` rows are `x_stride` apart (it is the first half of
/// `in_proj`'s output); `weight` is `[channels, K]`; `out` is `len×channels`.
pub fn causal_conv1d_silu(
    x: &[f32],
    x_stride: usize,
    len: usize,
    weight: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let channels = bias.len();
    let k = weight.len() / channels;
    for t in 0..len {
        let o = &mut out[t * channels..(t + 1) * channels];
        o.copy_from_slice(bias);
        for j in 0..k {
            let Some(src_t) = (t + j + 1).checked_sub(k) else {
                continue;
            };
            let src = &x[src_t * x_stride..][..channels];
            for c in 0..channels {
                o[c] += weight[c * k + j] * src[c];
            }
        }
        o.iter_mut().for_each(|v| *v = silu(*v));
    }
}
