//! AVX2 + FMA kernels (16 ymm registers): the conv/GEMM micro-kernel in
//! intrinsics, and the generic bodies compiled for AVX2+FMA.

use std::arch::x86_64::*;

use crate::ops::conv2d_fast::{BLOCK, Tile, at_pixel};
use crate::ops::isa::Isa;
use crate::ops::kernels::{KernelNames, Kernels, generic_bodies_for};
use crate::ops::selective_scan_fast::{CHUNK, LANES as SCAN_LANES, POLY};
use crate::ops::winograd::{XI, tile_lines};

/// The generic bodies compiled for AVX2+FMA (the entries with no
/// intrinsics of their own use them).
#[allow(dead_code)]
mod lanes {
    super::generic_bodies_for!("avx2,fma");
}

/// The generic table with AVX2's entries.
pub(crate) fn plug(mut k: Kernels) -> Kernels {
    k.isa = Isa::Avx2Fma;
    k.names = KernelNames {
        tile: "avx2 6x16 kc256",
        winograd: "avx2 input + lanes@avx2 output",
        scan: "avx2 chunk (exp2) + lanes@avx2",
        elementwise: "lanes@avx2",
    };
    k.tile = run_pixels;
    k.tile_pixels = 6;
    k.wino_input = wino_input_avx2;
    k.wino_output = lanes::wino_output;
    k.scan_prepare = lanes::scan_prepare;
    k.scan_chunk = scan_chunk_avx2;
    k.scan_finish = lanes::scan_finish;
    k.conv1d = lanes::conv1d;
    k.layer_norm = lanes::layer_norm;
    k.maxpool_row = lanes::maxpool_row;
    k.image_norm = lanes::image_norm;
    k
}

/// Input channels per K block of a 1×1 tile: a half block's weight panel
/// (`KC × 16` values, 16 KiB) stays in L1 while every 6-pixel tile of the
/// run reads it, instead of streaming the whole `cin × 32` panel (64–128
/// KiB for the Mamba projections) from L2 once per tile.
const KC: usize = 256;

/// `n` pixels: per half block (16 channels), per K block where the tile
/// is 1×1 (the projections and the Winograd GEMMs) and the block full,
/// tiles of 6 pixels, then one tile of the rest.
///
/// # Safety
/// As [`crate::ops::kernels::TileFn`]; the CPU has AVX2 and FMA.
unsafe fn run_pixels(t: &Tile, n: usize) {
    let kblocked = t.nky * t.nkx == 1 && t.nch == BLOCK && t.cin > KC;
    let kc = if kblocked { KC } else { t.cin.max(1) };
    for half in 0..2 {
        if half * 16 >= t.nch {
            break;
        }
        let mut k0 = 0;
        loop {
            let part = Part {
                half,
                k0,
                k1: (k0 + kc).min(t.cin),
                first: k0 == 0,
                last: k0 + kc >= t.cin,
            };
            let mut p0 = 0;
            while n - p0 >= 6 {
                // SAFETY: the caller's tile covers these pixels.
                unsafe { tile_6x16::<6>(t, p0, &part) };
                p0 += 6;
            }
            // SAFETY: as above.
            unsafe {
                match n - p0 {
                    5 => tile_6x16::<5>(t, p0, &part),
                    4 => tile_6x16::<4>(t, p0, &part),
                    3 => tile_6x16::<3>(t, p0, &part),
                    2 => tile_6x16::<2>(t, p0, &part),
                    1 => tile_6x16::<1>(t, p0, &part),
                    _ => {}
                }
            }
            if part.last {
                break;
            }
            k0 += kc;
        }
    }
}

/// The part of the reduction and of the block one tile call computes.
struct Part {
    /// Half block: channels `16·half ..16·half + 16`.
    half: usize,
    /// Input channels `k0..k1` of every tap.
    k0: usize,
    k1: usize,
    /// The first K block: start from the bias and the residual, not from
    /// the partial sums already in the output.
    first: bool,
    /// The last K block: apply the ReLU.
    last: bool,
}

/// The AVX2+FMA micro-kernel: `P ≤ 6` pixels × 16 channels in `2·P ≤ 12`
/// accumulators, 2 weight registers and one broadcast input (15 of the
/// 16 ymm registers). The residual is added at the start, so K blocks
/// after the first continue from the output (which the residual may be).
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_6x16<const P: usize>(t: &Tile, first: usize, part: &Part) {
    let (inp, out, res) = at_pixel(t, first);
    let h0 = part.half * 16;
    let nch = (t.nch - h0).min(16);
    // SAFETY: the caller guarantees the tile's pointers cover every tap
    // and pixel read, the block's 32 weight and bias values per row, and
    // `nch` channels of each output (and residual) pixel; partial halves
    // go through a stack copy so only `nch` channels are read and written.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; P];
        for (p, a) in acc.iter_mut().enumerate() {
            let o = out.add(p * t.ostride + h0);
            if part.first {
                let mut v = [0.0f32; 16];
                std::ptr::copy_nonoverlapping(t.bias.add(h0), v.as_mut_ptr(), 16);
                if !res.is_null() {
                    let r = res.add(p * t.ostride + h0);
                    for (j, v) in v.iter_mut().enumerate().take(nch) {
                        *v += *r.add(j);
                    }
                }
                a[0] = _mm256_loadu_ps(v.as_ptr());
                a[1] = _mm256_loadu_ps(v.as_ptr().add(8));
            } else {
                // Only K-blocked calls (full blocks) get here.
                a[0] = _mm256_loadu_ps(o);
                a[1] = _mm256_loadu_ps(o.add(8));
            }
        }
        for ky in 0..t.nky {
            for kx in 0..t.nkx {
                let ip = inp.add(ky * t.row + kx * t.tapx);
                let wp = t.wgt.add(ky * t.wky + kx * t.wkx + h0);
                for ci in part.k0..part.k1 {
                    let w = wp.add(ci * BLOCK);
                    let w0 = _mm256_loadu_ps(w);
                    let w1 = _mm256_loadu_ps(w.add(8));
                    for (p, a) in acc.iter_mut().enumerate() {
                        let x = _mm256_broadcast_ss(&*ip.add(p * t.px + ci));
                        a[0] = _mm256_fmadd_ps(x, w0, a[0]);
                        a[1] = _mm256_fmadd_ps(x, w1, a[1]);
                    }
                }
            }
        }
        let zero = _mm256_setzero_ps();
        for (p, a) in acc.iter().enumerate() {
            let o = out.add(p * t.ostride + h0);
            let (mut v0, mut v1) = (a[0], a[1]);
            if part.last && t.relu {
                v0 = _mm256_max_ps(v0, zero);
                v1 = _mm256_max_ps(v1, zero);
            }
            if nch == 16 {
                _mm256_storeu_ps(o, v0);
                _mm256_storeu_ps(o.add(8), v1);
            } else {
                let mut v = [0.0f32; 16];
                _mm256_storeu_ps(v.as_mut_ptr(), v0);
                _mm256_storeu_ps(v.as_mut_ptr().add(8), v1);
                std::ptr::copy_nonoverlapping(v.as_ptr(), o, nch);
            }
        }
    }
}

/// The first `n` (at most 8) lanes as a `maskload`/`maskstore` mask.
#[inline(always)]
fn lanes8(n: usize) -> __m256i {
    const ALL: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
    // SAFETY: `8 - min(n, 8)` ≤ 8, so the 8 values read are inside `ALL`.
    unsafe { _mm256_loadu_si256(ALL.as_ptr().add(8 - n.min(8)).cast()) }
}

/// [`winograd::input_body`] in AVX2 intrinsics: per tile and 8 channels,
/// the 16 input vectors (zero outside the image) loaded, transformed in
/// registers and stored (masked in a last group of fewer than 8).
///
/// # Safety
/// The CPU must have AVX2; the entry's contract
/// ([`crate::ops::kernels::WinoInputFn`]).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn wino_input_avx2(
    input: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    tw: usize,
    t0: usize,
    nt: usize,
    v: &mut [f32],
) {
    let slab = nt * cin;
    assert!(input.len() >= h * w * cin && v.len() >= XI * slab);
    for i in 0..nt {
        let (ty, tx) = ((t0 + i) / tw, (t0 + i) % tw);
        let (rows, cols) = (tile_lines(ty, h), tile_lines(tx, w));
        for c0 in (0..cin).step_by(8) {
            let mask = lanes8(cin - c0);
            let full = cin - c0 >= 8;
            // Input value (r, c) of the tile: zero outside the image
            // (macros, so the loads stay in this AVX2 function).
            macro_rules! load {
                ($r:expr, $c:expr) => {
                    match (rows[$r], cols[$c]) {
                        // SAFETY: pixel (iy, ix) is inside the image, whose
                        // `h·w·cin` values `input` holds (asserted); lanes
                        // past `cin - c0` are masked off.
                        (Some(iy), Some(ix)) => unsafe {
                            let p = input.as_ptr().add((iy * w + ix) * cin + c0);
                            if full {
                                _mm256_loadu_ps(p)
                            } else {
                                _mm256_maskload_ps(p, mask)
                            }
                        },
                        _ => _mm256_setzero_ps(),
                    }
                };
            }
            macro_rules! column {
                ($c:expr) => {{
                    let (d0, d1, d2, d3) = (load!(0, $c), load!(1, $c), load!(2, $c), load!(3, $c));
                    [
                        _mm256_sub_ps(d0, d2),
                        _mm256_add_ps(d1, d2),
                        _mm256_sub_ps(d2, d1),
                        _mm256_sub_ps(d1, d3),
                    ]
                }};
            }
            let t = [column!(0), column!(1), column!(2), column!(3)];
            // Position (a, b) of tile i, channels c0.. (masked to `cin`),
            // lies inside `v`'s `16·nt·cin` values (asserted).
            let dst = v.as_mut_ptr().wrapping_add(i * cin + c0);
            macro_rules! row {
                ($a:expr) => {{
                    let out = [
                        _mm256_sub_ps(t[0][$a], t[2][$a]),
                        _mm256_add_ps(t[1][$a], t[2][$a]),
                        _mm256_sub_ps(t[2][$a], t[1][$a]),
                        _mm256_sub_ps(t[1][$a], t[3][$a]),
                    ];
                    for (b, o) in out.into_iter().enumerate() {
                        // SAFETY: as above.
                        unsafe {
                            let p = dst.add(($a * 4 + b) * slab);
                            if full {
                                _mm256_storeu_ps(p, o)
                            } else {
                                _mm256_maskstore_ps(p, mask, o)
                            }
                        };
                    }
                }};
            }
            row!(0);
            row!(1);
            row!(2);
            row!(3);
        }
    }
}

/// [`crate::ops::selective_scan_fast::chunk_body`] in AVX2 intrinsics: in
/// four passes of 8 lanes × 8 states, so each pass keeps its 8 states in
/// 8 ymm registers across the whole sequence (16 states × 16 lanes would
/// need 32); each pass adds its states' outputs into `acc`. exp2 as the
/// lanes code: clamp to [-126, 126], round to nearest, the degree-5
/// polynomial, `2^k` in the exponent bits.
///
/// # Safety
/// The CPU must have AVX2 and FMA; the slices are bounds-checked
/// (asserted).
#[target_feature(enable = "avx2,fma")]
unsafe fn scan_chunk_avx2(
    dt: &[f32],
    u: &[f32],
    a2: &[f32; CHUNK * SCAN_LANES],
    bc: &[f32],
    acc: &mut [f32],
) {
    let len = acc.len() / SCAN_LANES;
    assert!(
        dt.len() >= len * SCAN_LANES && u.len() >= len * SCAN_LANES && bc.len() >= len * 2 * CHUNK
    );
    let c: [__m256; 6] = POLY.map(|v| _mm256_set1_ps(v));
    let (lo, hi) = (_mm256_set1_ps(-126.0), _mm256_set1_ps(126.0));
    let bias = _mm256_set1_epi32(127);
    // SAFETY: every load and store below is inside the slices (asserted;
    // `a2` is one chunk by type).
    unsafe {
        for l0 in [0, 8] {
            for j0 in [0, 8] {
                let a: [__m256; 8] = std::array::from_fn(|j| {
                    _mm256_loadu_ps(a2.as_ptr().add((j0 + j) * SCAN_LANES + l0))
                });
                let mut s = [_mm256_setzero_ps(); 8];
                for t in 0..len {
                    let dtv = _mm256_loadu_ps(dt.as_ptr().add(t * SCAN_LANES + l0));
                    let uv = _mm256_loadu_ps(u.as_ptr().add(t * SCAN_LANES + l0));
                    let dtu = _mm256_mul_ps(dtv, uv);
                    let bct = bc.as_ptr().add(t * 2 * CHUNK + j0);
                    let ap = acc.as_mut_ptr().add(t * SCAN_LANES + l0);
                    let mut y = [_mm256_loadu_ps(ap), _mm256_setzero_ps()];
                    macro_rules! state {
                        ($($j:literal)+) => {$(
                            let x = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(dtv, a[$j]), lo), hi);
                            let k = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x);
                            let f = _mm256_sub_ps(x, k);
                            let mut p = c[5];
                            p = _mm256_fmadd_ps(p, f, c[4]);
                            p = _mm256_fmadd_ps(p, f, c[3]);
                            p = _mm256_fmadd_ps(p, f, c[2]);
                            p = _mm256_fmadd_ps(p, f, c[1]);
                            p = _mm256_fmadd_ps(p, f, c[0]);
                            let two_k = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(
                                _mm256_add_epi32(_mm256_cvtps_epi32(k), bias),
                            ));
                            let e = _mm256_mul_ps(p, two_k);
                            let bj = _mm256_broadcast_ss(&*bct.add($j));
                            s[$j] = _mm256_fmadd_ps(e, s[$j], _mm256_mul_ps(dtu, bj));
                            let cj = _mm256_broadcast_ss(&*bct.add(CHUNK + $j));
                            y[$j % 2] = _mm256_fmadd_ps(s[$j], cj, y[$j % 2]);
                        )+};
                    }
                    state!(0 1 2 3 4 5 6 7);
                    _mm256_storeu_ps(ap, _mm256_add_ps(y[0], y[1]));
                }
            }
        }
    }
}
