//! The fast twin of [`super::conv2d`] and [`super::linear`]: a direct HWC
//! convolution with no im2col and no zero fill. Weights are packed once at
//! load into blocks of [`BLOCK`] output channels, `[Cout/32][ky][kx][Cin][32]`;
//! a register-blocked micro-kernel computes a tile of consecutive output
//! pixels × 32 channels, with bias, residual and ReLU fused into the store.
//! A linear layer is the same kernel as a 1×1 convolution over tokens.
//!
//! A padded convolution reads a copy of its input with a zero border (one
//! copy, not the k²-fold im2col), so every tap of every output pixel is
//! inside the input and every output row runs in full tiles.
//!
//! The micro-kernel, and how a run of pixels is split into its tiles,
//! come from the kernel table of the chosen instruction set
//! ([`super::kernels`]); every table's kernel is tested against the
//! reference op.

use autograsp_loaders::ConvBn;
use autograsp_loaders::plan::window_out_size;
use rayon::prelude::*;

use super::amx::{self, AmxWeights};
use super::conv2d::check_conv_shapes;
use super::isa::Isa;
use super::kernels::{Kernels, kernels};
use crate::error::EngineError;

/// Output channels per packed weight block (two AVX-512 registers).
pub const BLOCK: usize = 32;

/// Weight bytes up to which a direct convolution's tasks are pixel-major
/// ([`execute`]): the stem and layers 2-3's strided and 1×1 convolutions
/// (at most 1.2 MB), not layer 4's 3×3/2 (4.7 MB) or the Mamba
/// projections. In the paper decoder (3 rounds, same run): the stem
/// 1.41-1.49 against 1.55-1.66 ms, layer 2's 3×3/2 0.70-0.72 against
/// 0.82-0.85 ms and its 1×1/2 0.10-0.11 against 0.16-0.18 ms, layer 3's
/// 3×3/2 0.66-0.68 against 0.72-0.74 ms; layer 4's 3×3/2 no faster.
const PIXEL_MAJOR_WEIGHTS: usize = 3 << 19;

/// The fewest output channels a layer needs to run on the AMX kernel.
const AMX_MIN_COUT: usize = 128;

/// Below this many multiply-adds a call runs on the calling thread.
const PARALLEL_MACS: usize = 1 << 19;

/// A convolution (or linear layer) packed for the fast kernels.
#[derive(Debug, Clone)]
pub struct PackedConv {
    /// Input channels (a linear layer's input features).
    pub cin: usize,
    /// Output channels (a linear layer's output features).
    pub cout: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding.
    pub pad: usize,
    /// `[ceil(Cout/32)][ky][kx][Cin][32]`, channels past `cout` zero.
    weight: Vec<f32>,
    /// Bias padded with zeros to a whole number of blocks.
    bias: Vec<f32>,
    /// The weights split for the AMX tile kernel, where this CPU has it
    /// and the channels are whole numbers of 32 (always `None` off
    /// x86-64).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    amx: Option<AmxWeights>,
}

impl PackedConv {
    /// Pack a loaded conv+BN (its folded weight and bias).
    pub fn from_conv_bn(conv: &ConvBn) -> Self {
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

    /// Pack a PyTorch-layout `[Cout, Cin, k, k]` weight and its `[Cout]` bias.
    pub fn from_oihw(
        weight: &[f32],
        cout: usize,
        cin: usize,
        kernel: usize,
        stride: usize,
        pad: usize,
        bias: &[f32],
    ) -> Self {
        let kk = kernel * kernel;
        let blocks = cout.div_ceil(BLOCK);
        let mut packed = vec![0.0; blocks * kk * cin * BLOCK];
        for co in 0..cout {
            let (blk, lane) = (co / BLOCK, co % BLOCK);
            for ci in 0..cin {
                for tap in 0..kk {
                    let dst = ((blk * kk + tap) * cin + ci) * BLOCK + lane;
                    packed[dst] = weight[(co * cin + ci) * kk + tap];
                }
            }
        }
        let mut padded_bias = vec![0.0; blocks * BLOCK];
        padded_bias[..cout].copy_from_slice(&bias[..cout]);
        // Linear layers of 128 outputs or more only. Below (x_proj's 64)
        // there are too few blocks to amortise splitting the input; the
        // backbone's strided convolutions read a fraction of their split
        // input and ran no faster in the model (`cargo bench --bench
        // cpu_ops cold` shows them alike cold).
        let amx = if amx::available() && kernel == 1 && stride == 1 && cout >= AMX_MIN_COUT {
            AmxWeights::from_blocks(&packed, cout, cin, kk)
        } else {
            None
        };
        Self {
            cin,
            cout,
            kernel,
            stride,
            pad,
            weight: packed,
            bias: padded_bias,
            amx,
        }
    }

    /// Pack a row-major `[out, in]` linear layer as a 1×1 convolution.
    pub fn from_linear_rows(
        weight: &[f32],
        out_features: usize,
        in_features: usize,
        bias: Option<&[f32]>,
    ) -> Self {
        let zeros = vec![0.0; out_features];
        Self::from_oihw(
            weight,
            out_features,
            in_features,
            1,
            1,
            0,
            bias.unwrap_or(&zeros),
        )
    }

    /// Pack a loaded linear layer.
    pub fn from_linear(linear: &autograsp_loaders::Linear) -> Self {
        Self::from_linear_rows(
            &linear.weight.data,
            linear.out_features(),
            linear.in_features(),
            linear.bias.as_ref().map(|b| b.data.as_slice()),
        )
    }

    /// Output size along one axis for an input of `n`
    /// ([`window_out_size`]); 0 where the padded input is smaller than the
    /// kernel.
    pub fn out_size(&self, n: usize) -> usize {
        window_out_size(n, self.kernel, self.stride, self.pad).unwrap_or(0)
    }

    /// Multiply-adds of one call on an `h×w` input.
    pub fn macs(&self, h: usize, w: usize) -> usize {
        self.out_size(h) * self.out_size(w) * self.cout * self.kernel * self.kernel * self.cin
    }

    /// Whether the weights are also packed for the AMX tile kernel (which
    /// [`Isa::Amx`] then runs on calls of 16 or more rows).
    pub fn has_amx(&self) -> bool {
        self.amx.is_some()
    }

    fn blocks(&self) -> usize {
        self.cout.div_ceil(BLOCK)
    }
}

/// [`super::conv2d::conv2d`] on the `isa` path, HWC:
/// `out = [relu](conv(input) + bias [+ residual])`. Returns `(oh, ow)`. A padded convolution
/// first copies `input` into `padded` (kept between calls) with a zero
/// border, so every output pixel runs full tiles; only the border is
/// written besides the copy.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_fast(
    isa: Isa,
    input: &[f32],
    h: usize,
    w: usize,
    conv: &PackedConv,
    residual: Option<&[f32]>,
    relu: bool,
    padded: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(usize, usize), EngineError> {
    let (oh, ow) = check_conv_shapes(
        input.len(),
        (h, w),
        (conv.cin, conv.cout),
        (conv.kernel, conv.stride, conv.pad),
        residual.map(<[f32]>::len),
        out.len(),
    )?;
    let k = kernels(isa);
    let (input, w) = if conv.pad > 0 {
        let p = conv.pad;
        pad_into(input, h, w, conv.cin, p, padded);
        (&padded[..], w + 2 * p)
    } else {
        (input, w)
    };
    let plan = Plan {
        rows: oh,
        cols: ow,
        in_px: conv.cin,
        in_row: w * conv.cin,
        out_px: conv.cout,
        out_row: ow * conv.cout,
    };
    let res = residual.map_or(std::ptr::null(), <[f32]>::as_ptr);
    let extent = (h + 2 * conv.pad) * plan.in_row;
    // SAFETY: as below; the split input has the (padded) input's layout.
    if unsafe {
        try_amx(
            k,
            conv,
            &plan,
            &input[..extent],
            res,
            out.as_mut_ptr(),
            relu,
        )
    } {
        return Ok((oh, ow));
    }
    // SAFETY: the shape check bounds every pixel the plan reads from
    // `input` (or its padded copy, larger by the padding on each side) and
    // `residual` and writes into `out`; `out` is borrowed exclusively, so
    // nothing aliases it.
    unsafe { execute(k, conv, &plan, input.as_ptr(), res, out.as_mut_ptr(), relu) };
    Ok((oh, ow))
}

/// Copy `h×w×c` `input` into `dst` as `(h+2p)×(w+2p)×c` with a zero border.
fn pad_into(input: &[f32], h: usize, w: usize, c: usize, p: usize, dst: &mut Vec<f32>) {
    let (ph, pw) = (h + 2 * p, w + 2 * p);
    if dst.len() < ph * pw * c {
        dst.resize(ph * pw * c, 0.0);
    }
    let row = pw * c;
    let dst = &mut dst[..ph * row];
    let (top, rest) = dst.split_at_mut(p * row);
    let (mid, bottom) = rest.split_at_mut(h * row);
    top.fill(0.0);
    bottom.fill(0.0);
    let copy = |(y, r): (usize, &mut [f32])| {
        r[..p * c].fill(0.0);
        r[(p + w) * c..].fill(0.0);
        r[p * c..(p + w) * c].copy_from_slice(&input[y * w * c..(y + 1) * w * c]);
    };
    if h * w * c >= 1 << 16 {
        mid.par_chunks_mut(row).enumerate().for_each(copy);
    } else {
        mid.chunks_mut(row).enumerate().for_each(copy);
    }
}

/// `out[r] = x[r] Wᵀ + b` (or `out[r] += …` when `accumulate`) for `rows`
/// rows of `x`, rows `ldx` values apart in `x` and `ldo` apart in `out`.
#[allow(clippy::too_many_arguments)]
pub fn linear_fast(
    isa: Isa,
    x: &[f32],
    rows: usize,
    ldx: usize,
    w: &PackedConv,
    out: &mut [f32],
    ldo: usize,
    accumulate: bool,
) -> Result<(), EngineError> {
    let need = |operand: &'static str, ld: usize, width: usize, actual: usize| {
        let expected = match rows {
            0 => Some(0),
            r => (r - 1).checked_mul(ld).and_then(|v| v.checked_add(width)),
        };
        match expected {
            Some(e) if ld >= width && actual >= e => Ok(()),
            e => Err(EngineError::shape(
                "linear",
                operand,
                e.unwrap_or(usize::MAX),
                actual,
            )),
        }
    };
    if w.kernel != 1 || w.stride != 1 || w.pad != 0 {
        return Err(EngineError::shape(
            "linear",
            "kernel size (a 1×1 packing)",
            1,
            w.kernel,
        ));
    }
    need("input values", ldx, w.cin, x.len())?;
    need("output values", ldo, w.cout, out.len())?;
    if rows == 0 {
        return Ok(());
    }
    let plan = Plan {
        rows: 1,
        cols: rows,
        in_px: ldx,
        in_row: rows * ldx,
        out_px: ldo,
        out_row: rows * ldo,
    };
    let out_ptr = out.as_mut_ptr();
    let res = if accumulate {
        out_ptr.cast_const()
    } else {
        std::ptr::null()
    };
    let extent = (rows - 1) * ldx + w.cin;
    // SAFETY: the checks above bound every row read from `x` and read from
    // or written to `out`; the residual is `out` itself, and every output
    // value is read before it is written by the same tile, once (the tile
    // kernel stores the pixels two tiles share once).
    unsafe {
        let k = kernels(isa);
        if !try_amx(k, w, &plan, &x[..extent], res, out_ptr, false) {
            execute(k, w, &plan, x.as_ptr(), res, out_ptr, false);
        }
    }
    Ok(())
}

thread_local! {
    /// The calling thread's split input for the tile kernel (kept between
    /// calls, so a step allocates nothing here).
    static SPLIT: std::cell::RefCell<amx::Lines> = std::cell::RefCell::new(amx::Lines::default());
}

/// Run `plan` on the AMX tile kernel when the table `k` has it, `conv`
/// has tile weights and every row holds a whole tile (16 pixels); `input`
/// is every input value the plan reads. Returns whether it ran.
///
/// # Safety
/// As [`execute`], with `input` in place of its input pointer.
unsafe fn try_amx(
    k: &Kernels,
    conv: &PackedConv,
    plan: &Plan,
    input: &[f32],
    res: *const f32,
    out: *mut f32,
    relu: bool,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(weights)) = (k.amx, &conv.amx)
        && plan.cols >= amx::TILE_ROWS
    {
        let run = |split: &mut amx::Lines| {
            let layout = amx::split_into(input, plan.in_px, split);
            // The plan over the split input: its pixels `layout.px` apart.
            let split_plan = Plan {
                in_px: layout.px,
                in_row: plan.in_row / plan.in_px * layout.px,
                ..*plan
            };
            // SAFETY: forwarded from the caller; `split` holds the three
            // parts of `input`, `layout.part` values apart, laid out as
            // `split_plan` reads them.
            unsafe {
                execute_amx(
                    conv,
                    weights,
                    &split_plan,
                    split.as_slice(),
                    layout.part,
                    res,
                    out,
                    relu,
                )
            }
        };
        SPLIT.with(|cell| match cell.try_borrow_mut() {
            Ok(mut split) => run(&mut split),
            // A call nested inside another one's tasks (not one the decoder
            // makes): its own buffer.
            Err(_) => run(&mut amx::Lines::default()),
        });
        return true;
    }
    let _ = (k, conv, plan, input, res, out, relu);
    false
}

/// Every tile of `plan` on the AMX kernel: tasks of (block, row, run of at
/// least 32 pixels or the whole row), block-major so that a thread's
/// consecutive tasks share their weights.
///
/// # Safety
/// As [`execute`]; `split` holds the three bf16 parts of the input, `part`
/// values apart, every row of the plan holds at least 16 pixels, and the
/// CPU has AMX.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn execute_amx(
    conv: &PackedConv,
    weights: &AmxWeights,
    plan: &Plan,
    split: &[u16],
    part: usize,
    res: *const f32,
    out: *mut f32,
    relu: bool,
) {
    let blocks = conv.cout / amx::BLOCK;
    let threads = rayon::current_num_threads();
    // Whole rows, unless that leaves fewer than two tasks a thread: a
    // run's last odd tile is a single one, at half the rate of a pair.
    let mut segs = 1;
    while blocks * plan.rows * segs < 2 * threads && plan.cols / (segs + 1) >= 32 {
        segs += 1;
    }
    let k = conv.kernel;
    let block_values = AmxWeights::block_values(k * k, conv.cin);
    let (inp, res, out) = (Shared(split.as_ptr()), Shared(res), Shared(out));
    let wgt = Shared(weights.as_ptr());
    let task = move |t: usize| {
        let (blk, rest) = (t / (plan.rows * segs), t % (plan.rows * segs));
        let (oy, seg) = (rest / segs, rest % segs);
        let ox0 = seg * plan.cols / segs;
        let ox1 = (seg + 1) * plan.cols / segs;
        let (off, o) = plan.offsets(conv, blk, oy, ox0);
        let (px, row, tapx) = plan.strides(conv);
        let tile = amx::AmxTile {
            inp: inp.get().wrapping_add(off),
            part,
            px,
            row,
            tapx,
            cin: conv.cin,
            nky: k,
            nkx: k,
            wgt: wgt.get().wrapping_add(blk * block_values),
            bias: conv.bias.as_ptr().wrapping_add(blk * BLOCK),
            out: out.get().wrapping_add(o),
            res: offset_or_null(res.get(), o),
            ostride: plan.out_px,
            relu,
        };
        // SAFETY: forwarded from the caller; the run lies inside the plan
        // and holds at least 16 pixels (`segs` keeps runs of 32 or more, or
        // one run of the whole row).
        unsafe { amx::run(&tile, ox1 - ox0) };
    };
    let tasks = blocks * plan.rows * segs;
    let macs = plan.rows * plan.cols * conv.cout * k * k * conv.cin;
    if macs < PARALLEL_MACS || threads == 1 {
        (0..tasks).for_each(task);
    } else {
        (0..tasks).into_par_iter().for_each(task);
    }
}

/// Where the pixels of one call live (all strides in values).
#[derive(Debug, Clone, Copy)]
struct Plan {
    rows: usize,
    cols: usize,
    /// Between horizontally adjacent input pixels.
    in_px: usize,
    /// Between input rows.
    in_row: usize,
    /// Between adjacent output pixels.
    out_px: usize,
    /// Between output rows.
    out_row: usize,
}

impl Plan {
    /// Where the run of output pixels from `(oy, ox0)` in channel block
    /// `blk` starts: its first input value and its first output value. The
    /// input has no padding left to clip: output pixel `(oy, ox)` reads
    /// input rows `oy·s..oy·s+k` and columns `ox·s..ox·s+k`, all inside it.
    fn offsets(&self, conv: &PackedConv, blk: usize, oy: usize, ox0: usize) -> (usize, usize) {
        let s = conv.stride;
        (
            oy * s * self.in_row + ox0 * s * self.in_px,
            oy * self.out_row + ox0 * self.out_px + blk * BLOCK,
        )
    }

    /// Input values between a run's pixels, kernel rows and kernel columns.
    fn strides(&self, conv: &PackedConv) -> (usize, usize, usize) {
        (conv.stride * self.in_px, self.in_row, self.in_px)
    }
}

/// `p` moved on by `n` values, or null where `p` is (an absent residual).
fn offset_or_null(p: *const f32, n: usize) -> *const f32 {
    if p.is_null() { p } else { p.wrapping_add(n) }
}

/// One micro-kernel call: `P` output pixels × one block of 32 channels
/// (also the GEMM step of [`super::winograd`], as a 1×1 tap).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tile {
    /// Input at the tile's first pixel, first tap, channel 0.
    pub(crate) inp: *const f32,
    /// Input values between the tile's pixels.
    pub(crate) px: usize,
    /// Input values between kernel rows.
    pub(crate) row: usize,
    /// Input values between kernel columns.
    pub(crate) tapx: usize,
    pub(crate) cin: usize,
    pub(crate) nky: usize,
    pub(crate) nkx: usize,
    /// Weights at the first tap of the block.
    pub(crate) wgt: *const f32,
    /// Weight values between kernel rows and columns.
    pub(crate) wky: usize,
    pub(crate) wkx: usize,
    /// The block's 32 bias values.
    pub(crate) bias: *const f32,
    /// Output at the tile's first pixel, the block's first channel.
    pub(crate) out: *mut f32,
    /// Residual laid out as `out`, or null.
    pub(crate) res: *const f32,
    /// Output values between the tile's pixels.
    pub(crate) ostride: usize,
    /// Valid channels of the block (≤ 32).
    pub(crate) nch: usize,
    pub(crate) relu: bool,
    /// Weight rows ahead to fetch into L2 as well (0: none): the Winograd
    /// GEMM's weights for the next transform position, which stream from
    /// memory while this one's run (the AVX-512 kernel only, so unread on
    /// other targets).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) far: usize,
}

/// A pointer that may cross into rayon tasks (each task touches its own
/// output tile).
#[derive(Clone, Copy)]
struct Shared<T>(T);
// SAFETY: used only for raw pointers whose tasks access disjoint outputs
// and shared read-only inputs.
unsafe impl<T> Send for Shared<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for Shared<T> {}
impl<T: Copy> Shared<T> {
    fn get(self) -> T {
        self.0
    }
}

/// Output pixels per task along a row.
fn segment(k: &Kernels, tasks_per_seg: usize, cols: usize) -> usize {
    let p = k.tile_pixels;
    let threads = rayon::current_num_threads();
    // Prefer long segments (weights stay in cache) unless that leaves too
    // few tasks to share out.
    let long = 4 * p;
    if tasks_per_seg * cols.div_ceil(long) >= 8 * threads {
        long
    } else {
        p
    }
}

/// Run every tile of `plan`: one task per (channel block, row, segment of
/// the row), ordered pixel-major or block-major by the weights' size
/// ([`PIXEL_MAJOR_WEIGHTS`]).
///
/// # Safety
/// `inp`, `res` (when not null) and `out` must cover every pixel of the
/// plan; `out` must not be read or written elsewhere meanwhile.
unsafe fn execute(
    k: &Kernels,
    conv: &PackedConv,
    plan: &Plan,
    inp: *const f32,
    res: *const f32,
    out: *mut f32,
    relu: bool,
) {
    let blocks = conv.blocks();
    let seg = segment(k, blocks * plan.rows, plan.cols);
    let segs = plan.cols.div_ceil(seg);
    let tasks = blocks * plan.rows * segs;
    let (inp, res, out) = (Shared(inp), Shared(res), Shared(out));
    // Pixel-major tasks (every block of a run of pixels, then the next run)
    // where all the weights fit a core's L2 beside the input: a thread then
    // reads the part of the input that it (or the previous layer's task on
    // it) wrote. Above that, block-major, so each thread streams half the
    // weights.
    let pixel_major = conv.weight.len() * 4 <= PIXEL_MAJOR_WEIGHTS;
    let task = move |t: usize| {
        let (blk, rest) = if pixel_major {
            (t % blocks, t / blocks)
        } else {
            (t / (plan.rows * segs), t % (plan.rows * segs))
        };
        let (oy, s) = (rest / segs, rest % segs);
        let ox0 = s * seg;
        let ox1 = (ox0 + seg).min(plan.cols);
        // SAFETY: forwarded from the caller; the task's tile lies inside
        // the plan.
        unsafe {
            run_row(
                k,
                conv,
                plan,
                inp.get(),
                res.get(),
                out.get(),
                relu,
                blk,
                oy,
                ox0,
                ox1,
            )
        };
    };
    let macs = plan.rows * plan.cols * conv.cout * conv.kernel * conv.kernel * conv.cin;
    if macs < PARALLEL_MACS || rayon::current_num_threads() == 1 {
        (0..tasks).for_each(task);
    } else {
        (0..tasks).into_par_iter().for_each(task);
    }
}

/// Output pixels `ox0..ox1` of row `oy`, channel block `blk`.
#[allow(clippy::too_many_arguments)]
unsafe fn run_row(
    k: &Kernels,
    conv: &PackedConv,
    plan: &Plan,
    inp: *const f32,
    res: *const f32,
    out: *mut f32,
    relu: bool,
    blk: usize,
    oy: usize,
    ox0: usize,
    ox1: usize,
) {
    let kk = conv.kernel;
    let (off, o) = plan.offsets(conv, blk, oy, ox0);
    let (px, row, tapx) = plan.strides(conv);
    // A kernel row's taps read consecutive input pixels, and their weights
    // follow one another: where the input is dense (`tapx` is `cin`), the
    // row is one run of `k·cin` input values against `k·cin` weight rows
    // (the stem's 7 taps × 3 channels: one loop of 21, not 7 of 3).
    let (cin, nkx) = if tapx == conv.cin {
        (kk * conv.cin, 1)
    } else {
        (conv.cin, kk)
    };
    let tile = Tile {
        inp: inp.wrapping_add(off),
        px,
        row,
        tapx,
        cin,
        nky: kk,
        nkx,
        wgt: conv
            .weight
            .as_ptr()
            .wrapping_add(blk * kk * kk * conv.cin * BLOCK),
        wky: kk * conv.cin * BLOCK,
        wkx: conv.cin * BLOCK,
        bias: conv.bias.as_ptr().wrapping_add(blk * BLOCK),
        out: out.wrapping_add(o),
        res: offset_or_null(res, o),
        ostride: plan.out_px,
        nch: (conv.cout - blk * BLOCK).min(BLOCK),
        relu,
        far: 0,
    };
    // SAFETY: the caller's plan covers pixels ox0..ox1 of row oy.
    unsafe { (k.tile)(&tile, ox1 - ox0) };
}

/// `t`'s input, output and residual pointers moved on to pixel `first`.
#[inline(always)]
pub(crate) fn at_pixel(t: &Tile, first: usize) -> (*const f32, *mut f32, *const f32) {
    (
        t.inp.wrapping_add(first * t.px),
        t.out.wrapping_add(first * t.ostride),
        offset_or_null(t.res, first * t.ostride),
    )
}
