//! The Mamba layer's selective scan:
//! `s[t,c,n] = exp(Δ[t,c]·A[c,n])·s[t-1,c,n] + Δ[t,c]·B[t,n]·u[t,c]`,
//! `y[t,c] = Σ_n s[t,c,n]·C[t,n] + D[c]·u[t,c]`, with `s[-1] = 0`.

use rayon::prelude::*;

use super::activation::exp_approx;
use super::need;
use crate::error::EngineError;

/// Channels scanned together as SIMD lanes (one task each).
const LANES: usize = 16;

/// The scan's operands. `u`, `delta` are `len×channels`; `a` is
/// `channels×n` (already `-exp(A_log)`); `b[t·bc_stride + i]` and
/// `c[t·bc_stride + i]` are `B[t,i]` and `C[t,i]`; `d` is `[channels]`.
#[derive(Debug, Clone, Copy)]
pub struct ScanInputs<'a> {
    /// Sequence length L.
    pub len: usize,
    /// Channels (d_inner).
    pub channels: usize,
    /// State size N.
    pub n: usize,
    /// Post-conv activations `u`.
    pub u: &'a [f32],
    /// Step sizes Δ (after softplus).
    pub delta: &'a [f32],
    /// `A = -exp(A_log)`.
    pub a: &'a [f32],
    /// `B`, rows `bc_stride` apart.
    pub b: &'a [f32],
    /// `C`, rows `bc_stride` apart.
    pub c: &'a [f32],
    /// Row stride of `b` and `c`.
    pub bc_stride: usize,
    /// Skip weights D.
    pub d: &'a [f32],
}

/// Run the scan into `y` (`len×channels`). Channels are independent: each
/// task scans a block of [`LANES`] channels as SIMD lanes (the sum over the
/// state runs per lane, in order, so it vectorises without reassociation).
/// `scratch` (kept between calls) holds each block's `len×LANES` result
/// before it is copied into `y`. Operands too small for `len`, `channels`
/// and `n` are an [`EngineError::Shape`] (nothing is written).
pub fn selective_scan(
    x: &ScanInputs<'_>,
    scratch: &mut Vec<f32>,
    y: &mut [f32],
) -> Result<(), EngineError> {
    x.check(y.len())?;
    let (len, ch) = (x.len, x.channels);
    let blocks = ch.div_ceil(LANES);
    scratch.resize(blocks * len * LANES, 0.0);
    scratch
        .par_chunks_mut(len * LANES)
        .enumerate()
        .for_each(|(blk, out)| scan_block(x, blk * LANES, out));
    for t in 0..len {
        for blk in 0..blocks {
            let c0 = blk * LANES;
            let count = LANES.min(ch - c0);
            y[t * ch + c0..t * ch + c0 + count]
                .copy_from_slice(&scratch[(blk * len + t) * LANES..][..count]);
        }
    }
    Ok(())
}

impl ScanInputs<'_> {
    /// Every operand holds what `len`, `channels` and `n` need, and an
    /// output of `y_len` values holds `len×channels`.
    pub fn check(&self, y_len: usize) -> Result<(), EngineError> {
        let op = "selective_scan";
        let (len, ch, n) = (self.len, self.channels, self.n);
        let per_token = len.checked_mul(ch);
        need(op, "u values (at least)", per_token, self.u.len())?;
        need(op, "delta values (at least)", per_token, self.delta.len())?;
        need(op, "A values (at least)", ch.checked_mul(n), self.a.len())?;
        need(op, "D values (at least)", Some(ch), self.d.len())?;
        let bc = match len {
            0 => Some(0),
            l => (l - 1)
                .checked_mul(self.bc_stride)
                .and_then(|v| v.checked_add(n)),
        };
        need(op, "B values (at least)", bc, self.b.len())?;
        need(op, "C values (at least)", bc, self.c.len())?;
        need(op, "output values (at least)", per_token, y_len)
    }
}

fn scan_block(x: &ScanInputs<'_>, c0: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports the features `scan_block_avx512` is compiled for.
        unsafe { scan_block_avx512(x, c0, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports the features `scan_block_avx2` is compiled for.
        unsafe { scan_block_avx2(x, c0, out) };
        return;
    }
    scan_block_lanes(x, c0, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn scan_block_avx512(x: &ScanInputs<'_>, c0: usize, out: &mut [f32]) {
    scan_block_lanes(x, c0, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn scan_block_avx2(x: &ScanInputs<'_>, c0: usize, out: &mut [f32]) {
    scan_block_lanes(x, c0, out);
}

/// Scan channels `c0..c0+LANES` (lanes past `channels` are zero and
/// discarded), writing `out[t·LANES + lane]`.
#[inline(always)]
fn scan_block_lanes(x: &ScanInputs<'_>, c0: usize, out: &mut [f32]) {
    let (len, ch, n) = (x.len, x.channels, x.n);
    let count = LANES.min(ch - c0);
    let lanes = |src: &[f32], base: usize| {
        let mut v = [0.0f32; LANES];
        v[..count].copy_from_slice(&src[base..base + count]);
        v
    };
    // A transposed to [state][lane] and the state itself, per lane.
    let mut a = vec![[0.0f32; LANES]; n];
    for (j, aj) in a.iter_mut().enumerate() {
        for (l, al) in aj.iter_mut().enumerate().take(count) {
            *al = x.a[(c0 + l) * n + j];
        }
    }
    let d = lanes(x.d, c0);
    let mut state = vec![[0.0f32; LANES]; n];
    for t in 0..len {
        let dt = lanes(x.delta, t * ch + c0);
        let u = lanes(x.u, t * ch + c0);
        let mut dtu = [0.0f32; LANES];
        let mut acc = [0.0f32; LANES];
        for l in 0..LANES {
            dtu[l] = dt[l] * u[l];
        }
        let b = &x.b[t * x.bc_stride..][..n];
        let c = &x.c[t * x.bc_stride..][..n];
        for (j, (s, aj)) in state.iter_mut().zip(&a).enumerate() {
            let (bj, cj) = (b[j], c[j]);
            for l in 0..LANES {
                s[l] = exp_approx(dt[l] * aj[l]) * s[l] + dtu[l] * bj;
                acc[l] += s[l] * cj;
            }
        }
        let o = &mut out[t * LANES..(t + 1) * LANES];
        for l in 0..LANES {
            o[l] = acc[l] + d[l] * u[l];
        }
    }
}

/// The recurrence exactly as MODEL.md writes it (triple loop, libm `exp`,
/// f64 state), for tests.
pub fn selective_scan_naive(x: &ScanInputs<'_>) -> Vec<f32> {
    let (len, ch, n) = (x.len, x.channels, x.n);
    let mut y = vec![0.0; len * ch];
    for c in 0..ch {
        let mut s = vec![0.0f64; n];
        for t in 0..len {
            let dt = x.delta[t * ch + c] as f64;
            let u = x.u[t * ch + c] as f64;
            let mut acc = 0.0f64;
            for (j, sj) in s.iter_mut().enumerate() {
                let bj = x.b[t * x.bc_stride + j] as f64;
                let cj = x.c[t * x.bc_stride + j] as f64;
                *sj = (dt * x.a[c * n + j] as f64).exp() * *sj + dt * bj * u;
                acc += *sj * cj;
            }
            y[t * ch + c] = (acc + x.d[c] as f64 * u) as f32;
        }
    }
    y
}
