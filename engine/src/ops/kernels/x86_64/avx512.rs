//! AVX-512F kernels: the 12×32 conv/GEMM micro-kernel with weight
//! prefetch, the Winograd input and fused output transforms, the scan's
//! Δ projection, state chunk (exp2 by `roundscale`/`scalef`) and output,
//! conv1d + SiLU, and the generic bodies compiled for AVX-512F.

use std::arch::x86_64::*;

use crate::ops::conv2d_fast::{BLOCK, Tile, at_pixel};
use crate::ops::isa::Isa;
use crate::ops::kernels::{KernelNames, Kernels, generic_bodies_for};
use crate::ops::selective_scan_fast::{CHUNK, Delta, LANES, POLY, ScanFast};
use crate::ops::vmath::{silu512, softplus512};
#[allow(unused_imports)]
use crate::ops::winograd::{self, Geometry, XI, tile_lines};
#[allow(unused_imports)]
use crate::ops::{mamba_fast, selective_scan_fast};

/// The generic bodies compiled for AVX-512F (the entries with no
/// intrinsics of their own use them).
#[allow(dead_code)]
mod lanes {
    super::generic_bodies_for!("avx512f");
}

/// The generic table with AVX-512's entries.
pub(crate) fn plug(mut k: Kernels) -> Kernels {
    k.isa = Isa::Avx512;
    k.names = KernelNames {
        tile: "avx512 12x32",
        winograd: "avx512",
        scan: "avx512",
        elementwise: "avx512 + lanes@avx512",
    };
    k.tile = run_pixels;
    k.tile_pixels = 12;
    k.wino_input = wino_input;
    k.wino_output = wino_output;
    k.scan_prepare = scan_prepare;
    k.scan_chunk = scan_chunk;
    k.scan_finish = scan_finish;
    k.conv1d = conv1d;
    k.layer_norm = lanes::layer_norm;
    k.maxpool_row = lanes::maxpool_row;
    k.image_norm = lanes::image_norm;
    k
}

/// Weight rows (`ci` steps) the AVX-512 kernel prefetches ahead: 4 KB,
/// far enough to hide a miss to memory when weights stream from beyond L2
/// (`cargo bench --bench cpu_ops cold`: 8 rows were 5–15 % slower on the
/// out_proj and layer-4 shapes, 16–64 rows alike).
const PREFETCH: usize = 32;

/// `n` pixels in near-equal tiles of at most 12 (a row of 10 is one tile
/// of 10, not 8 + 2; 20 is 10 + 10).
///
/// # Safety
/// As [`crate::ops::kernels::TileFn`]; the CPU has AVX-512F.
pub(crate) unsafe fn run_pixels(t: &Tile, n: usize) {
    let count = n.div_ceil(12);
    let mut first = 0;
    for i in 0..count {
        let p = n / count + usize::from(i < n % count);
        macro_rules! one {
            ($($k:literal),+) => {
                match p {
                    // SAFETY: the caller's tile covers these pixels.
                    $($k => unsafe { tile_avx512::<$k>(t, first) },)+
                    _ => unreachable!("tiles hold 1 to 12 pixels"),
                }
            };
        }
        one!(1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12);
        first += p;
    }
}

/// The AVX-512 micro-kernel: `P` pixels × 32 channels in `2·P` registers.
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const P: usize>(t: &Tile, first: usize) {
    let (inp, out, res) = at_pixel(t, first);
    // SAFETY: the caller guarantees the tile's pointers cover every tap and
    // pixel read and every channel written (masked to `nch`).
    unsafe {
        let lanes = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as __mmask16 };
        let (m0, m1) = (lanes(t.nch), lanes(t.nch.saturating_sub(16)));
        let b0 = _mm512_loadu_ps(t.bias);
        let b1 = _mm512_loadu_ps(t.bias.add(16));
        let mut a0 = [b0; P];
        let mut a1 = [b1; P];
        for ky in 0..t.nky {
            for kx in 0..t.nkx {
                let ip = inp.add(ky * t.row + kx * t.tapx);
                let wp = t.wgt.add(ky * t.wky + kx * t.wkx);
                for ci in 0..t.cin {
                    // The weights stream from L2 or memory: fetch them
                    // 4 KB ahead (a hint; it never faults).
                    let ahead = wp.wrapping_add((ci + PREFETCH) * BLOCK).cast::<i8>();
                    _mm_prefetch::<_MM_HINT_T0>(ahead);
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
                    if t.far > 0 {
                        let far = wp.wrapping_add((ci + t.far) * BLOCK).cast::<i8>();
                        _mm_prefetch::<_MM_HINT_T1>(far);
                        _mm_prefetch::<_MM_HINT_T1>(far.wrapping_add(64));
                    }
                    let w0 = _mm512_loadu_ps(wp.add(ci * BLOCK));
                    let w1 = _mm512_loadu_ps(wp.add(ci * BLOCK + 16));
                    for p in 0..P {
                        let x = _mm512_set1_ps(*ip.add(p * t.px + ci));
                        a0[p] = _mm512_fmadd_ps(x, w0, a0[p]);
                        a1[p] = _mm512_fmadd_ps(x, w1, a1[p]);
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for p in 0..P {
            let (mut v0, mut v1) = (a0[p], a1[p]);
            if !res.is_null() {
                let r = res.add(p * t.ostride);
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, r));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, r.add(16)));
            }
            if t.relu {
                v0 = _mm512_max_ps(v0, zero);
                v1 = _mm512_max_ps(v1, zero);
            }
            let o = out.add(p * t.ostride);
            _mm512_mask_storeu_ps(o, m0, v0);
            _mm512_mask_storeu_ps(o.add(16), m1, v1);
        }
    }
}

/// [`winograd::input_body`] in AVX-512 intrinsics: per tile and 16 channels, the 16
/// input vectors (zero outside the image) loaded, transformed in registers
/// and stored, masked to the channels left in a last block.
///
/// # Safety
/// The CPU must have AVX-512F.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn wino_input(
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
        for c0 in (0..cin).step_by(LANES) {
            let mask = ((1u32 << LANES.min(cin - c0)) - 1) as __mmask16;
            // Input value (r, c) of the tile: zero outside the image. (Macros,
            // not closures: a closure is not compiled for AVX-512 and would
            // be called out of line with its vectors in memory.)
            macro_rules! load {
                ($r:expr, $c:expr) => {
                    match (rows[$r], cols[$c]) {
                        // SAFETY: pixel (iy, ix) is inside the image, whose
                        // `h·w·cin` values `input` holds (asserted); lanes
                        // past `cin - c0` are masked off.
                        (Some(iy), Some(ix)) => unsafe {
                            _mm512_maskz_loadu_ps(
                                mask,
                                input.as_ptr().add((iy * w + ix) * cin + c0),
                            )
                        },
                        _ => _mm512_setzero_ps(),
                    }
                };
            }
            // Bᵀ on the columns, then B on the rows: out(a, b) from the
            // column values t[0..4][a].
            macro_rules! column {
                ($c:expr) => {{
                    let (d0, d1, d2, d3) = (load!(0, $c), load!(1, $c), load!(2, $c), load!(3, $c));
                    [
                        _mm512_sub_ps(d0, d2),
                        _mm512_add_ps(d1, d2),
                        _mm512_sub_ps(d2, d1),
                        _mm512_sub_ps(d1, d3),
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
                        _mm512_sub_ps(t[0][$a], t[2][$a]),
                        _mm512_add_ps(t[1][$a], t[2][$a]),
                        _mm512_sub_ps(t[2][$a], t[1][$a]),
                        _mm512_sub_ps(t[1][$a], t[3][$a]),
                    ];
                    for (b, o) in out.into_iter().enumerate() {
                        // SAFETY: as above.
                        unsafe { _mm512_mask_storeu_ps(dst.add(($a * 4 + b) * slab), mask, o) };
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

/// [`winograd::output_store_body`] in one pass of AVX-512 intrinsics: per
/// tile and half block, the 16 GEMM outputs loaded, `Aᵀ M A + bias` in
/// registers, and the valid pixels stored with the residual and ReLU,
/// masked to the block's channels.
///
/// # Safety
/// As [`crate::ops::kernels::WinoOutputFn`]; the CPU must have AVX-512F,
/// and `m` must hold
/// `16 × nt × 32` values.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn wino_output(
    g: &Geometry,
    m: &[f32],
    nt: usize,
    bias: &[f32],
    residual: Option<&[f32]>,
    out: *mut f32,
    t0: usize,
    blk: usize,
    _y: &mut [f32],
) {
    assert!(m.len() >= XI * nt * BLOCK && bias.len() >= BLOCK);
    if let Some(r) = residual {
        assert!(r.len() >= g.h * g.w * g.cout);
    }
    let c0 = blk * BLOCK;
    let nch = BLOCK.min(g.cout - c0);
    let zero = _mm512_setzero_ps();
    for half in 0..2 {
        let lanes = nch.saturating_sub(half * 16).min(16);
        if lanes == 0 {
            continue;
        }
        let mask = ((1u32 << lanes) - 1) as __mmask16;
        let h0 = half * 16;
        // SAFETY: `bias` holds a block (asserted).
        let b = unsafe { _mm512_loadu_ps(bias.as_ptr().add(h0)) };
        for i in 0..nt {
            // SAFETY: position xi of tile i, this half, inside `m`
            // (asserted).
            macro_rules! mv {
                ($xi:expr) => {
                    unsafe { _mm512_loadu_ps(m.as_ptr().add(($xi * nt + i) * BLOCK + h0)) }
                };
            }
            // Aᵀ on the columns: s(b) and s(4 + b) from column b.
            macro_rules! column {
                ($b:expr) => {{
                    let (m0, m1, m2, m3) = (mv!($b), mv!(4 + $b), mv!(8 + $b), mv!(12 + $b));
                    (
                        _mm512_add_ps(_mm512_add_ps(m0, m1), m2),
                        _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3),
                    )
                }};
            }
            let cols = [column!(0), column!(1), column!(2), column!(3)];
            let (ty, tx) = ((t0 + i) / g.tw, (t0 + i) % g.tw);
            for r in 0..2 {
                let py = ty * 2 + r;
                if py >= g.h {
                    continue;
                }
                let (s0, s1, s2, s3) = if r == 0 {
                    (cols[0].0, cols[1].0, cols[2].0, cols[3].0)
                } else {
                    (cols[0].1, cols[1].1, cols[2].1, cols[3].1)
                };
                let pair = [
                    _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(s0, s1), s2), b),
                    _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(s1, s2), s3), b),
                ];
                for (c, mut v) in pair.into_iter().enumerate() {
                    let px = tx * 2 + c;
                    if px >= g.w {
                        continue;
                    }
                    let off = (py * g.w + px) * g.cout + c0 + h0;
                    if let Some(res) = residual {
                        // SAFETY: pixel (py, px) is inside the image
                        // (asserted size), channels masked to `cout`.
                        v = _mm512_add_ps(v, unsafe {
                            _mm512_maskz_loadu_ps(mask, res.as_ptr().add(off))
                        });
                    }
                    if g.relu {
                        v = _mm512_max_ps(v, zero);
                    }
                    // SAFETY: the caller's contract: this task alone writes
                    // these values, inside the `h×w×cout` output.
                    unsafe { _mm512_mask_storeu_ps(out.add(off), mask, v) };
                }
            }
        }
    }
}

/// [`mamba_fast::conv1d_body`] in AVX-512 intrinsics: 16 channels per step (masked at
/// the end) and the vector silu of [`super::vmath`].
///
/// # Safety
/// The CPU must have AVX-512F; `x` must hold rows `..t0 + rows` of
/// `bias.len()` values `x_stride` apart, and `wt` `K` rows of them.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn conv1d(
    x: &[f32],
    x_stride: usize,
    t0: usize,
    wt: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let channels = bias.len();
    let k = wt.len() / channels;
    assert!(out.len().is_multiple_of(channels) && wt.len() == k * channels);
    let rows = out.len() / channels;
    assert!(rows == 0 || x.len() >= (t0 + rows - 1) * x_stride + channels);
    // SAFETY: the asserts bound every row of `x` (t ≤ t0 + rows - 1), `wt`
    // and `out` read or written; masked lanes are not touched.
    unsafe {
        for i in 0..rows {
            let t = t0 + i;
            for c0 in (0..channels).step_by(16) {
                let m = ((1u32 << (channels - c0).min(16)) - 1) as __mmask16;
                let mut v = _mm512_maskz_loadu_ps(m, bias.as_ptr().add(c0));
                for j in 0..k {
                    let Some(src_t) = (t + j + 1).checked_sub(k) else {
                        continue;
                    };
                    v = _mm512_fmadd_ps(
                        _mm512_maskz_loadu_ps(m, wt.as_ptr().add(j * channels + c0)),
                        _mm512_maskz_loadu_ps(m, x.as_ptr().add(src_t * x_stride + c0)),
                        v,
                    );
                }
                _mm512_mask_storeu_ps(out.as_mut_ptr().add(i * channels + c0), m, silu512(v));
            }
        }
    }
}

/// [`selective_scan_fast::prepare_body`] in AVX-512 intrinsics: masked loads of the block's
/// columns (no per-row copies), `dt_proj` as 16-lane FMAs and a vector
/// softplus, [`PREPARE_ROWS`] tokens at a time (one token's `R` FMAs and
/// softplus are a chain of dependent operations; several tokens' chains
/// interleave).
///
/// # Safety
/// The CPU must have AVX-512F, `x` must have passed `check`, and `dt`
/// and `u` must hold `len × 16` values.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn scan_prepare(x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]) {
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

/// Tokens whose Δ [`scan_prepare`] computes together.
const PREPARE_ROWS: usize = 8;

/// [`selective_scan_fast::finish_body`] in AVX-512 intrinsics: `y = (acc + D·u) [· silu(g)]` with a
/// vector silu and masked stores of the block's valid columns.
///
/// # Safety
/// As [`crate::ops::kernels::ScanFinishFn`], and the CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn scan_finish(x: &ScanFast<'_>, c0: usize, acc: &[f32], u: &[f32], y: *mut f32) {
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
            _mm512_mask_storeu_ps(y.add(t * ch + c0), mask, v);
        }
    }
}

/// The first `n` (at most 16) lanes.
fn lane_mask(n: usize) -> u16 {
    ((1u32 << n.min(LANES)) - 1) as u16
}

/// [`selective_scan_fast::chunk_body`] in AVX-512 intrinsics, the 16 states in 16 registers.
#[target_feature(enable = "avx512f")]
pub(crate) fn scan_chunk(
    dt: &[f32],
    u: &[f32],
    a2: &[f32; CHUNK * LANES],
    bc: &[f32],
    acc: &mut [f32],
) {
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
