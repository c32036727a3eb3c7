//! The fast twin of [`super::selective_scan`]: the same recurrence,
//!
//! - with each task's 16 channels as SIMD lanes and 16 states kept in
//!   registers across the whole sequence (a state size above 16 runs in
//!   chunks of 16 states, each chunk's outputs summed);
//! - `exp(Δ·A)` as `2^(Δ·A·log₂e)` with `A·log₂e` packed at load: range
//!   reduction to `f ∈ [-½, ½]` and a degree-5 polynomial (AVX-512:
//!   `roundscale` and `scalef`, which also flushes underflow to 0);
//! - Δ computed once per (token, channel) inside the task, either read or
//!   as `softplus(x_dbl[t, ..R] · dt_projᵀ + bias)` ([`Delta::Projected`]),
//!   so the Mamba layer needs no Δ buffer and no separate softplus pass;
//! - the gate `y · silu(g)` applied on the scan's output, written straight
//!   into `y` (each task writes its own columns).

use std::cell::RefCell;

use rayon::prelude::*;

use super::activation::{silu, softplus};
use super::isa::Isa;
use super::kernels::{Kernels, kernels};
use crate::error::EngineError;

/// Channels per task, as SIMD lanes.
pub const LANES: usize = 16;

/// States per register chunk.
pub const CHUNK: usize = 16;

/// Where Δ comes from.
#[derive(Debug, Clone, Copy)]
pub enum Delta<'a> {
    /// Δ itself (after softplus), `len×channels`.
    Given(&'a [f32]),
    /// `Δ[t,c] = softplus(bias[c] + Σ_r x[t·stride + r] · W[c, r])`:
    /// `dt_proj` on the first `rank` columns of `x_dbl`, with `W` packed
    /// by [`pack_dt_weight`].
    Projected {
        /// Rows of the projection's input, `stride` apart.
        x: &'a [f32],
        /// Row stride of `x`.
        stride: usize,
        /// R, the projection's input width.
        rank: usize,
        /// `dt_proj.weight` from [`pack_dt_weight`].
        weight_t: &'a [f32],
        /// `dt_proj.bias`, `[channels]`.
        bias: &'a [f32],
    },
}

/// The scan's operands (layouts as [`super::selective_scan::ScanInputs`],
/// with `A` packed by [`pack_a`]).
#[derive(Debug, Clone, Copy)]
pub struct ScanFast<'a> {
    /// Sequence length L.
    pub len: usize,
    /// Channels (d_inner).
    pub channels: usize,
    /// State size N.
    pub n: usize,
    /// Post-conv activations `u`, `len×channels`.
    pub u: &'a [f32],
    /// Step sizes Δ.
    pub delta: Delta<'a>,
    /// `A·log₂e` from [`pack_a`].
    pub a2: &'a [f32],
    /// `B`, rows `bc_stride` apart.
    pub b: &'a [f32],
    /// `C`, rows `bc_stride` apart.
    pub c: &'a [f32],
    /// Row stride of `b` and `c`.
    pub bc_stride: usize,
    /// Skip weights D, `[channels]`.
    pub d: &'a [f32],
    /// The gate `g` (`y[t,c] *= silu(g[t·stride + c])`) and its row stride.
    pub gate: Option<(&'a [f32], usize)>,
}

/// `A` (`channels×n`, already `-exp(A_log)`) times log₂e, packed as
/// `[channels/16][n/16][16 states][16 lanes]` with zeros past `n` and
/// `channels`.
pub fn pack_a(a: &[f32], channels: usize, n: usize) -> Vec<f32> {
    let (blocks, chunks) = (channels.div_ceil(LANES), n.div_ceil(CHUNK));
    let mut packed = vec![0.0; blocks * chunks * CHUNK * LANES];
    for c in 0..channels {
        for j in 0..n {
            let (blk, lane, chunk, s) = (c / LANES, c % LANES, j / CHUNK, j % CHUNK);
            packed[((blk * chunks + chunk) * CHUNK + s) * LANES + lane] =
                a[c * n + j] * std::f32::consts::LOG2_E;
        }
    }
    packed
}

/// Pack a row-major `[channels, rank]` `dt_proj.weight` as
/// `[channels/16][rank][16 lanes]`, zeros past `channels`.
pub fn pack_dt_weight(w: &[f32], channels: usize, rank: usize) -> Vec<f32> {
    let mut packed = vec![0.0; channels.div_ceil(LANES) * rank * LANES];
    for c in 0..channels {
        for r in 0..rank {
            packed[((c / LANES) * rank + r) * LANES + c % LANES] = w[c * rank + r];
        }
    }
    packed
}

/// Run the scan into `y` (`len×channels`) on the `isa` path, or
/// [`EngineError::Shape`] when an operand is shorter than the sizes
/// need (nothing is written then).
pub fn selective_scan_fast(isa: Isa, x: &ScanFast<'_>, y: &mut [f32]) -> Result<(), EngineError> {
    check(x, y.len())?;
    let (len, ch, n) = (x.len, x.channels, x.n);
    if len == 0 || ch == 0 {
        return Ok(());
    }
    let k = kernels(isa);
    // B and C per state chunk, `[chunk][t][B 16 | C 16]`, zeros past n.
    let chunks = n.div_ceil(CHUNK);
    BC_SCRATCH.with_borrow_mut(|bc| {
        zeroed(bc, chunks * len * 2 * CHUNK);
        scan_blocks(k, x, bc, y)
    });
    Ok(())
}

/// `v` holding `n` zeros; its allocation is kept between calls.
fn zeroed(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

thread_local! {
    /// B and C regrouped per state chunk (the calling thread's, kept
    /// between calls so a step allocates nothing here).
    static BC_SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Each worker's Δ, u and accumulator rows for one channel block.
    static TASK_SCRATCH: RefCell<[Vec<f32>; 3]> =
        const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// The scan of every channel block, with `bc` zeroed to
/// `chunks × len × 2·CHUNK` values (checked by the caller).
fn scan_blocks(k: &Kernels, x: &ScanFast<'_>, bc: &mut [f32], y: &mut [f32]) {
    let (len, ch, n) = (x.len, x.channels, x.n);
    for t in 0..len {
        for j in 0..n {
            let at = ((j / CHUNK) * len + t) * 2 * CHUNK + j % CHUNK;
            bc[at] = x.b[t * x.bc_stride + j];
            bc[at + CHUNK] = x.c[t * x.bc_stride + j];
        }
    }
    let out = Shared(y.as_mut_ptr());
    let blocks = ch.div_ceil(LANES);
    let bc = &*bc;
    let task = |blk: usize| {
        TASK_SCRATCH.with_borrow_mut(|[dt, u, acc]| {
            for v in [&mut *dt, &mut *u, &mut *acc] {
                zeroed(v, len * LANES);
            }
            scan_block(k, x, bc, blk, dt, u, acc, out);
        })
    };
    if blocks > 1 && len * ch * n >= 1 << 15 {
        (0..blocks).into_par_iter().for_each(task);
    } else {
        (0..blocks).for_each(task);
    }
}

/// One block of `LANES` channels: Δ and u, every state chunk, then `y`.
#[allow(clippy::too_many_arguments)]
fn scan_block(
    k: &Kernels,
    x: &ScanFast<'_>,
    bc: &[f32],
    blk: usize,
    dt: &mut [f32],
    u: &mut [f32],
    acc: &mut [f32],
    out: Shared,
) {
    let (len, chunks) = (x.len, x.n.div_ceil(CHUNK));
    let c0 = blk * LANES;
    // SAFETY (all three): the table's ISA runs here, `selective_scan_fast`
    // checked that every operand holds `len` rows, and block `blk` alone
    // writes columns c0..c0+16 of `y`.
    unsafe { (k.scan_prepare)(x, c0, dt, u) };
    for chunk in 0..chunks {
        let a2: &[f32; CHUNK * LANES] = x.a2[(blk * chunks + chunk) * CHUNK * LANES..]
            [..CHUNK * LANES]
            .try_into()
            .expect("one packed chunk");
        let bc = &bc[chunk * len * 2 * CHUNK..][..len * 2 * CHUNK];
        // SAFETY: as above.
        unsafe { (k.scan_chunk)(dt, u, a2, bc, acc) };
    }
    // SAFETY: as above.
    unsafe { (k.scan_finish)(x, c0, acc, u, out.get()) };
}

/// Every slice of `x` (and a `y` of `y_len` values) long enough.
fn check(x: &ScanFast<'_>, y_len: usize) -> Result<(), EngineError> {
    let (len, ch, n) = (x.len, x.channels, x.n);
    let rows = |stride: usize, width: usize| match len {
        0 => Some(0),
        l => (l - 1).checked_mul(stride)?.checked_add(width),
    };
    let need = |name: &'static str, want: Option<usize>, actual: usize| match want {
        Some(w) if actual >= w => Ok(()),
        w => Err(EngineError::shape(
            "selective_scan_fast",
            name,
            w.unwrap_or(usize::MAX),
            actual,
        )),
    };
    let dense = rows(ch, ch);
    need("scan u", dense, x.u.len())?;
    need("scan output", dense, y_len)?;
    need("scan d", Some(ch), x.d.len())?;
    let packed = ch
        .div_ceil(LANES)
        .checked_mul(n.div_ceil(CHUNK))
        .and_then(|v| v.checked_mul(CHUNK * LANES));
    need("scan packed A", packed, x.a2.len())?;
    if x.bc_stride < n {
        return Err(EngineError::shape(
            "selective_scan_fast",
            "scan B/C row stride (at least N)",
            n,
            x.bc_stride,
        ));
    }
    need("scan B", rows(x.bc_stride, n), x.b.len())?;
    need("scan C", rows(x.bc_stride, n), x.c.len())?;
    match x.delta {
        Delta::Given(d) => need("scan delta", dense, d.len())?,
        Delta::Projected {
            x: xr,
            stride,
            rank,
            weight_t,
            bias,
        } => {
            if stride < rank {
                return Err(EngineError::shape(
                    "selective_scan_fast",
                    "scan dt_proj input stride (at least R)",
                    rank,
                    stride,
                ));
            }
            need("scan dt_proj input", rows(stride, rank), xr.len())?;
            let packed = ch
                .div_ceil(LANES)
                .checked_mul(rank)
                .and_then(|v| v.checked_mul(LANES));
            need("scan dt_proj weight", packed, weight_t.len())?;
            need("scan dt_proj bias", Some(ch), bias.len())?;
        }
    }
    if let Some((g, stride)) = x.gate {
        if stride < ch {
            return Err(EngineError::shape(
                "selective_scan_fast",
                "scan gate stride (at least channels)",
                ch,
                stride,
            ));
        }
        need("scan gate", rows(stride, ch), g.len())?;
    }
    Ok(())
}

/// A pointer that may cross into rayon tasks (each writes its own columns).
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: the tasks that share it write disjoint columns.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}
impl Shared {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Δ and `u` of channels `c0..c0+16` (zeros past `channels`) as `[t][16]`.
#[inline(always)]
pub(crate) fn prepare_body(x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]) {
    let ch = x.channels;
    let count = LANES.min(ch - c0);
    for t in 0..x.len {
        let (dt, u) = (&mut dt[t * LANES..][..LANES], &mut u[t * LANES..][..LANES]);
        u[..count].copy_from_slice(&x.u[t * ch + c0..][..count]);
        match x.delta {
            Delta::Given(d) => dt[..count].copy_from_slice(&d[t * ch + c0..][..count]),
            Delta::Projected {
                x: xr,
                stride,
                rank,
                weight_t,
                bias,
            } => {
                let mut v = [0.0f32; LANES];
                v[..count].copy_from_slice(&bias[c0..c0 + count]);
                let row = &xr[t * stride..][..rank];
                let wb = &weight_t[(c0 / LANES) * rank * LANES..][..rank * LANES];
                for (&xv, w) in row.iter().zip(wb.chunks_exact(LANES)) {
                    for l in 0..LANES {
                        v[l] += xv * w[l];
                    }
                }
                let dt: &mut [f32; LANES] = dt.try_into().expect("lanes");
                for l in 0..LANES {
                    dt[l] = softplus(v[l]);
                }
            }
        }
    }
}

/// `2^x` for lanes code: `x = k + f`, `f ∈ [-½, ½]`, `2^f` by a degree-5
/// minimax polynomial (relative error 7.5e-8 before rounding, under 2.5e-7
/// in f32, tested), `2^k` in the exponent bits; `x` is clamped to
/// [-126, 126].
#[inline(always)]
pub fn exp2_approx(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer.
    let x = x.clamp(-126.0, 126.0);
    let shifted = x + MAGIC;
    let k = shifted - MAGIC;
    let k_int = shifted.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let f = x - k;
    poly(f) * f32::from_bits(((k_int + 127) as u32) << 23)
}

/// The minimax polynomial of `2^f` on `[-½, ½]` for relative error,
/// coefficients of `f⁰..f⁵` (Remez exchange; two degrees fewer than the
/// Taylor series for the same f32 accuracy, which saves two of the scan's
/// fifteen vector operations per state).
pub(crate) const POLY: [f32; 6] = [
    1.000_000_1,
    0.693_146_97,
    0.240_221_2,
    0.055_507_133,
    0.009_675_541,
    0.001_327_647_2,
];

/// `2^f` on `[-½, ½]` by [`POLY`].
#[inline(always)]
fn poly(f: f32) -> f32 {
    const C: [f32; 6] = POLY;
    C[0] + f * (C[1] + f * (C[2] + f * (C[3] + f * (C[4] + f * C[5]))))
}

/// One chunk of 16 states over the whole sequence, lanes code:
/// `acc[t] += Σ_j s_j[t]·C[t,j]`.
#[inline(always)]
pub(crate) fn chunk_body(
    dt: &[f32],
    u: &[f32],
    a2: &[f32; CHUNK * LANES],
    bc: &[f32],
    acc: &mut [f32],
) {
    let mut s = [[0.0f32; LANES]; CHUNK];
    let len = acc.len() / LANES;
    for t in 0..len {
        let dt: &[f32; LANES] = dt[t * LANES..][..LANES].try_into().expect("lanes");
        let u: &[f32; LANES] = u[t * LANES..][..LANES].try_into().expect("lanes");
        let bct = &bc[t * 2 * CHUNK..][..2 * CHUNK];
        let acc: &mut [f32; LANES] = (&mut acc[t * LANES..][..LANES]).try_into().expect("lanes");
        let mut dtu = [0.0f32; LANES];
        for l in 0..LANES {
            dtu[l] = dt[l] * u[l];
        }
        for (j, s) in s.iter_mut().enumerate() {
            let (bj, cj) = (bct[j], bct[CHUNK + j]);
            let a = &a2[j * LANES..][..LANES];
            for l in 0..LANES {
                s[l] = exp2_approx(dt[l] * a[l]) * s[l] + dtu[l] * bj;
                acc[l] += s[l] * cj;
            }
        }
    }
}

/// `y[t, c0..] = (acc + D·u) [· silu(g)]` for the block's valid channels.
///
/// # Safety
/// `y` must hold `len×channels` values whose columns `c0..c0+16` no one
/// else touches meanwhile.
#[inline(always)]
pub(crate) unsafe fn finish_body(x: &ScanFast<'_>, c0: usize, acc: &[f32], u: &[f32], y: *mut f32) {
    let ch = x.channels;
    let count = LANES.min(ch - c0);
    let d = &x.d[c0..c0 + count];
    for t in 0..x.len {
        // SAFETY: the caller's contract; the row's columns are inside `y`.
        let row = unsafe { std::slice::from_raw_parts_mut(y.add(t * ch + c0), count) };
        let g = x.gate.map(|(g, stride)| &g[t * stride + c0..][..count]);
        let (acc, u) = (&acc[t * LANES..][..count], &u[t * LANES..][..count]);
        for (i, y) in row.iter_mut().enumerate() {
            let v = acc[i] + d[i] * u[i];
            *y = match g {
                Some(g) => v * silu(g[i]),
                None => v,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_approx_is_within_f32_rounding_of_exp2() {
        let mut worst = 0.0f64;
        // The scan's range, Δ·A·log₂e ≤ 0, and a little above.
        for i in 0..=200_000 {
            let x = -125.0 + 127.0 * f64::from(i) / 200_000.0;
            let got = f64::from(exp2_approx(x as f32));
            let want = (x as f32 as f64).exp2();
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 2.5e-7, "relative error {worst:e}");
        assert_eq!(exp2_approx(-1000.0), exp2_approx(-126.0), "clamped below");
    }
}
