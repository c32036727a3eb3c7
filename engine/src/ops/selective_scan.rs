//! The Mamba layer's selective scan:
//! `s[t,c,n] = exp(Δ[t,c]·A[c,n])·s[t-1,c,n] + Δ[t,c]·B[t,n]·u[t,c]`,
//! `y[t,c] = Σ_n s[t,c,n]·C[t,n] + D[c]·u[t,c]`, with `s[-1] = 0`.

use rayon::prelude::*;

use super::activation::exp_nonpositive;

/// Channels one task scans together.
const CHANNEL_BLOCK: usize = 32;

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

/// Run the scan into `y` (`len×channels`). `scratch` (kept between calls)
/// holds the channel-major result before it is transposed into `y`.
pub fn selective_scan(x: &ScanInputs<'_>, scratch: &mut Vec<f32>, y: &mut [f32]) {
    let (len, ch) = (x.len, x.channels);
    scratch.resize(len * ch, 0.0);
    scratch
        .par_chunks_mut(CHANNEL_BLOCK * len)
        .enumerate()
        .for_each(|(blk, out)| {
            let c0 = blk * CHANNEL_BLOCK;
            scan_block(x, c0, out.len() / len, out);
        });
    for t in 0..len {
        for c in 0..ch {
            y[t * ch + c] = scratch[c * len + t];
        }
    }
}

fn scan_block(x: &ScanInputs<'_>, c0: usize, count: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports the features `scan_block_avx2` is compiled for.
        unsafe { scan_block_avx2(x, c0, count, out) };
        return;
    }
    scan_block_generic(x, c0, count, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn scan_block_avx2(x: &ScanInputs<'_>, c0: usize, count: usize, out: &mut [f32]) {
    scan_block_generic(x, c0, count, out);
}

/// Scan channels `c0..c0+count`, writing `out[(c-c0)·len + t]`.
#[inline(always)]
fn scan_block_generic(x: &ScanInputs<'_>, c0: usize, count: usize, out: &mut [f32]) {
    let (len, ch, n) = (x.len, x.channels, x.n);
    let mut state = vec![0.0f32; n];
    for i in 0..count {
        let c = c0 + i;
        let a = &x.a[c * n..(c + 1) * n];
        state.fill(0.0);
        for t in 0..len {
            let dt = x.delta[t * ch + c];
            let ut = x.u[t * ch + c];
            let dtu = dt * ut;
            let b = &x.b[t * x.bc_stride..][..n];
            let cc = &x.c[t * x.bc_stride..][..n];
            let mut acc = 0.0f32;
            for j in 0..n {
                let s = exp_nonpositive(dt * a[j]) * state[j] + dtu * b[j];
                state[j] = s;
                acc += s * cc[j];
            }
            out[i * len + t] = acc + x.d[c] * ut;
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
            for j in 0..n {
                let bj = x.b[t * x.bc_stride + j] as f64;
                let cj = x.c[t * x.bc_stride + j] as f64;
                s[j] = (dt * x.a[c * n + j] as f64).exp() * s[j] + dt * bj * u;
                acc += s[j] * cj;
            }
            y[t * ch + c] = (acc + x.d[c] as f64 * u) as f32;
        }
    }
    y
}
