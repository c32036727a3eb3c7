//! Step 2's convolution: 2-D convolution in HWC layout with folded
//! BatchNorm, an optional residual add and an optional ReLU, as im2col
//! followed by one GEMM whose destination is pre-loaded with the epilogue's
//! additive terms.

use autograsp_loaders::ConvBn;
use rayon::prelude::*;

use super::gemm::matmul;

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

    /// Output size along one axis for an input of `n`.
    pub fn out_size(&self, n: usize) -> usize {
        conv_out_size(n, self.kernel, self.stride, self.pad)
    }
}

/// `floor((n + 2·pad - k) / stride) + 1`.
pub fn conv_out_size(n: usize, kernel: usize, stride: usize, pad: usize) -> usize {
    (n + 2 * pad - kernel) / stride + 1
}

/// Convolve `input` (`h×w×Cin`, HWC) into `out` (`oh×ow×Cout`):
/// `out = [relu](conv(input) + bias [+ residual])`. `scratch` holds the
/// im2col matrix and keeps its capacity between calls. Returns `(oh, ow)`.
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
) -> (usize, usize) {
    let (oh, ow) = (conv.out_size(h), conv.out_size(w));
    let (cin, cout, k) = (conv.cin, conv.cout, conv.kernel);
    let patch = k * k * cin;
    let positions = oh * ow;
    assert_eq!(
        input.len(),
        h * w * cin,
        "conv2d: input is not {h}×{w}×{cin}"
    );
    let out = &mut out[..positions * cout];

    let direct = k == 1 && conv.stride == 1 && conv.pad == 0;
    if !direct {
        scratch.resize(positions * patch, 0.0);
        im2col(input, h, w, conv, oh, ow, scratch);
    }
    let cols: &[f32] = if direct { input } else { scratch };

    match residual {
        Some(res) => {
            assert_eq!(
                res.len(),
                positions * cout,
                "conv2d: residual is not {oh}×{ow}×{cout}"
            );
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
    matmul(positions, cout, patch, cols, &conv.weight, out, true);
    if relu {
        out.par_chunks_mut(4096)
            .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
    }
    (oh, ow)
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
/// tests of the packed path.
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
    let (oh, ow) = (
        conv_out_size(h, kernel, stride, pad),
        conv_out_size(w, kernel, stride, pad),
    );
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
