//! The kernel registry: one table of micro-kernels per instruction set,
//! chosen once at load, that every fast op asks for its inner loops (the
//! way tract's `linalg` fills an `Ops` table from `generic()` and lets
//! per-ISA plugs overwrite its entries).
//!
//! - [`generic`] fills every entry with portable Rust ([`generic`] module).
//! - An ISA's plug (its own files: [`x86_64`], [`aarch64`]) starts from
//!   the table of the ISA below it and overwrites the entries it has
//!   kernels for.
//! - [`PLUGS`] lists the plugs, fastest first; adding an instruction set
//!   touches only its own files, its [`Isa`] variant and one line there.
//! - The one fallback rule: [`kernels`] of an ISA this CPU cannot run is
//!   the generic table ([`Isa::Portable`]).
//!
//! No op matches on [`Isa`]: each calls the entry of the table it is
//! given. The table's [`Kernels::names`] says which kernel each entry is
//! (the CPU decoder's device string and `bench --json` print them).

use std::sync::OnceLock;

use super::conv2d_fast::Tile;
use super::isa::Isa;
use super::selective_scan_fast::{CHUNK, LANES as SCAN_LANES, ScanFast};
use super::winograd::Geometry;

pub(crate) mod generic;
#[cfg(test)]
mod tests;

#[cfg(target_arch = "aarch64")]
pub(crate) mod aarch64;
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86_64;

/// `n` consecutive output pixels of a micro-kernel tile ([`Tile`]).
///
/// # Safety
/// The tile's pointers must cover `n` pixels from its first one.
pub(crate) type TileFn = unsafe fn(t: &Tile, n: usize);

/// Winograd F(2,3) input transform `V = Bᵀ d B` of tiles `t0..t0+nt` of
/// an `h×w×cin` input (tiles per row `tw`) into `v` as `[16][nt][cin]`.
pub(crate) type WinoInputFn = unsafe fn(
    input: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    tw: usize,
    t0: usize,
    nt: usize,
    v: &mut [f32],
);

/// Winograd output transform `Aᵀ M A + bias` of `nt` tiles (`m` as
/// `[16][nt][32]`) for channel block `blk`, stored with the residual and
/// ReLU into `out` (`y`: `nt × 4 × 32` values of scratch).
///
/// # Safety
/// `out` must hold `h×w×cout` values that nothing else touches in these
/// tiles and channels.
pub(crate) type WinoOutputFn = unsafe fn(
    g: &Geometry,
    m: &[f32],
    nt: usize,
    bias: &[f32],
    residual: Option<&[f32]>,
    out: *mut f32,
    t0: usize,
    blk: usize,
    y: &mut [f32],
);

/// Δ and `u` of scan channels `c0..c0+16` as `[t][16]`.
///
/// # Safety
/// `x` must have passed the scan's shape check.
pub(crate) type ScanPrepareFn =
    unsafe fn(x: &ScanFast<'_>, c0: usize, dt: &mut [f32], u: &mut [f32]);

/// One chunk of 16 states over the sequence: `acc[t] += Σ_j s_j[t]·C[t,j]`.
pub(crate) type ScanChunkFn =
    unsafe fn(dt: &[f32], u: &[f32], a2: &[f32; CHUNK * SCAN_LANES], bc: &[f32], acc: &mut [f32]);

/// `y[t, c0..] = (acc + D·u) [· silu(g)]`.
///
/// # Safety
/// `y` must hold `len×channels` values whose columns `c0..c0+16` nothing
/// else touches meanwhile.
pub(crate) type ScanFinishFn =
    unsafe fn(x: &ScanFast<'_>, c0: usize, acc: &[f32], u: &[f32], y: *mut f32);

/// Causal depthwise conv1d + SiLU, rows `t0..` into `out`.
pub(crate) type Conv1dFn =
    unsafe fn(x: &[f32], x_stride: usize, t0: usize, wt: &[f32], bias: &[f32], out: &mut [f32]);

/// LayerNorm of every `gamma.len()`-wide row.
pub(crate) type LayerNormFn =
    unsafe fn(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]);

/// One output row of the 3×3/2 max pool.
pub(crate) type MaxpoolRowFn =
    unsafe fn(input: &[f32], h: usize, w: usize, c: usize, oy: usize, row: &mut [f32]);

/// One piece of the ImageNet normalisation.
pub(crate) type ImageNormFn = unsafe fn(src: &[u8], dst: &mut [f32]);

/// Which kernel fills each entry of a table (printed in the device string
/// and in `bench --json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelNames {
    /// The conv/GEMM micro-kernel, e.g. `avx2 6x16`.
    pub tile: &'static str,
    /// The Winograd transforms.
    pub winograd: &'static str,
    /// The selective scan (its exp2 and state updates).
    pub scan: &'static str,
    /// The element-wise ops (LayerNorm, conv1d + SiLU, max pool, image
    /// normalisation).
    pub elementwise: &'static str,
}

/// The kernels of one instruction set. Every entry is `unsafe` to call:
/// besides each entry's own contract, the CPU must have the table's ISA,
/// which [`kernels`] guarantees for every table it hands out.
#[derive(Debug, Clone, Copy)]
pub struct Kernels {
    /// The instruction set the table is for.
    pub isa: Isa,
    /// Which kernel fills each entry.
    pub names: KernelNames,
    /// The conv/GEMM micro-kernel over a run of pixels.
    pub(crate) tile: TileFn,
    /// Pixels of the micro-kernel's main tile (a task's run of pixels is
    /// a multiple of it).
    pub(crate) tile_pixels: usize,
    /// Whether 1×1 layers with AMX-packed weights run on the AMX tile unit.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) amx: bool,
    pub(crate) wino_input: WinoInputFn,
    pub(crate) wino_output: WinoOutputFn,
    pub(crate) scan_prepare: ScanPrepareFn,
    pub(crate) scan_chunk: ScanChunkFn,
    pub(crate) scan_finish: ScanFinishFn,
    pub(crate) conv1d: Conv1dFn,
    pub(crate) layer_norm: LayerNormFn,
    pub(crate) maxpool_row: MaxpoolRowFn,
    pub(crate) image_norm: ImageNormFn,
}

impl Kernels {
    /// `cpu kernels: tile …, winograd …, scan …, elementwise …` for the
    /// device string.
    pub fn describe(&self) -> String {
        let n = &self.names;
        format!(
            "tile {}, winograd {}, scan {}, elementwise {}",
            n.tile, n.winograd, n.scan, n.elementwise
        )
    }
}

/// This host's CPU model (`model name` of `/proc/cpuinfo` on Linux; on
/// aarch64, where Linux often gives none, the implementer and part
/// numbers), or `unknown`.
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().map(str::trim) == Some(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .filter(|v| !v.is_empty())
    };
    field("model name")
        .or_else(|| {
            let (i, p) = (field("CPU implementer")?, field("CPU part")?);
            Some(format!("implementer {i}, part {p}"))
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The portable table: every entry plain Rust, vectorised by the compiler
/// for the build's baseline.
pub fn generic() -> Kernels {
    generic::table()
}

/// One instruction set's plug: whether this CPU can run it, and the table
/// it makes (from the table of the ISA below it, whose entries it
/// overwrites).
pub(crate) struct Plug {
    pub(crate) isa: Isa,
    pub(crate) detect: fn() -> bool,
    pub(crate) table: fn() -> Kernels,
}

/// Every plug, fastest first (the portable table is the last resort and
/// needs none). Adding an ISA: its own files and one line here.
pub(crate) const PLUGS: &[Plug] = &[
    #[cfg(target_arch = "x86_64")]
    x86_64::AMX,
    #[cfg(target_arch = "x86_64")]
    x86_64::AVX512,
    #[cfg(target_arch = "x86_64")]
    x86_64::AVX2,
    #[cfg(target_arch = "aarch64")]
    aarch64::NEON,
];

/// Whether this CPU runs `isa`'s kernels.
pub(crate) fn runs(isa: Isa) -> bool {
    isa == Isa::Portable || PLUGS.iter().any(|p| p.isa == isa && (p.detect)())
}

/// The table of `isa`, built once per process; the generic table where
/// this CPU cannot run `isa` (the one fallback rule).
pub fn kernels(isa: Isa) -> &'static Kernels {
    static TABLES: OnceLock<Vec<Kernels>> = OnceLock::new();
    let tables = TABLES.get_or_init(|| {
        let mut t: Vec<Kernels> = PLUGS
            .iter()
            .filter(|p| (p.detect)())
            .map(|p| (p.table)())
            .collect();
        t.push(generic());
        t
    });
    tables
        .iter()
        .find(|k| k.isa == isa)
        .unwrap_or_else(|| tables.last().expect("the generic table"))
}

/// `unsafe fn $name(args)` that runs the `#[inline(always)]` body `$body`
/// compiled with the target features `$feat` (an entry of a table whose
/// ISA has them).
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_macros))]
macro_rules! compiled_for {
    ($feat:literal, $name:ident = $body:path, ($($arg:ident: $ty:ty),* $(,)?)) => {
        /// The generic body compiled for this ISA.
        ///
        /// # Safety
        /// The CPU must have the ISA's features; the body's own contract.
        #[allow(clippy::too_many_arguments, unused_unsafe)]
        pub(crate) unsafe fn $name($($arg: $ty),*) {
            #[allow(clippy::too_many_arguments, unused_unsafe)]
            #[target_feature(enable = $feat)]
            unsafe fn inner($($arg: $ty),*) {
                // SAFETY: forwarded from the caller.
                unsafe { $body($($arg),*) }
            }
            // SAFETY: the caller guarantees the CPU has `$feat`.
            unsafe { inner($($arg),*) }
        }
    };
}
#[allow(unused_imports)]
pub(crate) use compiled_for;

/// Every generic body compiled for `$feat`, as the functions a plug's
/// table points at.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_macros))]
macro_rules! generic_bodies_for {
    ($feat:literal) => {
        $crate::ops::kernels::compiled_for!($feat, wino_input =
            $crate::ops::winograd::input_body,
            (input: &[f32], h: usize, w: usize, cin: usize, tw: usize, t0: usize, nt: usize,
             v: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, wino_output =
            $crate::ops::winograd::output_store_body,
            (g: &$crate::ops::winograd::Geometry, m: &[f32], nt: usize, bias: &[f32],
             residual: Option<&[f32]>, out: *mut f32, t0: usize, blk: usize, y: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, scan_prepare =
            $crate::ops::selective_scan_fast::prepare_body,
            (x: &$crate::ops::selective_scan_fast::ScanFast<'_>, c0: usize, dt: &mut [f32],
             u: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, scan_chunk =
            $crate::ops::selective_scan_fast::chunk_body,
            (dt: &[f32], u: &[f32],
             a2: &[f32; $crate::ops::selective_scan_fast::CHUNK
                 * $crate::ops::selective_scan_fast::LANES],
             bc: &[f32], acc: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, scan_finish =
            $crate::ops::selective_scan_fast::finish_body,
            (x: &$crate::ops::selective_scan_fast::ScanFast<'_>, c0: usize, acc: &[f32],
             u: &[f32], y: *mut f32));
        $crate::ops::kernels::compiled_for!($feat, conv1d =
            $crate::ops::mamba_fast::conv1d_body,
            (x: &[f32], x_stride: usize, t0: usize, wt: &[f32], bias: &[f32], out: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, layer_norm =
            $crate::ops::layer_norm_fast::rows_body,
            (x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, maxpool_row =
            $crate::ops::maxpool_fast::pool_row_body,
            (input: &[f32], h: usize, w: usize, c: usize, oy: usize, row: &mut [f32]));
        $crate::ops::kernels::compiled_for!($feat, image_norm =
            $crate::ops::image_norm_fast::piece_body,
            (src: &[u8], dst: &mut [f32]));
    };
}
#[allow(unused_imports)]
pub(crate) use generic_bodies_for;
