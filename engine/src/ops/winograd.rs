//! Winograd F(2×2, 3×3) for the stride-1, pad-1 3×3 convolutions of the
//! backbone (layers 1–4): the fast twin of [`super::conv2d`] for those
//! shapes, 4 multiply-adds per output value instead of 9.
//!
//! `Y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A` per 2×2 output tile `Y`, 4×4 input tile
//! `d` and 3×3 kernel `g`:
//!
//! - the weights are transformed (`U = G g Gᵀ`, in f64) and packed once at
//!   load as `[16][Cout/32][Cin][32]`;
//! - a task takes a block of tiles and a group of output-channel blocks: it
//!   transforms the block's input tiles (`V = Bᵀ d B`, zeros outside the
//!   image, so there is no padded copy) into `[16][tiles][Cin]`, runs the 16
//!   GEMMs `M_ξ = V_ξ · U_ξ` per channel block on the register-blocked
//!   micro-kernel of the kernel table ([`super::kernels`]), and stores
//!   `Aᵀ M A` with bias, residual and ReLU fused (both transforms are
//!   entries of the table too).
//!
//! Layer 4 (512 channels, 8×10 maps) streams its weights from memory, and
//! F(2,3) adds 16/9 to that traffic, yet it still wins there (see
//! [`MAX_CHANNELS`]). F(4,3) is not used: its transforms lose too many bits
//! for the 1e-5 contract.

use std::cell::RefCell;

use autograsp_loaders::ConvBn;
use rayon::prelude::*;

use super::conv2d::check_conv_shapes;
use super::conv2d_fast::{BLOCK, PackedConv, Tile, conv2d_fast};
use super::isa::Isa;
use super::kernels::{Kernels, kernels};
use crate::error::EngineError;

/// Convolutions with more output channels than this stay direct: the
/// transformed weights are 16/9 of the direct ones, and from layer 4's
/// 512 × 512 (16.8 MB a convolution, 20 tiles) on, the GEMM step streams
/// them from memory. At 512 Winograd is still ahead: 1.65 against 1.82 ms
/// a layer-4 convolution in the decoder (same run).
pub const MAX_CHANNELS: usize = 512;

/// Positions of the 4×4 transformed tile.
pub(crate) const XI: usize = 16;

/// Tiles per GEMM and output-transform pass (their 16 GEMM outputs stay in
/// L1/L2): two 12-pixel micro-kernel tiles.
const SUB: usize = 24;

/// Input channels transformed together as SIMD lanes.
pub(crate) const LANES: usize = 16;

/// A task's transformed input stays under this many bytes (L2-resident
/// on this machine's 2 MiB L2 beside one group's weights).
const V_BYTES: usize = 1 << 20;

/// Transformed weights up to this size are not split into groups: each
/// task transforms its own tiles (into its thread's L2) and reads every
/// block's weights, which stay in L3 for the tasks after the first. A
/// shared transformed input, written by one core and read by the other,
/// cost more: in the paper decoder layer 2 (1 MiB of weights) took
/// 0.93–1.03 ms a convolution against 1.33–1.41 ms in 2 groups, layer 3
/// (4 MiB) 1.13–1.31 against 1.32–1.36 ms in 8 (3 rounds, same run).
const OWN_INPUT_WEIGHTS: usize = 4 << 20;

/// Above [`OWN_INPUT_WEIGHTS`], a group's share of the transformed weights
/// stays under this many bytes (layer 4's 16 MiB in 16 groups, each
/// streamed once beside a transformed input that all groups share:
/// 1.58–1.76 ms a convolution, against 1.83–1.95 ms in 4 groups).
const U_BYTES: usize = 512 << 10;

/// Below this many multiply-adds (of the direct convolution) a call runs on
/// the calling thread.
const PARALLEL_MACS: usize = 1 << 19;

/// The zero bias the GEMM step starts from (the real bias is added after
/// the output transform).
static ZEROS: [f32; BLOCK] = [0.0; BLOCK];

/// A 3×3, stride-1, pad-1 convolution transformed for Winograd F(2,3).
#[derive(Debug, Clone)]
pub struct WinogradConv {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// `U = G g Gᵀ` as `[16][ceil(Cout/32)][Cin][32]`, channels past `cout` zero.
    weight: Vec<f32>,
    /// Bias padded with zeros to a whole number of blocks.
    bias: Vec<f32>,
}

impl WinogradConv {
    /// Transform a loaded conv+BN, or `None` when it is not a 3×3,
    /// stride-1, pad-1 convolution with at most [`MAX_CHANNELS`] outputs.
    pub fn from_conv_bn(conv: &ConvBn) -> Option<Self> {
        Self::from_oihw(
            &conv.folded_weight,
            conv.cout,
            conv.cin,
            conv.kernel,
            conv.stride,
            conv.pad,
            &conv.bias,
        )
    }

    /// Transform a PyTorch-layout `[Cout, Cin, 3, 3]` weight and its bias,
    /// or `None` when the convolution is not eligible (see
    /// [`WinogradConv::from_conv_bn`]) or the slices are too short.
    pub fn from_oihw(
        weight: &[f32],
        cout: usize,
        cin: usize,
        kernel: usize,
        stride: usize,
        pad: usize,
        bias: &[f32],
    ) -> Option<Self> {
        let eligible = kernel == 3 && stride == 1 && pad == 1 && cout <= MAX_CHANNELS;
        if !eligible || cout == 0 || cin == 0 || weight.len() < cout * cin * 9 || bias.len() < cout
        {
            return None;
        }
        let blocks = cout.div_ceil(BLOCK);
        let mut packed = vec![0.0; blocks * XI * cin * BLOCK];
        for co in 0..cout {
            let (blk, lane) = (co / BLOCK, co % BLOCK);
            for ci in 0..cin {
                let g = &weight[(co * cin + ci) * 9..][..9];
                let u = transform_kernel(g);
                for (xi, u) in u.iter().enumerate() {
                    packed[((blk * XI + xi) * cin + ci) * BLOCK + lane] = *u as f32;
                }
            }
        }
        let mut padded_bias = vec![0.0; blocks * BLOCK];
        padded_bias[..cout].copy_from_slice(&bias[..cout]);
        Some(Self {
            cin,
            cout,
            weight: packed,
            bias: padded_bias,
        })
    }

    fn blocks(&self) -> usize {
        self.cout.div_ceil(BLOCK)
    }
}

/// `G g Gᵀ` in f64 for one `[3][3]` kernel, `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`.
fn transform_kernel(g: &[f32]) -> [f64; XI] {
    let rows = |a: [f64; 3]| {
        [
            a[0],
            (a[0] + a[1] + a[2]) / 2.0,
            (a[0] - a[1] + a[2]) / 2.0,
            a[2],
        ]
    };
    let g = |r: usize, c: usize| g[r * 3 + c] as f64;
    // Columns first (G g is 4×3), then rows ((G g) Gᵀ is 4×4).
    let cols = [0, 1, 2].map(|c| rows([g(0, c), g(1, c), g(2, c)]));
    let mut u = [0.0; XI];
    for (a, u) in u.chunks_exact_mut(4).enumerate() {
        u.copy_from_slice(&rows([cols[0][a], cols[1][a], cols[2][a]]));
    }
    u
}

thread_local! {
    /// Per-thread transformed input, GEMM output and output tiles.
    static SCRATCH: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// [`super::conv2d::conv2d`] for an eligible convolution on the `isa` path,
/// HWC: `out = [relu](conv(input) + bias [+ residual])`. Returns `(h, w)`
/// (the output has the input's size), or [`EngineError::Shape`] when
/// `input`, `residual` or `out` does not hold the sizes the call needs.
/// `scratch` (kept between calls) holds the transformed input when the
/// output channels are split into several groups (each task then reads
/// the input transformed once, instead of transforming it again).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_winograd(
    isa: Isa,
    input: &[f32],
    h: usize,
    w: usize,
    conv: &WinogradConv,
    residual: Option<&[f32]>,
    relu: bool,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    let dims = check_conv_shapes(
        input.len(),
        (h, w),
        (conv.cin, conv.cout),
        (3, 1, 1),
        residual.map(<[f32]>::len),
        out.len(),
    )?;
    let k = kernels(isa);
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let tiles = th * tw;
    let blocks = conv.blocks();
    let threads = rayon::current_num_threads();
    let (tb, groups) = plan(tiles, conv.cin, blocks, threads);
    let per_group = blocks.div_ceil(groups);
    let tile_blocks = tiles.div_ceil(tb);
    let geom = Geometry {
        h,
        w,
        tw,
        cin: conv.cin,
        cout: conv.cout,
        relu,
    };
    let parallel = h * w * conv.cout * 9 * conv.cin >= PARALLEL_MACS && threads > 1;
    // With several groups, the input is transformed once for all of them,
    // as `[tile block][16][tb][cin]` (a block's part as a task's own).
    let shared = groups > 1;
    if shared {
        let per_block = XI * tb * conv.cin;
        if scratch.len() < tile_blocks * per_block {
            scratch.resize(tile_blocks * per_block, 0.0);
        }
        let transform = |(tblk, v): (usize, &mut [f32])| {
            let t0 = tblk * tb;
            let nt = tb.min(tiles - t0);
            // SAFETY: the table's ISA runs here; the shape check sized `input`.
            unsafe { (k.wino_input)(input, h, w, conv.cin, tw, t0, nt, v) };
        };
        let v = &mut scratch[..tile_blocks * per_block];
        if parallel {
            v.par_chunks_mut(per_block).enumerate().for_each(transform);
        } else {
            v.chunks_mut(per_block).enumerate().for_each(transform);
        }
    }
    let transformed: Option<&[f32]> = shared.then_some(&scratch[..]);
    let out_ptr = Shared(out.as_mut_ptr());
    let task = |task: usize| {
        // Group-major: a thread's consecutive tasks share their weights.
        let (group, tblk) = (task / tile_blocks, task % tile_blocks);
        let t0 = tblk * tb;
        let nt = tb.min(tiles - t0);
        let b0 = group * per_group;
        let b1 = (b0 + per_group).min(blocks);
        let v = transformed.map(|v| &v[tblk * XI * tb * conv.cin..][..XI * nt * conv.cin]);
        // SAFETY: tasks cover disjoint tiles × channel blocks, so each
        // writes its own output values; the shape check bounds them all.
        unsafe { run_task(k, conv, &geom, input, v, residual, out_ptr, t0, nt, b0..b1) };
    };
    let tasks = tile_blocks * groups;
    if parallel {
        (0..tasks).into_par_iter().for_each(task);
    } else {
        (0..tasks).for_each(task);
    }
    Ok(dims)
}

/// `direct` through Winograd when `winograd` (its transformed twin) is
/// given, else [`conv2d_fast`] (which uses `padded`).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_auto(
    isa: Isa,
    input: &[f32],
    h: usize,
    w: usize,
    direct: &PackedConv,
    winograd: Option<&WinogradConv>,
    residual: Option<&[f32]>,
    relu: bool,
    padded: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    match winograd {
        Some(wg) => conv2d_winograd(isa, input, h, w, wg, residual, relu, padded, out),
        None => conv2d_fast(isa, input, h, w, direct, residual, relu, padded, out),
    }
}

/// Tiles per task and channel-block groups for `tiles` tiles of `cin`
/// channels and `blocks` output blocks on `threads` threads: one group
/// when all the weights fit [`OWN_INPUT_WEIGHTS`], else groups whose
/// weights stay under [`U_BYTES`]; a task's transformed input under
/// [`V_BYTES`], and about four tasks per thread.
fn plan(tiles: usize, cin: usize, blocks: usize, threads: usize) -> (usize, usize) {
    let u_block = XI * cin * BLOCK * 4;
    let per_group = if blocks * u_block <= OWN_INPUT_WEIGHTS {
        blocks
    } else {
        (U_BYTES / u_block).clamp(1, blocks)
    };
    let groups = blocks.div_ceil(per_group);
    let by_cache = (V_BYTES / (XI * cin * 4)).max(1);
    let by_tasks = (tiles * groups).div_ceil(4 * threads).max(1);
    let tb = by_cache.min(by_tasks);
    // Near-equal blocks.
    let n = tiles.div_ceil(tb);
    (tiles.div_ceil(n), groups)
}

/// The sizes one call shares with its tasks.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub(crate) h: usize,
    pub(crate) w: usize,
    /// Tiles per row.
    pub(crate) tw: usize,
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    pub(crate) relu: bool,
}

/// A pointer that may cross into rayon tasks (each writes its own values).
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: the tasks that share it write disjoint output values.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}
impl Shared {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Tiles `t0..t0+nt`, output blocks `blocks`; `transformed` is their
/// input already transformed, or `None` to transform it here.
///
/// # Safety
/// `out` must hold `h×w×cout` values that no one else touches in the tiles
/// and channel blocks of this task.
#[allow(clippy::too_many_arguments)]
unsafe fn run_task(
    k: &Kernels,
    conv: &WinogradConv,
    g: &Geometry,
    input: &[f32],
    transformed: Option<&[f32]>,
    residual: Option<&[f32]>,
    out: Shared,
    t0: usize,
    nt: usize,
    blocks: std::ops::Range<usize>,
) {
    SCRATCH.with_borrow_mut(|[own, m, y]| {
        let grow = |b: &mut Vec<f32>, n: usize| {
            if b.len() < n {
                b.resize(n, 0.0);
            }
        };
        grow(m, XI * SUB * BLOCK);
        grow(y, SUB * 4 * BLOCK);
        let v: &[f32] = match transformed {
            Some(v) => v,
            None => {
                grow(own, XI * nt * g.cin);
                // SAFETY: the table's ISA runs here; the caller sized `input`.
                unsafe { (k.wino_input)(input, g.h, g.w, g.cin, g.tw, t0, nt, own) };
                own
            }
        };
        for blk in blocks {
            for s0 in (0..nt).step_by(SUB) {
                let ns = SUB.min(nt - s0);
                for xi in 0..XI {
                    let tile = Tile {
                        inp: v[(xi * nt + s0) * g.cin..].as_ptr(),
                        px: g.cin,
                        row: 0,
                        tapx: 0,
                        cin: g.cin,
                        nky: 1,
                        nkx: 1,
                        wgt: conv.weight[(blk * XI + xi) * g.cin * BLOCK..].as_ptr(),
                        wky: 0,
                        wkx: 0,
                        bias: ZEROS.as_ptr(),
                        out: m[xi * ns * BLOCK..].as_mut_ptr(),
                        res: std::ptr::null(),
                        ostride: BLOCK,
                        nch: BLOCK,
                        relu: false,
                        // The next position's weights (the next block's
                        // first after the last), `cin` rows on.
                        far: g.cin,
                    };
                    // SAFETY: `v` holds `nt` tiles of `cin` values per position
                    // (`ns` from `s0` used), the packed weights `cin × 32` per
                    // (position, block), and `m` `ns × 32` per position.
                    unsafe { (k.tile)(&tile, ns) };
                }
                let bias = &conv.bias[blk * BLOCK..][..BLOCK];
                // SAFETY: forwarded from the caller; `m` holds the 16 GEMM
                // outputs of the `ns` tiles, `y` their transform.
                unsafe { (k.wino_output)(g, m, ns, bias, residual, out.get(), t0 + s0, blk, y) };
            }
        }
    });
}

/// `V = Bᵀ d B` of tiles `t0..t0+nt` into `v` as `[16][nt][cin]`, with
/// `Bᵀ = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]` and zeros outside the
/// image.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn input_body(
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
    for i in 0..nt {
        let (ty, tx) = ((t0 + i) / tw, (t0 + i) % tw);
        let (rows, cols) = (tile_lines(ty, h), tile_lines(tx, w));
        for c0 in (0..cin).step_by(LANES) {
            let n = LANES.min(cin - c0);
            let mut d = [[0.0f32; LANES]; XI];
            for (r, iy) in rows.iter().enumerate() {
                let Some(iy) = *iy else { continue };
                for (c, ix) in cols.iter().enumerate() {
                    let Some(ix) = *ix else { continue };
                    copy_lanes(&mut d[r * 4 + c], &input[(iy * w + ix) * cin + c0..], n);
                }
            }
            let mut t = [[0.0f32; LANES]; XI];
            for c in 0..4 {
                for l in 0..LANES {
                    let (d0, d1, d2, d3) = (d[c][l], d[4 + c][l], d[8 + c][l], d[12 + c][l]);
                    t[c][l] = d0 - d2;
                    t[4 + c][l] = d1 + d2;
                    t[8 + c][l] = d2 - d1;
                    t[12 + c][l] = d1 - d3;
                }
            }
            for a in 0..4 {
                let mut row = [[0.0f32; LANES]; 4];
                for l in 0..LANES {
                    let (d0, d1, d2, d3) = (
                        t[a * 4][l],
                        t[a * 4 + 1][l],
                        t[a * 4 + 2][l],
                        t[a * 4 + 3][l],
                    );
                    row[0][l] = d0 - d2;
                    row[1][l] = d1 + d2;
                    row[2][l] = d2 - d1;
                    row[3][l] = d1 - d3;
                }
                for (b, row) in row.iter().enumerate() {
                    let dst = &mut v[(a * 4 + b) * slab + i * cin + c0..];
                    match dst.first_chunk_mut::<LANES>() {
                        // A whole block: one fixed-size copy (vector moves,
                        // not a memmove call per 16 values).
                        Some(d) if n == LANES => *d = *row,
                        _ => dst[..n].copy_from_slice(&row[..n]),
                    }
                }
            }
        }
    }
}

/// The input rows (or columns) of the four rows (columns) of tile row
/// (column) `base`, `2·base - 1 ..= 2·base + 2`, where inside `0..n`.
#[inline(always)]
pub(crate) fn tile_lines(base: usize, n: usize) -> [Option<usize>; 4] {
    let at = |r: usize| (base * 2 + r).checked_sub(1).filter(|&v| v < n);
    [at(0), at(1), at(2), at(3)]
}

/// The first `n ≤ 16` values of `src` into `dst` (a fixed-size copy when
/// `n` is 16).
#[inline(always)]
fn copy_lanes(dst: &mut [f32; LANES], src: &[f32], n: usize) {
    match src.first_chunk::<LANES>() {
        Some(s) if n == LANES => *dst = *s,
        _ => dst[..n].copy_from_slice(&src[..n]),
    }
}

/// `Aᵀ M A + bias` of `nt` tiles of one channel block, `m` as
/// `[16][nt][32]`, into `y` as `[nt][2×2][32]`, with
/// `Aᵀ = [1 1 1 0; 0 1 -1 -1]`.
#[inline(always)]
fn output_body(m: &[f32], nt: usize, bias: &[f32], y: &mut [f32]) {
    let bias: &[f32; BLOCK] = bias.try_into().expect("one block of bias");
    for i in 0..nt {
        let mv = |xi: usize| -> &[f32; BLOCK] {
            m[(xi * nt + i) * BLOCK..][..BLOCK]
                .try_into()
                .expect("one block")
        };
        let mut s = [[0.0f32; BLOCK]; 8];
        for b in 0..4 {
            let (m0, m1, m2, m3) = (mv(b), mv(4 + b), mv(8 + b), mv(12 + b));
            for l in 0..BLOCK {
                s[b][l] = m0[l] + m1[l] + m2[l];
                s[4 + b][l] = m1[l] - m2[l] - m3[l];
            }
        }
        let yt = &mut y[i * 4 * BLOCK..][..4 * BLOCK];
        for r in 0..2 {
            let s = &s[r * 4..r * 4 + 4];
            let (y0, y1) = yt[r * 2 * BLOCK..][..2 * BLOCK].split_at_mut(BLOCK);
            for l in 0..BLOCK {
                y0[l] = s[0][l] + s[1][l] + s[2][l] + bias[l];
                y1[l] = s[1][l] - s[2][l] - s[3][l] + bias[l];
            }
        }
    }
}

/// [`output_body`] then [`store_body`]: the generic
/// [`crate::ops::kernels::WinoOutputFn`].
///
/// # Safety
/// As [`crate::ops::kernels::WinoOutputFn`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) unsafe fn output_store_body(
    g: &Geometry,
    m: &[f32],
    nt: usize,
    bias: &[f32],
    residual: Option<&[f32]>,
    out: *mut f32,
    t0: usize,
    blk: usize,
    y: &mut [f32],
) {
    output_body(m, nt, bias, y);
    // SAFETY: forwarded from the caller.
    unsafe { store_body(g, y, residual, out, t0, nt, blk) }
}

/// `out = [relu](y [+ residual])` per valid pixel of the tiles.
///
/// # Safety
/// As [`run_task`].
#[inline(always)]
unsafe fn store_body(
    g: &Geometry,
    y: &[f32],
    residual: Option<&[f32]>,
    out: *mut f32,
    t0: usize,
    nt: usize,
    blk: usize,
) {
    let c0 = blk * BLOCK;
    let nch = BLOCK.min(g.cout - c0);
    for i in 0..nt {
        let (ty, tx) = ((t0 + i) / g.tw, (t0 + i) % g.tw);
        for r in 0..2 {
            let py = ty * 2 + r;
            if py >= g.h {
                continue;
            }
            for c in 0..2 {
                let px = tx * 2 + c;
                if px >= g.w {
                    continue;
                }
                let off = (py * g.w + px) * g.cout + c0;
                // SAFETY: the caller's contract: this task alone writes
                // these `nch` values, inside the `h×w×cout` output.
                let dst = unsafe { std::slice::from_raw_parts_mut(out.add(off), nch) };
                let src = &y[(i * 4 + r * 2 + c) * BLOCK..][..nch];
                match residual {
                    Some(res) => {
                        let res = &res[off..off + nch];
                        for ((d, y), r) in dst.iter_mut().zip(src).zip(res) {
                            let v = y + r;
                            *d = if g.relu { v.max(0.0) } else { v };
                        }
                    }
                    None => {
                        for (d, y) in dst.iter_mut().zip(src) {
                            *d = if g.relu { y.max(0.0) } else { *y };
                        }
                    }
                }
            }
        }
    }
}
