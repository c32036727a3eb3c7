//! The fast twin of [`super::layer_norm`]: the same two-pass LayerNorm
//! (mean, then the biased variance of the deviations), with each row's
//! sums in 16 independent lanes so they vectorise (the reference's serial
//! `f32` sums cannot), compiled for the selected instruction set.

use super::isa::Isa;
use super::kernels::kernels;
use super::layer_norm::{NormParams, check, check_two};
use crate::error::EngineError;

/// Every row normalised on the table of `isa`.
fn rows_norm(isa: Isa, x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    // SAFETY: the table's ISA runs here.
    unsafe { (kernels(isa).layer_norm)(x, gamma, beta, eps, out) }
}

/// Lanes of the partial sums.
const LANES: usize = 16;

/// [`super::layer_norm::layer_norm`] on the `isa` path (same checks and
/// errors).
pub fn layer_norm_fast(
    isa: Isa,
    x: &[f32],
    rows: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let n = check(x.len(), rows, gamma, beta, out.len())?;
    rows_norm(isa, &x[..n], gamma, beta, eps, &mut out[..n]);
    Ok(())
}

/// [`super::layer_norm::two_norm`] on the `isa` path (same checks and
/// errors).
#[allow(clippy::too_many_arguments)]
pub fn two_norm_fast(
    isa: Isa,
    x: &[f32],
    rows: usize,
    l1: usize,
    feat: NormParams<'_>,
    act: NormParams<'_>,
    eps: f32,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let (split, n) = check_two(x.len(), rows, l1, feat, act, out.len())?;
    let (of, oa) = out[..n].split_at_mut(split);
    rows_norm(isa, &x[..split], feat.gamma, feat.beta, eps, of);
    rows_norm(isa, &x[split..n], act.gamma, act.beta, eps, oa);
    Ok(())
}

/// Every `gamma.len()`-wide row of `x` normalised into `out`.
#[inline(always)]
pub(crate) fn rows_body(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    let d = gamma.len();
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mean = lane_sum(xr, |v| v) / d as f32;
        let var = lane_sum(xr, |v| (v - mean) * (v - mean)) / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &b) in or.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

/// `Σ f(v)` over `row` in 16 lanes, then the lanes summed.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    acc.iter().sum::<f32>() + tail
}
