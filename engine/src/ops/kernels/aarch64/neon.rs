//! NEON kernels (32 128-bit v-registers): the conv/GEMM micro-kernel and
//! the scan's state chunk (its exp2 included) in `std::arch::aarch64`
//! intrinsics; the Winograd transforms and the element-wise ops are the
//! generic bodies, which the compiler vectorises with NEON (the aarch64
//! baseline).

use std::arch::aarch64::*;

use crate::ops::conv2d_fast::{BLOCK, Tile, at_pixel};
use crate::ops::isa::Isa;
use crate::ops::kernels::{KernelNames, Kernels};
use crate::ops::selective_scan_fast::{CHUNK, LANES, POLY};

/// The generic table with NEON's entries.
pub(crate) fn plug(mut k: Kernels) -> Kernels {
    k.isa = Isa::Neon;
    k.names = KernelNames {
        tile: "neon 6x16",
        winograd: "lanes@neon",
        scan: "neon exp2 + lanes@neon",
        elementwise: "lanes@neon",
    };
    k.tile = run_pixels;
    k.tile_pixels = 6;
    k.scan_chunk = scan_chunk;
    k
}

/// `n` pixels in tiles of 6, then one tile of the rest.
///
/// # Safety
/// As [`crate::ops::kernels::TileFn`].
unsafe fn run_pixels(t: &Tile, n: usize) {
    let mut first = 0;
    while n - first >= 6 {
        // SAFETY: the caller's tile covers these pixels.
        unsafe { tile_neon::<6>(t, first) };
        first += 6;
    }
    // SAFETY: as above.
    unsafe {
        match n - first {
            5 => tile_neon::<5>(t, first),
            4 => tile_neon::<4>(t, first),
            3 => tile_neon::<3>(t, first),
            2 => tile_neon::<2>(t, first),
            1 => tile_neon::<1>(t, first),
            _ => {}
        }
    }
}

/// `P` pixels × 32 channels, as two halves of 16: per half `4·P` (≤ 24)
/// accumulators, 4 weight registers and the broadcast input.
///
/// # Safety
/// As [`crate::ops::kernels::TileFn`] for pixels `first..first + P`.
#[inline(always)]
unsafe fn tile_neon<const P: usize>(t: &Tile, first: usize) {
    let (inp, out, res) = at_pixel(t, first);
    for half in 0..2 {
        let h0 = half * 16;
        if h0 >= t.nch {
            break;
        }
        // SAFETY: the caller guarantees the tile's pointers cover every tap
        // and pixel read and the block's 32 weights and bias values; stores
        // of a partial block go through a stack copy.
        unsafe {
            let mut acc = [[vdupq_n_f32(0.0); 4]; P];
            for a in acc.iter_mut() {
                for (q, v) in a.iter_mut().enumerate() {
                    *v = vld1q_f32(t.bias.add(h0 + 4 * q));
                }
            }
            for ky in 0..t.nky {
                for kx in 0..t.nkx {
                    let ip = inp.add(ky * t.row + kx * t.tapx);
                    let wp = t.wgt.add(ky * t.wky + kx * t.wkx + h0);
                    for ci in 0..t.cin {
                        let w = wp.add(ci * BLOCK);
                        let wv = [
                            vld1q_f32(w),
                            vld1q_f32(w.add(4)),
                            vld1q_f32(w.add(8)),
                            vld1q_f32(w.add(12)),
                        ];
                        for (p, a) in acc.iter_mut().enumerate() {
                            let x = vld1q_dup_f32(ip.add(p * t.px + ci));
                            for q in 0..4 {
                                a[q] = vfmaq_f32(a[q], x, wv[q]);
                            }
                        }
                    }
                }
            }
            let nch = (t.nch - h0).min(16);
            let zero = vdupq_n_f32(0.0);
            for (p, a) in acc.iter().enumerate() {
                let o = out.add(p * t.ostride + h0);
                let r = if res.is_null() {
                    res
                } else {
                    res.add(p * t.ostride + h0)
                };
                if nch == 16 {
                    for (q, a) in a.iter().enumerate() {
                        let mut v = *a;
                        if !r.is_null() {
                            v = vaddq_f32(v, vld1q_f32(r.add(4 * q)));
                        }
                        if t.relu {
                            v = vmaxq_f32(v, zero);
                        }
                        vst1q_f32(o.add(4 * q), v);
                    }
                } else {
                    let mut v = [0.0f32; 16];
                    for (q, a) in a.iter().enumerate() {
                        vst1q_f32(v.as_mut_ptr().add(4 * q), *a);
                    }
                    for (j, v) in v.iter_mut().enumerate().take(nch) {
                        if !r.is_null() {
                            *v += *r.add(j);
                        }
                        *o.add(j) = if t.relu { v.max(0.0) } else { *v };
                    }
                }
            }
        }
    }
}

/// `2^x` per lane, as [`crate::ops::selective_scan_fast::exp2_approx`]:
/// `x` clamped to [-126, 126], `x = k + f` with `k` the nearest integer,
/// `2^f` by the degree-5 polynomial, `2^k` built in the exponent bits.
#[inline(always)]
fn exp2_neon(x: float32x4_t, c: &[float32x4_t; 6]) -> float32x4_t {
    // SAFETY: NEON is part of every aarch64 target.
    unsafe {
        let x = vminq_f32(vmaxq_f32(x, vdupq_n_f32(-126.0)), vdupq_n_f32(126.0));
        let k = vrndnq_f32(x);
        let f = vsubq_f32(x, k);
        let mut p = c[5];
        p = vfmaq_f32(c[4], p, f);
        p = vfmaq_f32(c[3], p, f);
        p = vfmaq_f32(c[2], p, f);
        p = vfmaq_f32(c[1], p, f);
        p = vfmaq_f32(c[0], p, f);
        let bits = vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(k), vdupq_n_s32(127)));
        vmulq_f32(p, vreinterpretq_f32_s32(bits))
    }
}

/// [`crate::ops::selective_scan_fast::chunk_body`] in NEON: the 16 lanes
/// as four vectors, the 16 states' recurrences per token.
///
/// # Safety
/// None beyond the entry's: the slices are bounds-checked (asserted).
unsafe fn scan_chunk(
    dt: &[f32],
    u: &[f32],
    a2: &[f32; CHUNK * LANES],
    bc: &[f32],
    acc: &mut [f32],
) {
    let len = acc.len() / LANES;
    assert!(dt.len() >= len * LANES && u.len() >= len * LANES && bc.len() >= len * 2 * CHUNK);
    // SAFETY: every load and store below is inside the slices (asserted;
    // `a2` is one chunk by type).
    unsafe {
        let c: [float32x4_t; 6] = POLY.map(|v| vdupq_n_f32(v));
        let mut s = [[vdupq_n_f32(0.0); 4]; CHUNK];
        for t in 0..len {
            let dtp = dt.as_ptr().add(t * LANES);
            let up = u.as_ptr().add(t * LANES);
            let dtv = [0, 4, 8, 12].map(|q| vld1q_f32(dtp.add(q)));
            let dtu: [float32x4_t; 4] =
                std::array::from_fn(|q| vmulq_f32(dtv[q], vld1q_f32(up.add(4 * q))));
            let bct = bc.as_ptr().add(t * 2 * CHUNK);
            let ap = acc.as_mut_ptr().add(t * LANES);
            let mut y = [0, 4, 8, 12].map(|q| vld1q_f32(ap.add(q)));
            for (j, s) in s.iter_mut().enumerate() {
                let bj = vdupq_n_f32(*bct.add(j));
                let cj = vdupq_n_f32(*bct.add(CHUNK + j));
                for q in 0..4 {
                    let e = exp2_neon(
                        vmulq_f32(dtv[q], vld1q_f32(a2.as_ptr().add(j * LANES + 4 * q))),
                        &c,
                    );
                    s[q] = vfmaq_f32(vmulq_f32(dtu[q], bj), e, s[q]);
                    y[q] = vfmaq_f32(y[q], s[q], cj);
                }
            }
            for (q, y) in y.iter().enumerate() {
                vst1q_f32(ap.add(4 * q), *y);
            }
        }
    }
}
