//! The Mamba layer (inference), composed from the ops above exactly as
//! MODEL.md's listing:
//!
//! ```text
//! [xi, g] = split(x @ in_proj.weightᵀ, d_inner)
//! u       = silu(causal_conv1d(xi))
//! [dr, B, C] = split(u @ x_proj.weightᵀ, [R, N, N])
//! Δ       = softplus(dr @ dt_proj.weightᵀ + dt_proj.bias)
//! y       = selective_scan(u, Δ, A = -exp(A_log), B, C, D)
//! out     = (y * silu(g)) @ out_proj.weightᵀ
//! ```

use autograsp_loaders::MambaParams;
use autograsp_loaders::plan::MambaBuffers;

use crate::error::EngineError;

use super::activation::softplus;
use super::conv1d::causal_conv1d_silu;
use super::gate::gate_silu;
use super::gemm::matmul_lda;
use super::linear::{LinearWeights, linear, linear_accumulate};
use super::selective_scan::{ScanInputs, selective_scan};

/// One Mamba layer packed for the CPU.
#[derive(Debug, Clone)]
pub struct MambaWeights {
    /// d.
    pub d_model: usize,
    /// d_inner.
    pub d_inner: usize,
    /// N.
    pub d_state: usize,
    /// R.
    pub dt_rank: usize,
    /// `in_proj`, `[d → 2·d_inner]`.
    pub in_proj: LinearWeights,
    /// Conv weight transposed to `[K, d_inner]`.
    pub conv_weight_t: Vec<f32>,
    /// Conv bias `[d_inner]`.
    pub conv_bias: Vec<f32>,
    /// `x_proj`, `[d_inner → R+2N]`.
    pub x_proj: LinearWeights,
    /// `dt_proj`, `[R → d_inner]` with bias.
    pub dt_proj: LinearWeights,
    /// `A = -exp(A_log)`, `[d_inner, N]`.
    pub a: Vec<f32>,
    /// `[d_inner]`.
    pub d: Vec<f32>,
    /// `out_proj`, `[d_inner → d]`.
    pub out_proj: LinearWeights,
}

impl MambaWeights {
    /// Pack a loaded mixer.
    pub fn from_params(p: &MambaParams) -> Self {
        let d_inner = p.d.len();
        Self {
            d_model: p.in_proj.in_features(),
            d_inner,
            d_state: p.a_log.shape[1],
            dt_rank: p.dt_proj.in_features(),
            in_proj: LinearWeights::from_params(&p.in_proj),
            conv_weight_t: super::conv1d::transpose_weight(&p.conv1d_weight.data, d_inner),
            conv_bias: p.conv1d_bias.data.clone(),
            x_proj: LinearWeights::from_params(&p.x_proj),
            dt_proj: LinearWeights::from_params(&p.dt_proj),
            a: p.a_log.data.iter().map(|v| -v.exp()).collect(),
            d: p.d.data.clone(),
            out_proj: LinearWeights::from_params(&p.out_proj),
        }
    }
}

/// Intermediate buffers of one Mamba layer, sized once for the longest
/// sequence and reused by every layer and step.
#[derive(Debug, Default)]
pub struct MambaScratch {
    pub(super) xz: Vec<f32>,
    pub(super) u: Vec<f32>,
    pub(super) x_dbl: Vec<f32>,
    pub(super) delta: Vec<f32>,
    pub(super) y: Vec<f32>,
    pub(super) scan: Vec<f32>,
}

impl MambaScratch {
    /// Buffers for sequences up to `max_len` tokens of layers shaped like `w`.
    pub fn new(w: &MambaWeights, max_len: usize) -> Self {
        Self::with_dims(w.d_inner, w.dt_rank, w.d_state, max_len)
    }

    /// The buffers a model plan sizes ([`MambaBuffers`]).
    pub fn from_plan(b: &MambaBuffers) -> Self {
        Self {
            xz: vec![0.0; b.xz],
            u: vec![0.0; b.u],
            x_dbl: vec![0.0; b.x_dbl],
            delta: vec![0.0; b.delta],
            y: vec![0.0; b.y],
            scan: vec![0.0; b.scan],
        }
    }

    /// Buffers for sequences up to `max_len` tokens of layers with inner
    /// width `d_inner`, Δ rank `dt_rank` and state size `d_state`.
    pub fn with_dims(d_inner: usize, dt_rank: usize, d_state: usize, max_len: usize) -> Self {
        let di = d_inner;
        Self {
            xz: vec![0.0; max_len * 2 * di],
            u: vec![0.0; max_len * di],
            x_dbl: vec![0.0; max_len * (dt_rank + 2 * d_state)],
            delta: vec![0.0; max_len * di],
            y: vec![0.0; max_len * di],
            scan: vec![0.0; max_len * di],
        }
    }
}

/// `residual += Mamba(x)` for `len` tokens of `x` (`len×d`): the block's
/// residual add is fused into `out_proj`'s GEMM. A call whose `x`,
/// `residual` or scratch is too small for `len` tokens, or a layer without
/// `dt_proj.bias`, is an [`EngineError::Shape`] (nothing is written).
pub fn mamba_residual(
    w: &MambaWeights,
    x: &[f32],
    len: usize,
    s: &mut MambaScratch,
    residual: &mut [f32],
) -> Result<(), EngineError> {
    let (di, n, r) = (w.d_inner, w.d_state, w.dt_rank);
    let dbl_w = r + 2 * n;
    let dt_bias = w.dt_proj.bias.as_deref().unwrap_or(&[]);
    check_call(w.d_model, di, dbl_w, dt_bias.len(), x, len, s, residual)?;
    let xz = &mut s.xz[..len * 2 * di];
    linear(x, len, &w.in_proj, xz)?;
    let u = &mut s.u[..len * di];
    causal_conv1d_silu(xz, 2 * di, len, &w.conv_weight_t, &w.conv_bias, u)?;
    let x_dbl = &mut s.x_dbl[..len * dbl_w];
    linear(u, len, &w.x_proj, x_dbl)?;
    let delta = &mut s.delta[..len * di];
    for row in delta.chunks_exact_mut(di) {
        row.copy_from_slice(dt_bias);
    }
    matmul_lda(len, di, r, x_dbl, dbl_w, &w.dt_proj.weight_t, delta, true)?;
    delta.iter_mut().for_each(|v| *v = softplus(*v));
    let y = &mut s.y[..len * di];
    let inputs = ScanInputs {
        len,
        channels: di,
        n,
        u,
        delta,
        a: &w.a,
        b: &x_dbl[r..],
        c: &x_dbl[r + n..],
        bc_stride: dbl_w,
        d: &w.d,
    };
    selective_scan(&inputs, &mut s.scan, y)?;
    gate_silu(y, di, &xz[di..], 2 * di)?;
    linear_accumulate(y, len, &w.out_proj, residual)?;
    Ok(())
}

/// The checks of [`mamba_residual`] (and its fast twin) for a layer of
/// width `d`, inner width `di`, `x_proj` output width `dbl_w` and a
/// `dt_proj` bias of `dt_bias_len` values.
#[allow(clippy::too_many_arguments)]
pub(super) fn check_call(
    d: usize,
    di: usize,
    dbl_w: usize,
    dt_bias_len: usize,
    x: &[f32],
    len: usize,
    s: &MambaScratch,
    residual: &[f32],
) -> Result<(), EngineError> {
    let at_least = |operand: &'static str, per_token: usize, actual: usize| {
        let expected = len.saturating_mul(per_token);
        if actual >= expected {
            Ok(())
        } else {
            Err(EngineError::shape("mamba", operand, expected, actual))
        }
    };
    at_least("input values (at least)", d, x.len())?;
    at_least("residual values (at least)", d, residual.len())?;
    at_least("scratch xz values (at least)", 2 * di, s.xz.len())?;
    at_least("scratch u values (at least)", di, s.u.len())?;
    at_least("scratch x_dbl values (at least)", dbl_w, s.x_dbl.len())?;
    at_least("scratch delta values (at least)", di, s.delta.len())?;
    at_least("scratch y values (at least)", di, s.y.len())?;
    if dt_bias_len != di {
        return Err(EngineError::shape(
            "mamba",
            "dt_proj.bias values",
            di,
            dt_bias_len,
        ));
    }
    Ok(())
}
