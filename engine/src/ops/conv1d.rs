//! The Mamba layer's causal depthwise 1-D convolution, followed by SiLU.

use super::activation::silu;

/// `out[t,c] = silu(bias[c] + Σ_{j<K} weight[c,j] · x[t-K+1+j, c])` with
/// `x[<0] = 0`. `x` rows are `x_stride` apart (it is the first half of
/// `in_proj`'s output); `weight_t` is the weight transposed to `[K, channels]`
/// (see [`transpose_weight`]) so every tap is a contiguous row; `out` is
/// `len×channels`.
pub fn causal_conv1d_silu(
    x: &[f32],
    x_stride: usize,
    len: usize,
    weight_t: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let channels = bias.len();
    let k = weight_t.len() / channels;
    for t in 0..len {
        let o = &mut out[t * channels..(t + 1) * channels];
        o.copy_from_slice(bias);
        for j in 0..k {
            let Some(src_t) = (t + j + 1).checked_sub(k) else {
                continue;
            };
            let src = &x[src_t * x_stride..][..channels];
            let w = &weight_t[j * channels..(j + 1) * channels];
            o.iter_mut()
                .zip(src)
                .zip(w)
                .for_each(|((o, s), w)| *o += w * s);
        }
        o.iter_mut().for_each(|v| *v = silu(*v));
    }
}

/// `[channels, K]` (PyTorch's `[d_inner, 1, K]`) to `[K, channels]`.
pub fn transpose_weight(weight: &[f32], channels: usize) -> Vec<f32> {
    let k = weight.len() / channels;
    (0..k)
        .flat_map(|j| (0..channels).map(move |c| weight[c * k + j]))
        .collect()
}
