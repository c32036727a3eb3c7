//! Step 2's convolution: 2-D convolution in HWC layout with folded
//! BatchNorm, an optional residual add and an optional ReLU, as im2col
//! followed by one GEMM whose destination is pre-loaded with the epilogue's
//! additive terms.

use autograsp_loaders::ConvBn;
use autograsp_loaders::plan::window_out_size;
use rayon::prelude::*;

use super::gemm::matmul;
use crate::error::EngineError;

/// A convolution packed for the CPU: `weight` is `[k·k·Cin, Cout]` with the
/// patch index ordered `(ky, kx, ci)` to match HWC im2col rows.
#[derive(Debug, Clone)]
pub struct Conv2dWeights {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding.
    pub pad: usize,
    /// Packed folded weight `[k·k·Cin, Cout]`.
    pub weight: Vec<f32>,
    /// Folded BatchNorm bias `[Cout]`.
    pub bias: Vec<f32>,
}

impl Conv2dWeights {
    /// Pack a loaded conv+BN (using its folded weight and bias).
    pub fn from_conv_bn(conv: &ConvBn) -> Self {
        Self::from_oihw(
            &conv.folded_weight,
            conv.cout,
            conv.cin,
            conv.kernel,
            conv.stride,
            conv.pad,
            conv.bias.clone(),
        )
    }

    /// Pack a PyTorch-layout `[Cout, Cin, k, k]` weight.
    pub fn from_oihw(
        weight: &[f32],
        cout: usize,
        cin: usize,
        kernel: usize,
        stride: usize,
        pad: usize,
        bias: Vec<f32>,
    ) -> Self {
        let kk = kernel * kernel;
        let mut packed = vec![0.0; kk * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for p in 0..kk {
                    packed[(p * cin + ci) * cout + co] = weight[(co * cin + ci) * kk + p];
                }
            }
        }
        Self {
            cin,
            cout,
            kernel,
            stride,
            pad,
            weight: packed,
            bias,
        }
    }

    /// Output size along one axis for an input of `n`
    /// ([`window_out_size`]); 0 where the padded input is smaller than the
    /// kernel.
    pub fn out_size(&self, n: usize) -> usize {
        window_out_size(n, self.kernel, self.stride, self.pad).unwrap_or(0)
    }
}

/// Convolve `input` (`h×w×Cin`, HWC) into `out` (`oh×ow×Cout`):
/// `out = [relu](conv(input) + bias [+ residual])`. `scratch` holds the
/// im2col matrix and keeps its capacity between calls. Returns `(oh, ow)`,
/// or [`EngineError::Shape`] when `input`, `residual` or `out` does not
/// hold the sizes the convolution needs (nothing is written then).
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    input: &[f32],
    h: usize,
    w: usize,
    conv: &Conv2dWeights,
    residual: Option<&[f32]>,
    relu: bool,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    let (oh, ow) = check_shapes(input, h, w, conv, residual, out.len())?;
    let (cin, cout, k) = (conv.cin, conv.cout, conv.kernel);
    let patch = k * k * cin;
    let positions = oh * ow;
    let out = &mut out[..positions * cout];

    let direct = k == 1 && conv.stride == 1 && conv.pad == 0;
    if !direct {
        scratch.resize(positions * patch, 0.0);
        im2col(input, h, w, conv, oh, ow, scratch);
    }
    let cols: &[f32] = if direct { input } else { scratch };

    match residual {
        Some(res) => {
            out.par_chunks_mut(cout)
                .zip(res.par_chunks(cout))
                .for_each(|(o, r)| {
                    o.iter_mut()
                        .zip(r)
                        .zip(&conv.bias)
                        .for_each(|((o, r), b)| *o = r + b)
                });
        }
        None => out
            .par_chunks_mut(cout)
            .for_each(|o| o.copy_from_slice(&conv.bias)),
    }
    matmul(positions, cout, patch, cols, &conv.weight, out, true)?;
    if relu {
        out.par_chunks_mut(4096)
            .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
    }
    Ok((oh, ow))
}

/// The output size of `conv` on an `h×w` input, after checking that the
/// input fits the kernel and that `input`, `residual` and an output of
/// `out_len` values have the sizes the call needs.
pub fn check_shapes(
    input: &[f32],
    h: usize,
    w: usize,
    conv: &Conv2dWeights,
    residual: Option<&[f32]>,
    out_len: usize,
) -> Result<(usize, usize), EngineError> {
    check_conv_shapes(
        input.len(),
        (h, w),
        (conv.cin, conv.cout),
        (conv.kernel, conv.stride, conv.pad),
        residual.map(<[f32]>::len),
        out_len,
    )
}

/// [`check_shapes`] on plain sizes: an input of `in_len` values that should
/// be `h×w×cin`, `(kernel, stride, pad)`, an optional residual of
/// `res_len` values and an output buffer of `out_len`.
pub fn check_conv_shapes(
    in_len: usize,
    (h, w): (usize, usize),
    (cin, cout): (usize, usize),
    (kernel, stride, pad): (usize, usize, usize),
    res_len: Option<usize>,
    out_len: usize,
) -> Result<(usize, usize), EngineError> {
    let err = |operand: &'static str, expected: Option<usize>, actual: usize| {
        Err(EngineError::shape(
            "conv2d",
            operand,
            expected.unwrap_or(usize::MAX),
            actual,
        ))
    };
    let size = |n: usize| window_out_size(n, kernel, stride, pad);
    let (Some(oh), Some(ow)) = (size(h), size(w)) else {
        // The padded input is smaller than the kernel (or the stride is 0).
        return err(
            "input side (padded, at least the kernel)",
            Some(kernel),
            h.min(w).saturating_add(pad.saturating_mul(2)),
        );
    };
    let want_in = h.checked_mul(w).and_then(|p| p.checked_mul(cin));
    if want_in != Some(in_len) {
        return err("input values", want_in, in_len);
    }
    let want_out = oh.checked_mul(ow).and_then(|p| p.checked_mul(cout));
    if let Some(r) = res_len
        && want_out != Some(r)
    {
        return err("residual values", want_out, r);
    }
    match want_out {
        Some(n) if n <= out_len => Ok((oh, ow)),
        _ => err("output buffer values (at least)", want_out, out_len),
    }
}

/// Rows of `cols` are output positions; each holds the `(ky, kx, ci)` patch
/// (zeros where it falls into the padding). In HWC the in-bounds `kx` range
/// of one kernel row is a single contiguous run of the input row, so each
/// kernel row is one copy.
fn im2col(
    input: &[f32],
    h: usize,
    w: usize,
    conv: &Conv2dWeights,
    oh: usize,
    ow: usize,
    cols: &mut [f32],
) {
    let (cin, k, s, pad) = (conv.cin, conv.kernel, conv.stride, conv.pad);
    let patch = k * k * cin;
    cols.par_chunks_mut(patch * ow)
        .enumerate()
        .take(oh)
        .for_each(|(oy, row)| {
            for ox in 0..ow {
                let dst = &mut row[ox * patch..(ox + 1) * patch];
                // Kernel columns kx in kx_lo..kx_hi land inside the input row.
                let x0 = (ox * s) as isize - pad as isize;
                let kx_lo = (-x0).clamp(0, k as isize) as usize;
                let kx_hi = (w as isize - x0).clamp(0, k as isize) as usize;
                for ky in 0..k {
                    let iy = (oy * s + ky) as isize - pad as isize;
                    let line = &mut dst[ky * k * cin..(ky + 1) * k * cin];
                    if iy < 0 || iy >= h as isize || kx_lo >= kx_hi {
                        line.fill(0.0);
                        continue;
                    }
                    line[..kx_lo * cin].fill(0.0);
                    line[kx_hi * cin..].fill(0.0);
                    let start = (iy as usize * w + (x0 + kx_lo as isize) as usize) * cin;
                    line[kx_lo * cin..kx_hi * cin]
                        .copy_from_slice(&input[start..start + (kx_hi - kx_lo) * cin]);
                }
            }
        });
}

/// The textbook direct convolution (HWC, weight `[Cout, Cin, k, k]`), for
/// tests of the packed path (cargo feature `testing`). A padded input
/// smaller than the kernel gives an empty output.
#[cfg(any(test, feature = "testing"))]
#[allow(clippy::too_many_arguments)]
pub fn conv2d_naive(
    input: &[f32],
    h: usize,
    w: usize,
    weight: &[f32],
    bias: &[f32],
    cout: usize,
    cin: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> (Vec<f32>, usize, usize) {
    let size = |n| window_out_size(n, kernel, stride, pad).unwrap_or(0);
    let (oh, ow) = (size(h), size(w));
    let mut out = vec![0.0; oh * ow * cout];
    for oy in 0..oh {
        for ox in 0..ow {
            for co in 0..cout {
                let mut acc = bias[co] as f64;
                for ci in 0..cin {
                    for ky in 0..kernel {
                        for kx in 0..kernel {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let x = input[(iy as usize * w + ix as usize) * cin + ci] as f64;
                            acc += x * weight[((co * cin + ci) * kernel + ky) * kernel + kx] as f64;
                        }
                    }
                }
                out[(oy * ow + ox) * cout + co] = acc as f32;
            }
        }
    }
    (out, oh, ow)
}
