//! The generic table: plain Rust kernels over fixed-size lanes, which the
//! compiler vectorises for the build's baseline (SSE2 on x86-64, NEON on
//! aarch64). Every plug starts from it.

use super::{KernelNames, Kernels};
use crate::ops::conv2d_fast::{BLOCK, Tile, at_pixel};
use crate::ops::isa::Isa;
use crate::ops::{
    image_norm_fast, layer_norm_fast, mamba_fast, maxpool_fast, selective_scan_fast, winograd,
};

/// The portable table.
pub(crate) fn table() -> Kernels {
    Kernels {
        isa: Isa::Portable,
        names: KernelNames {
            tile: "lanes 2x32",
            winograd: "lanes",
            scan: "lanes",
            elementwise: "lanes",
        },
        tile: run_pixels,
        tile_pixels: 2,
        amx: false,
        wino_input: winograd::input_body,
        wino_output: winograd::output_store_body,
        scan_prepare: selective_scan_fast::prepare_body,
        scan_chunk: selective_scan_fast::chunk_body,
        scan_finish: selective_scan_fast::finish_body,
        conv1d: mamba_fast::conv1d_body,
        layer_norm: layer_norm_fast::rows_body,
        maxpool_row: maxpool_fast::pool_row_body,
        image_norm: image_norm_fast::piece_body,
    }
}

/// `n` pixels in tiles of 2, then 1.
///
/// # Safety
/// As [`super::TileFn`].
unsafe fn run_pixels(t: &Tile, n: usize) {
    let mut first = 0;
    while n - first >= 2 {
        // SAFETY: the caller's tile covers these pixels.
        unsafe { tile_lanes::<2>(t, first) };
        first += 2;
    }
    if first < n {
        // SAFETY: as above.
        unsafe { tile_lanes::<1>(t, first) };
    }
}

/// The micro-kernel in plain Rust over `[f32; 32]` lanes: `P` pixels × 32
/// channels.
///
/// # Safety
/// The tile's pointers must cover every tap and pixel read and every
/// channel written; only `nch` channels are read from the residual and
/// written.
#[inline(always)]
pub(crate) unsafe fn tile_lanes<const P: usize>(t: &Tile, first: usize) {
    let (inp, out, res) = at_pixel(t, first);
    // SAFETY: the caller's contract.
    unsafe {
        let bias = &*(t.bias as *const [f32; BLOCK]);
        let mut acc = [*bias; P];
        for ky in 0..t.nky {
            for kx in 0..t.nkx {
                let ip = inp.add(ky * t.row + kx * t.tapx);
                let wp = t.wgt.add(ky * t.wky + kx * t.wkx);
                for ci in 0..t.cin {
                    let w = *(wp.add(ci * BLOCK) as *const [f32; BLOCK]);
                    let mut xs = [0.0f32; P];
                    for (p, x) in xs.iter_mut().enumerate() {
                        *x = *ip.add(p * t.px + ci);
                    }
                    for (a, x) in acc.iter_mut().zip(xs) {
                        for (a, w) in a.iter_mut().zip(w) {
                            *a += x * w;
                        }
                    }
                }
            }
        }
        for (p, a) in acc.iter_mut().enumerate() {
            let o = out.add(p * t.ostride);
            if !res.is_null() {
                let r = res.add(p * t.ostride);
                for (j, a) in a.iter_mut().enumerate().take(t.nch) {
                    *a += *r.add(j);
                }
            }
            for (j, a) in a.iter().enumerate().take(t.nch) {
                *o.add(j) = if t.relu { a.max(0.0) } else { *a };
            }
        }
    }
}
