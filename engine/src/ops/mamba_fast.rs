//! The fast twin of [`super::mamba`]: the same listing, with the four
//! projections packed once at load for the [`super::conv2d_fast`] kernel
//! (no per-call repacking of 65 MB of weights), the residual add fused into
//! `out_proj`'s store, conv1d+SiLU split across threads and compiled for
//! the selected instruction set, and `dt_proj`, softplus, the scan and the
//! gate in one pass ([`super::selective_scan_fast`]).

use autograsp_loaders::MambaParams;
use rayon::prelude::*;

use super::activation::silu;
use super::conv2d_fast::{PackedConv, linear_fast};
use super::isa::Isa;
use super::kernels::kernels;
use super::mamba::{MambaScratch, check_call};
use super::selective_scan_fast::{Delta, ScanFast, pack_a, pack_dt_weight, selective_scan_fast};
use crate::error::EngineError;

/// Tokens per task of the element-wise steps.
const TOKENS_PER_TASK: usize = 8;

/// One Mamba layer packed for the fast kernels.
#[derive(Debug, Clone)]
pub struct MambaFast {
    /// d.
    pub d_model: usize,
    /// d_inner.
    pub d_inner: usize,
    /// N.
    pub d_state: usize,
    /// R.
    pub dt_rank: usize,
    in_proj: PackedConv,
    conv_weight_t: Vec<f32>,
    conv_bias: Vec<f32>,
    x_proj: PackedConv,
    /// `dt_proj.weight` packed for the fast scan.
    dt_weight_t: Vec<f32>,
    dt_bias: Vec<f32>,
    /// `A·log₂e` packed for the fast scan.
    a2: Vec<f32>,
    d: Vec<f32>,
    out_proj: PackedConv,
}

impl MambaFast {
    /// Pack a loaded mixer.
    pub fn from_params(p: &MambaParams) -> Self {
        let d_inner = p.d.len();
        Self {
            d_model: p.in_proj.in_features(),
            d_inner,
            d_state: p.a_log.shape[1],
            dt_rank: p.dt_proj.in_features(),
            in_proj: PackedConv::from_linear(&p.in_proj),
            conv_weight_t: super::conv1d::transpose_weight(&p.conv1d_weight.data, d_inner),
            conv_bias: p.conv1d_bias.data.clone(),
            x_proj: PackedConv::from_linear(&p.x_proj),
            dt_weight_t: pack_dt_weight(&p.dt_proj.weight.data, d_inner, p.dt_proj.in_features()),
            dt_bias: p
                .dt_proj
                .bias
                .as_ref()
                .map_or_else(Vec::new, |b| b.data.clone()),
            a2: pack_a(
                &p.a_log.data.iter().map(|v| -v.exp()).collect::<Vec<_>>(),
                d_inner,
                p.a_log.shape[1],
            ),
            d: p.d.data.clone(),
            out_proj: PackedConv::from_linear(&p.out_proj),
        }
    }
}

/// [`super::mamba::mamba_residual`] on the `isa` path: `residual +=
/// Mamba(x)` for `len` tokens.
pub fn mamba_residual_fast(
    isa: Isa,
    w: &MambaFast,
    x: &[f32],
    len: usize,
    s: &mut MambaScratch,
    residual: &mut [f32],
) -> Result<(), EngineError> {
    let (d, di, n, r) = (w.d_model, w.d_inner, w.d_state, w.dt_rank);
    let dbl_w = r + 2 * n;
    check_call(d, di, dbl_w, w.dt_bias.len(), x, len, s, residual)?;
    let xz = &mut s.xz[..len * 2 * di];
    linear_fast(isa, x, len, d, &w.in_proj, xz, 2 * di, false)?;
    let u = &mut s.u[..len * di];
    conv1d_silu(isa, xz, 2 * di, len, &w.conv_weight_t, &w.conv_bias, u);
    let x_dbl = &mut s.x_dbl[..len * dbl_w];
    linear_fast(isa, u, len, di, &w.x_proj, x_dbl, dbl_w, false)?;
    let y = &mut s.y[..len * di];
    let inputs = ScanFast {
        len,
        channels: di,
        n,
        u,
        // Δ's rank-R part is the first R columns of each x_dbl row.
        delta: Delta::Projected {
            x: x_dbl,
            stride: dbl_w,
            rank: r,
            weight_t: &w.dt_weight_t,
            bias: &w.dt_bias,
        },
        a2: &w.a2,
        b: &x_dbl[r..],
        c: &x_dbl[r + n..],
        bc_stride: dbl_w,
        d: &w.d,
        gate: Some((&xz[di..], 2 * di)),
    };
    selective_scan_fast(isa, &inputs, y)?;
    linear_fast(isa, y, len, di, &w.out_proj, residual, d, true)
}

/// Rows `t0..` of [`super::conv1d::causal_conv1d_silu`] into `out`.
#[inline(always)]
pub(crate) fn conv1d_body(
    x: &[f32],
    x_stride: usize,
    t0: usize,
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let channels = bias.len();
    let k = wt.len() / channels;
    for (i, o) in out.chunks_exact_mut(channels).enumerate() {
        let t = t0 + i;
        o.copy_from_slice(bias);
        for j in 0..k {
            let Some(src_t) = (t + j + 1).checked_sub(k) else {
                continue;
            };
            let src = &x[src_t * x_stride..][..channels];
            let w = &wt[j * channels..(j + 1) * channels];
            o.iter_mut()
                .zip(src)
                .zip(w)
                .for_each(|((o, s), w)| *o += w * s);
        }
        o.iter_mut().for_each(|v| *v = silu(*v));
    }
}

/// [`conv1d_silu`] for the kernel suite.
#[cfg(test)]
pub(crate) fn conv1d_silu_for_tests(
    isa: Isa,
    x: &[f32],
    x_stride: usize,
    len: usize,
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    conv1d_silu(isa, x, x_stride, len, wt, bias, out);
}

fn conv1d_silu(
    isa: Isa,
    x: &[f32],
    x_stride: usize,
    len: usize,
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let channels = bias.len();
    let k = kernels(isa);
    out[..len * channels]
        .par_chunks_mut(channels * TOKENS_PER_TASK)
        .enumerate()
        .for_each(|(i, rows)| {
            let t0 = i * TOKENS_PER_TASK;
            // SAFETY: the table's ISA runs here; the Mamba layer checked
            // the operands for `len` rows.
            unsafe { (k.conv1d)(x, x_stride, t0, wt, bias, rows) };
        });
}
