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
use super::isa::{Isa, dispatch};
use crate::error::EngineError;

/// Channels per task, as SIMD lanes.
pub const LANES: usize = 16;

/// States per register chunk.
const CHUNK: usize = 16;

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
    let isa = if isa.is_available() {
        isa
    } else {
        Isa::Portable
    };
    // B and C per state chunk, `[chunk][t][B 16 | C 16]`, zeros past n.
    let chunks = n.div_ceil(CHUNK);
    BC_SCRATCH.with_borrow_mut(|bc| {
        zeroed(bc, chunks * len * 2 * CHUNK);
        scan_blocks(isa, x, bc, y)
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
fn scan_blocks(isa: Isa, x: &ScanFast<'_>, bc: &mut [f32], y: &mut [f32]) {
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
            scan_block(isa, x, bc, blk, dt, u, acc, out);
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
    isa: Isa,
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
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `selective_scan_fast` checked that the CPU has AVX-512F
        // and that every operand holds `len` rows.
        Isa::Amx | Isa::Avx512 => unsafe { prepare_avx512(x, c0, dt, u) },
        _ => prepare(isa, x, c0, dt, u),
    }
    for chunk in 0..chunks {
        let a2: &[f32; CHUNK * LANES] = x.a2[(blk * chunks + chunk) * CHUNK * LANES..]
            [..CHUNK * LANES]
            .try_into()
            .expect("one packed chunk");
        let bc = &bc[chunk * len * 2 * CHUNK..][..len * 2 * CHUNK];
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Amx | Isa::Avx512 => {
                // SAFETY: `usable` above checked that the CPU has AVX-512F.
                unsafe { chunk_avx512(dt, u, a2, bc, acc) }
            }
            _ => chunk_scan(isa, dt, u, a2, bc, acc),
        }
    }
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above; block `blk` alone writes columns c0..c0+16 of
        // `y`, which `check` sized for `len` rows.
        Isa::Amx | Isa::Avx512 => unsafe { finish_avx512(x, c0, acc, u, out) },
        // SAFETY: as above.
        _ => unsafe { finish(isa, x, c0, acc, u, out) },
    }
}

/// [`prepare_body`] in AVX-512 intrinsics: masked loads of the block's
/// columns (no per-row copies), `dt_proj` as 16-lane FMAs and a vector
/// softplus, [`PREPARE_ROWS`] tokens at a time (one token's `R` FMAs and
/// softplus are a chain of dependent operations; several tokens' chains
/// interleave).
///
/// # Safety
/// The CPU must have AVX-512F, `x` must have passed `check`, and `dt`
/// and `u` must hold `len × 16` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn prepare_avx512(x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]) {
    use std::arch::x86_64::*;

    use super::vmath::softplus512;
    let ch = x.channels;
    let mask = lane_mask(ch - c0);
    assert!(dt.len() >= x.len * LANES && u.len() >= x.len * LANES);
    // SAFETY: rows t < len of `u` and Δ hold columns c0..c0+count (checked
    // by `check`), masked lanes are not read, and `dt`/`u` hold `len` rows
    // of 16 (asserted). Rows past `len` in a last group are computed on
    // row `len - 1` and not stored.
    unsafe {
        for t in 0..x.len {
            let uv = _mm512_maskz_loadu_ps(mask, x.u.as_ptr().add(t * ch + c0));
            _mm512_storeu_ps(u.as_mut_ptr().add(t * LANES), uv);
        }
        match x.delta {
            Delta::Given(d) => {
                for t in 0..x.len {
                    let v = _mm512_maskz_loadu_ps(mask, d.as_ptr().add(t * ch + c0));
                    _mm512_storeu_ps(dt.as_mut_ptr().add(t * LANES), v);
                }
            }
            Delta::Projected {
                x: xr,
                stride,
                rank,
                weight_t,
                bias,
            } => {
                let b = _mm512_maskz_loadu_ps(mask, bias.as_ptr().add(c0));
                let wb = weight_t.as_ptr().add((c0 / LANES) * rank * LANES);
                for t0 in (0..x.len).step_by(PREPARE_ROWS) {
                    let rows: [*const f32; PREPARE_ROWS] =
                        std::array::from_fn(|i| xr.as_ptr().add((t0 + i).min(x.len - 1) * stride));
                    let mut v = [b; PREPARE_ROWS];
                    for r in 0..rank {
                        let w = _mm512_loadu_ps(wb.add(r * LANES));
                        for i in 0..PREPARE_ROWS {
                            v[i] = _mm512_fmadd_ps(_mm512_set1_ps(*rows[i].add(r)), w, v[i]);
                        }
                    }
                    for (i, v) in v.iter().enumerate().take(x.len - t0) {
                        _mm512_storeu_ps(dt.as_mut_ptr().add((t0 + i) * LANES), softplus512(*v));
                    }
                }
            }
        }
    }
}

/// Tokens whose Δ [`prepare_avx512`] computes together.
#[cfg(target_arch = "x86_64")]
const PREPARE_ROWS: usize = 8;

/// [`finish`] in AVX-512 intrinsics: `y = (acc + D·u) [· silu(g)]` with a
/// vector silu and masked stores of the block's valid columns.
///
/// # Safety
/// As [`finish`], and the CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn finish_avx512(x: &ScanFast<'_>, c0: usize, acc: &[f32], u: &[f32], y: Shared) {
    use std::arch::x86_64::*;

    use super::vmath::silu512;
    let ch = x.channels;
    let mask = lane_mask(ch - c0);
    assert!(acc.len() >= x.len * LANES && u.len() >= x.len * LANES);
    // SAFETY: the caller's contract for `y`; `acc`/`u` hold `len` rows of
    // 16 (asserted), and the gate rows hold columns c0..c0+count (checked
    // by `check`); masked lanes are neither read nor written.
    unsafe {
        let dv = _mm512_maskz_loadu_ps(mask, x.d.as_ptr().add(c0));
        for t in 0..x.len {
            let mut v = _mm512_fmadd_ps(
                dv,
                _mm512_loadu_ps(u.as_ptr().add(t * LANES)),
                _mm512_loadu_ps(acc.as_ptr().add(t * LANES)),
            );
            if let Some((g, stride)) = x.gate {
                let gv = _mm512_maskz_loadu_ps(mask, g.as_ptr().add(t * stride + c0));
                v = _mm512_mul_ps(v, silu512(gv));
            }
            _mm512_mask_storeu_ps(y.get().add(t * ch + c0), mask, v);
        }
    }
}

/// The first `n` (at most 16) lanes.
#[cfg(target_arch = "x86_64")]
fn lane_mask(n: usize) -> u16 {
    ((1u32 << n.min(LANES)) - 1) as u16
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

dispatch!(prepare, prepare_body, (x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]));
dispatch!(
    chunk_scan,
    chunk_body,
    (dt: &[f32], u: &[f32], a2: &[f32; CHUNK * LANES], bc: &[f32], acc: &mut [f32])
);
dispatch!(
    finish_row,
    finish_body,
    (acc: &[f32], u: &[f32], d: &[f32], g: Option<&[f32]>, y: &mut [f32])
);

/// Δ and `u` of channels `c0..c0+16` (zeros past `channels`) as `[t][16]`.
#[inline(always)]
fn prepare_body(x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]) {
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
const POLY: [f32; 6] = [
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
fn chunk_body(dt: &[f32], u: &[f32], a2: &[f32; CHUNK * LANES], bc: &[f32], acc: &mut [f32]) {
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

/// [`chunk_body`] in AVX-512 intrinsics, the 16 states in 16 registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn chunk_avx512(dt: &[f32], u: &[f32], a2: &[f32; CHUNK * LANES], bc: &[f32], acc: &mut [f32]) {
    use std::arch::x86_64::*;
    let len = acc.len() / LANES;
    assert!(dt.len() >= len * LANES && u.len() >= len * LANES && bc.len() >= len * 2 * CHUNK);
    // SAFETY: every load and store below is inside the slices, whose
    // lengths the assert checks (`a2` is one chunk by type).
    unsafe {
        let mut s = [_mm512_setzero_ps(); CHUNK];
        let c: [__m512; 6] = POLY.map(|v| _mm512_set1_ps(v));
        for t in 0..len {
            let dtv = _mm512_loadu_ps(dt.as_ptr().add(t * LANES));
            let uv = _mm512_loadu_ps(u.as_ptr().add(t * LANES));
            let dtu = _mm512_mul_ps(dtv, uv);
            let bct = bc.as_ptr().add(t * 2 * CHUNK);
            let ap = acc.as_mut_ptr().add(t * LANES);
            // Two partial sums of the output, over even and odd states,
            // halve its chain of dependent FMAs.
            let mut y = [_mm512_loadu_ps(ap), _mm512_setzero_ps()];
            // Written out per state (a loop here was not unrolled, which
            // kept the states in memory): constant indices keep them in
            // registers.
            macro_rules! state {
                ($($j:literal)+) => {$(
                    let x = _mm512_mul_ps(dtv, _mm512_loadu_ps(a2.as_ptr().add($j * LANES)));
                    let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x);
                    let f = _mm512_sub_ps(x, k);
                    let mut p = c[5];
                    p = _mm512_fmadd_ps(p, f, c[4]);
                    p = _mm512_fmadd_ps(p, f, c[3]);
                    p = _mm512_fmadd_ps(p, f, c[2]);
                    p = _mm512_fmadd_ps(p, f, c[1]);
                    p = _mm512_fmadd_ps(p, f, c[0]);
                    let e = _mm512_scalef_ps(p, k);
                    let bj = _mm512_set1_ps(*bct.add($j));
                    s[$j] = _mm512_fmadd_ps(e, s[$j], _mm512_mul_ps(dtu, bj));
                    y[$j % 2] = _mm512_fmadd_ps(s[$j], _mm512_set1_ps(*bct.add(CHUNK + $j)), y[$j % 2]);
                )+};
            }
            state!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15);
            _mm512_storeu_ps(ap, _mm512_add_ps(y[0], y[1]));
        }
    }
}

/// `y[t, c0..] = (acc + D·u) [· silu(g)]` for the block's valid channels.
///
/// # Safety
/// `y` must hold `len×channels` values whose columns `c0..c0+16` no one
/// else touches meanwhile.
unsafe fn finish(isa: Isa, x: &ScanFast<'_>, c0: usize, acc: &[f32], u: &[f32], y: Shared) {
    let ch = x.channels;
    let count = LANES.min(ch - c0);
    let d = &x.d[c0..c0 + count];
    for t in 0..x.len {
        // SAFETY: the caller's contract; the row's columns are inside `y`.
        let row = unsafe { std::slice::from_raw_parts_mut(y.get().add(t * ch + c0), count) };
        let g = x.gate.map(|(g, stride)| &g[t * stride + c0..][..count]);
        finish_row(
            isa,
            &acc[t * LANES..][..count],
            &u[t * LANES..][..count],
            d,
            g,
            row,
        );
    }
}

#[inline(always)]
fn finish_body(acc: &[f32], u: &[f32], d: &[f32], g: Option<&[f32]>, y: &mut [f32]) {
    for (i, y) in y.iter_mut().enumerate() {
        let v = acc[i] + d[i] * u[i];
        *y = match g {
            Some(g) => v * silu(g[i]),
            None => v,
        };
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
