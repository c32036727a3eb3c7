//! The Mamba layer's causal depthwise 1-D convolution, followed by SiLU.

use super::activation::silu;
use super::{need, same};
use crate::error::EngineError;

/// `out[t,c] = silu(bias[c] + Σ_{j<K} weight[c,j] · x[t-K+1+j, c])` with
/// `x[<0] = 0`. `x` rows are `x_stride` apart (it is the first half of
/// `in_proj`'s output); `weight_t` is the weight transposed to `[K, channels]`
/// (see [`transpose_weight`]) so every tap is a contiguous row; `out` is
/// `len×channels`, `channels = bias.len()`. No channels, taps that are not
/// whole rows, a stride below `channels` or operands too small for `len`
/// are an [`EngineError::Shape`] (nothing is written).
pub fn causal_conv1d_silu(
    x: &[f32],
    x_stride: usize,
    len: usize,
    weight_t: &[f32],
    bias: &[f32],
    out: &mut [f32],
) -> Result<(), EngineError> {
    let channels = bias.len();
    let op = "causal_conv1d";
    need(op, "channels (at least)", Some(1), channels)?;
    same(
        op,
        "weight values (whole taps)",
        0,
        weight_t.len() % channels,
    )?;
    need(op, "input row stride (at least)", Some(channels), x_stride)?;
    let x_need = match len {
        0 => Some(0),
        l => (l - 1)
            .checked_mul(x_stride)
            .and_then(|v| v.checked_add(channels)),
    };
    need(op, "input values (at least)", x_need, x.len())?;
    need(
        op,
        "output values (at least)",
        len.checked_mul(channels),
        out.len(),
    )?;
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
    Ok(())
}

/// `[channels, K]` (PyTorch's `[d_inner, 1, K]`) to `[K, channels]`
/// (empty for zero channels; values past whole rows are dropped).
pub fn transpose_weight(weight: &[f32], channels: usize) -> Vec<f32> {
    let k = weight.len().checked_div(channels).unwrap_or(0);
    (0..k)
        .flat_map(|j| (0..channels).map(move |c| weight[c * k + j]))
        .collect()
}
