//! The AMX-BF16 tile unit as an f32 engine for the GEMMs of
//! [`super::conv2d_fast`] ([`super::isa::Isa::Amx`]).
//!
//! AMX multiplies bf16 (8 significant bits) into f32 accumulators. To keep
//! f32 accuracy, every operand is split into three bf16 parts,
//! `x = x₀ + x₁ + x₂` (each the round-to-nearest-even bf16 of what the
//! earlier parts left; together 24 significant bits, like an f32), and of
//! the nine products `xᵢ·wⱼ` the six with `i + j ≤ 2` are accumulated. Each
//! dropped term is below 2⁻²⁴ of its product, under f32 rounding. The six
//! products cost six tile multiplies where f32 would cost one FMA each, but
//! the tile unit does sixteen times the bf16 multiply-adds per cycle that
//! AVX-512 does f32 ones, so the split GEMM still runs above the AVX-512
//! FMA peak.
//!
//! Layouts:
//! - activations: the f32 input split into three bf16 arrays of its own
//!   shape ([`split_into`]), so a tile row is 32 consecutive input channels
//!   of one pixel and a tile is 16 pixels at the input's pixel stride;
//! - weights ([`AmxWeights`]): per block of 32 output channels, per tap,
//!   per chunk of 32 input channels, the three parts × two halves of 16
//!   channels, each a 16 × 16 tile of bf16 pairs (the layout `tdpbf16ps`
//!   reads).
//!
//! Linux grants a process the tile state on request (`arch_prctl`), which
//! [`available`] makes once; without it, or on another OS, the path is not
//! available. A task loads the tile configuration and releases the tiles
//! (`tilerelease`) when it ends, so the tile state is in use only inside
//! the kernel; a signal that arrives meanwhile is delivered with the tiles
//! saved in its frame on the thread's own stack (the stop-signal handlers
//! of the CLI use no alternate stack).

use std::sync::OnceLock;

/// The bf16 parts of each operand.
pub const PARTS: usize = 3;

/// Input channels per tile row (32 bf16, 64 bytes).
pub const KCHUNK: usize = 32;

/// Pixels (or tokens) per tile.
pub const TILE_ROWS: usize = 16;

/// Output channels per weight block (two tiles of 16).
pub const BLOCK: usize = 32;

/// bf16 values in one weight tile: 16 pairs of inputs × 16 channels × 2.
const TILE_VALUES: usize = 512;

/// Weight tiles per (block, tap, K chunk): three parts × two halves.
const CHUNK_TILES: usize = PARTS * 2;

/// Whether this CPU and OS can run the tile kernel: AVX-512F, AVX512-BF16,
/// AMX-TILE and AMX-BF16 in CPUID, and Linux granted the tile data state to this
/// process (asked once, on the first call).
pub fn available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    if !std::arch::is_x86_feature_detected!("avx512f")
        || !std::arch::is_x86_feature_detected!("avx512bf16")
        || __cpuid(0).eax < 7
    {
        return false;
    }
    let leaf7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = ((leaf7.edx >> 22) & 1 == 1, (leaf7.edx >> 24) & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes which register
    // state the kernel lets this process use; it reads no memory of ours.
    let granted = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    } == 0;
    if !granted {
        tracing::debug!("AMX: the kernel did not grant the tile data state; AVX-512 only");
    }
    granted
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// The round-to-nearest-even bf16 of `bits`, as f32 bits (low half zero);
/// truncated instead where rounding would reach the all-ones exponent
/// (values beyond bf16's largest finite one stay finite).
#[inline(always)]
fn bf16_bits(bits: u32) -> u32 {
    if bits & EXPONENT == 0 {
        // Zero or subnormal: the tile unit reads subnormals as zero.
        return bits & 0x8000_0000;
    }
    let up = bits.wrapping_add(0x7FFF + ((bits >> 16) & 1)) & 0xFFFF_0000;
    if up & EXPONENT == EXPONENT {
        bits & 0xFFFF_0000
    } else {
        up
    }
}

/// The exponent bits of an f32.
const EXPONENT: u32 = 0x7F80_0000;

/// `v` as three bf16 parts, largest first, whose sum is `v` to 24 bits
/// where the parts are normal numbers (`|v|` above about 1e-33; below,
/// subnormal parts are zero, as the tile unit would read them, and the
/// absolute error is under 1e-38).
pub fn split(v: f32) -> [u16; PARTS] {
    let h0 = bf16_bits(v.to_bits());
    let r1 = v - f32::from_bits(h0);
    let h1 = bf16_bits(r1.to_bits());
    let r2 = r1 - f32::from_bits(h1);
    let h2 = bf16_bits(r2.to_bits());
    [(h0 >> 16) as u16, (h1 >> 16) as u16, (h2 >> 16) as u16]
}

/// bf16 values on 64-byte lines, so that every tile row of 32 values
/// starting at a multiple of 32 is one cache line (a row across two lines
/// costs the tile load twice).
#[derive(Debug, Clone, Default)]
pub struct Lines(Vec<Line>);

#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([u16; 32]);

impl Lines {
    /// `n` zeros (rounded up to whole lines).
    pub fn zeroed(n: usize) -> Self {
        Self(vec![Line([0; 32]); n.div_ceil(32)])
    }

    /// Grow to hold at least `n` values.
    fn reserve(&mut self, n: usize) {
        if self.0.len() * 32 < n {
            self.0.resize(n.div_ceil(32), Line([0; 32]));
        }
    }

    /// The values.
    pub fn as_slice(&self) -> &[u16] {
        // SAFETY: `Line` is 32 `u16`s with no padding (size 64, align 64).
        unsafe { std::slice::from_raw_parts(self.0.as_ptr().cast(), self.0.len() * 32) }
    }

    /// The values, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [u16] {
        // SAFETY: as `as_slice`, borrowed exclusively.
        unsafe { std::slice::from_raw_parts_mut(self.0.as_mut_ptr().cast(), self.0.len() * 32) }
    }
}

/// Where [`split_into`] put the parts (in values): part `i` of pixel `p`'s
/// value `k` is at `i·part + p·px + k`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitLayout {
    /// Values between one part and the next.
    pub part: usize,
    /// Values between one pixel and the next ([`split_pixel_stride`]).
    pub px: usize,
}

/// The split's pixel stride for input pixels `px` values apart: whole
/// lines, and a number of them that spreads a tile's 16 rows over 16
/// different L1 sets (a stride of 8, 16 or 32 lines would put a tile's
/// rows, and the other tiles of the same K chunk, in two to eight sets,
/// evicting each other).
pub fn split_pixel_stride(px: usize) -> usize {
    let lines = px.div_ceil(32);
    let lines = if lines.is_multiple_of(8) {
        lines + 1
    } else {
        lines
    };
    lines * 32
}

/// Split `src`, pixels `px` values apart (the last one may be shorter),
/// into `dst` as three bf16 arrays, one after the other on line
/// boundaries, with pixels [`split_pixel_stride`] apart.
pub fn split_into(src: &[f32], px: usize, dst: &mut Lines) -> SplitLayout {
    use rayon::prelude::*;
    assert!(px > 0, "a pixel holds at least one value");
    let pixels = src.len().div_ceil(px);
    let spx = split_pixel_stride(px);
    let stride = pixels * spx;
    dst.reserve(PARTS * stride);
    let dst = dst.as_mut_slice();
    let (p0, rest) = dst[..PARTS * stride].split_at_mut(stride);
    let (p1, p2) = rest.split_at_mut(stride);
    // Pieces of about 16 Ki values (about 5 µs each), split across threads
    // from two pieces on: the encoder's in_proj input (111 × 512) too.
    const PIECE: usize = 1 << 14;
    let per = (PIECE / px).max(1);
    let piece = |(((s, a), b), c): Piece<'_>| {
        let rows = s
            .chunks(px)
            .zip(a.chunks_mut(spx))
            .zip(b.chunks_mut(spx))
            .zip(c.chunks_mut(spx));
        for (((s, a), b), c) in rows {
            let n = s.len();
            split_piece(s, [&mut a[..n], &mut b[..n], &mut c[..n]]);
        }
    };
    if pixels >= 2 * per && rayon::current_num_threads() > 1 {
        src.par_chunks(per * px)
            .zip(p0.par_chunks_mut(per * spx))
            .zip(p1.par_chunks_mut(per * spx))
            .zip(p2.par_chunks_mut(per * spx))
            .for_each(piece);
    } else {
        piece((((src, p0), p1), p2));
    }
    SplitLayout {
        part: stride,
        px: spx,
    }
}

/// A piece of the input and its three parts, as the zipped chunks give it.
type Piece<'a> = (((&'a [f32], &'a mut [u16]), &'a mut [u16]), &'a mut [u16]);

fn split_piece(src: &[f32], parts: [&mut [u16]; PARTS]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bf16")
    {
        // SAFETY: the CPU has AVX-512F and AVX512-BF16; the parts are as
        // long as `src`.
        unsafe { split_avx512(src, parts) };
        return;
    }
    let [a, b, c] = parts;
    for (k, &v) in src.iter().enumerate() {
        [a[k], b[k], c[k]] = split(v);
    }
}

/// [`split`] on 32 values at a time with `vcvtne2ps2bf16` (round to
/// nearest even, subnormals to zero, as [`split`]); the tail, and any 32
/// holding a value beyond bf16's range (which the instruction would round
/// to infinity), go through [`split`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn split_avx512(src: &[f32], parts: [&mut [u16]; PARTS]) {
    use std::arch::x86_64::*;
    let len = src.len();
    let [p0, p1, p2] = parts;
    assert!(p0.len() >= len && p1.len() >= len && p2.len() >= len);
    let widen = |h: __m256i| _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)));
    let limit = _mm512_set1_ps(BF16_MAX);
    let whole = len / 32 * 32;
    // SAFETY: every load and store is of 32 values at k < whole ≤ len,
    // inside `src` and the parts (asserted).
    unsafe {
        for k in (0..whole).step_by(32) {
            let x = _mm512_loadu_ps(src.as_ptr().add(k));
            let y = _mm512_loadu_ps(src.as_ptr().add(k + 16));
            let huge = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(_mm512_abs_ps(x), limit)
                | _mm512_cmp_ps_mask::<_CMP_GT_OQ>(_mm512_abs_ps(y), limit);
            if huge != 0 {
                for i in k..k + 32 {
                    [p0[i], p1[i], p2[i]] = split(src[i]);
                }
                continue;
            }
            let (mut rx, mut ry) = (x, y);
            for p in [&mut *p0, &mut *p1, &mut *p2] {
                let h: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(ry, rx));
                _mm512_storeu_si512(p.as_mut_ptr().add(k).cast(), h);
                rx = _mm512_sub_ps(rx, widen(_mm512_castsi512_si256(h)));
                ry = _mm512_sub_ps(ry, widen(_mm512_extracti64x4_epi64::<1>(h)));
            }
        }
    }
    for i in whole..len {
        [p0[i], p1[i], p2[i]] = split(src[i]);
    }
}

/// The largest finite bf16.
#[cfg(target_arch = "x86_64")]
const BF16_MAX: f32 = 3.389_531_4e38;

/// A convolution's (or linear layer's) weights packed for the tile kernel.
#[derive(Debug, Clone)]
pub struct AmxWeights {
    /// `[Cout/32][taps][Cin/32][part][half][16 pairs][16 channels][2]`
    /// (read by the x86-64 kernel only; elsewhere [`available`] is false
    /// and nothing packs it).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    data: Lines,
}

impl AmxWeights {
    /// Pack weights laid out as [`super::conv2d_fast::PackedConv`]'s,
    /// `[Cout/32][taps][Cin][32]`; `None` unless `cin` and `cout` are whole
    /// numbers of 32 (the tile kernel has no partial chunks or blocks).
    pub fn from_blocks(packed: &[f32], cout: usize, cin: usize, taps: usize) -> Option<Self> {
        if cin == 0 || cout == 0 || !cin.is_multiple_of(KCHUNK) || !cout.is_multiple_of(BLOCK) {
            return None;
        }
        let blocks = cout / BLOCK;
        let nkc = cin / KCHUNK;
        let mut lines = Lines::zeroed(blocks * taps * nkc * CHUNK_TILES * TILE_VALUES);
        let data = lines.as_mut_slice();
        for blk in 0..blocks {
            for tap in 0..taps {
                for ci in 0..cin {
                    let (kc, k) = (ci / KCHUNK, ci % KCHUNK);
                    let chunk = (blk * taps + tap) * nkc + kc;
                    for lane in 0..BLOCK {
                        let v = packed[((blk * taps + tap) * cin + ci) * BLOCK + lane];
                        let (half, col) = (lane / 16, lane % 16);
                        for (part, bits) in split(v).into_iter().enumerate() {
                            let tile = chunk * CHUNK_TILES + part * 2 + half;
                            data[tile * TILE_VALUES + ((k / 2) * 16 + col) * 2 + k % 2] = bits;
                        }
                    }
                }
            }
        }
        Some(Self { data: lines })
    }

    /// The packed tiles.
    #[cfg(target_arch = "x86_64")]
    pub(super) fn as_ptr(&self) -> *const u16 {
        self.data.as_slice().as_ptr()
    }

    /// bf16 values per block of 32 output channels.
    #[cfg(target_arch = "x86_64")]
    pub(super) fn block_values(taps: usize, cin: usize) -> usize {
        taps * (cin / KCHUNK) * CHUNK_TILES * TILE_VALUES
    }
}

/// One task of the tile kernel: a run of output pixels × one block of 32
/// channels (strides in values, as [`super::conv2d_fast`]'s `Tile`).
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy)]
pub(super) struct AmxTile {
    /// Part 0 of the split input at the run's first pixel, first tap,
    /// channel 0; part `i` is `i · part` values further.
    pub(super) inp: *const u16,
    pub(super) part: usize,
    /// Input values between the run's pixels, kernel rows and columns.
    pub(super) px: usize,
    pub(super) row: usize,
    pub(super) tapx: usize,
    pub(super) cin: usize,
    pub(super) nky: usize,
    pub(super) nkx: usize,
    /// The block's packed tiles.
    pub(super) wgt: *const u16,
    /// The block's 32 bias values.
    pub(super) bias: *const f32,
    /// Output at the run's first pixel, the block's first channel.
    pub(super) out: *mut f32,
    /// Residual laid out as `out`, or null.
    pub(super) res: *const f32,
    /// Output values between pixels.
    pub(super) ostride: usize,
    pub(super) relu: bool,
}

/// The palette-1 configuration: every tile 16 rows × 64 bytes.
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

#[cfg(target_arch = "x86_64")]
static CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// `n ≥ 16` consecutive output pixels of `t`: pairs of 16-pixel tiles
/// (four accumulators: 2 × 16 pixels × 32 channels), a last tile moved back
/// to end at the run's end (the pixels it shares with the previous tile are
/// stored once), then the tile state released.
///
/// # Safety
/// [`available`] must be true; `t`'s pointers must cover every pixel, tap
/// and part read and every output (and residual) value written, and `n`
/// must be at least 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn run(t: &AmxTile, n: usize) {
    use std::arch::asm;
    assert!(n >= TILE_ROWS);
    let tiles = n.div_ceil(TILE_ROWS);
    let start = |i: usize| (i * TILE_ROWS).min(n - TILE_ROWS);
    let mut acc = Accumulators([0.0; 2 * TILE_ROWS * BLOCK]);
    let mut done = 0;
    // SAFETY: the caller's contract; `CONFIG` is a valid palette-1
    // configuration, and the tile state is released before returning.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
        let mut i = 0;
        while i < tiles {
            if i + 1 < tiles {
                let (s0, s1) = (start(i), start(i + 1));
                pair(t, s0, s1, &mut acc);
                epilogue(t, &acc.0[..TILE_ROWS * BLOCK], s0, &mut done);
                epilogue(t, &acc.0[TILE_ROWS * BLOCK..], s1, &mut done);
                i += 2;
            } else {
                let s = start(i);
                single(t, s, &mut acc);
                epilogue(t, &acc.0[..TILE_ROWS * BLOCK], s, &mut done);
                i += 1;
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

/// Two 16 × 32 accumulator tiles as f32 rows of 32.
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
struct Accumulators([f32; 2 * TILE_ROWS * BLOCK]);

/// One K chunk's weight tiles for part `j` (halves into tmm6 and tmm7).
#[cfg(target_arch = "x86_64")]
macro_rules! load_w {
    ($w:expr, $j:literal) => {
        asm!(
            concat!("tileloadd tmm6, [{w} + {s} + ", $j, " * 2048]"),
            concat!("tileloadd tmm7, [{w} + {s} + ", $j, " * 2048 + 1024]"),
            w = in(reg) $w,
            s = in(reg) 64usize,
            options(nostack, readonly),
        )
    };
}

/// Pixels `s0..s0+16` and `s1..s1+16` of `t` into `acc` (rows 0..16 and
/// 16..32).
///
/// # Safety
/// As [`run`], with the tile configuration loaded.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pair(t: &AmxTile, s0: usize, s1: usize, acc: &mut Accumulators) {
    use std::arch::asm;
    let a_stride = t.px * 2;
    let part = t.part;
    let nkc = t.cin / KCHUNK;
    // SAFETY: the caller's contract bounds every tile row read.
    unsafe {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
        let mut w = t.wgt;
        for ky in 0..t.nky {
            for kx in 0..t.nkx {
                let tap = t.inp.add(ky * t.row + kx * t.tapx);
                for kc in 0..nkc {
                    let a0 = tap.add(s0 * t.px + kc * KCHUNK);
                    let a1 = tap.add(s1 * t.px + kc * KCHUNK);
                    for i in 0..PARTS {
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}]",
                            "tileloadd tmm5, [{a1} + {sa}]",
                            a0 = in(reg) a0.add(i * part),
                            a1 = in(reg) a1.add(i * part),
                            sa = in(reg) a_stride,
                            options(nostack, readonly),
                        );
                        macro_rules! dp4 {
                            () => {
                                asm!(
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    "tdpbf16ps tmm2, tmm5, tmm6",
                                    "tdpbf16ps tmm3, tmm5, tmm7",
                                    options(nostack, nomem)
                                )
                            };
                        }
                        load_w!(w, 0);
                        dp4!();
                        if i < 2 {
                            load_w!(w, 1);
                            dp4!();
                        }
                        if i < 1 {
                            load_w!(w, 2);
                            dp4!();
                        }
                    }
                    w = w.add(CHUNK_TILES * TILE_VALUES);
                }
            }
        }
        let c = acc.0.as_mut_ptr();
        asm!(
            "tilestored [{c} + {s}], tmm0",
            "tilestored [{c1} + {s}], tmm1",
            "tilestored [{c2} + {s}], tmm2",
            "tilestored [{c3} + {s}], tmm3",
            c = in(reg) c,
            c1 = in(reg) c.add(16),
            c2 = in(reg) c.add(TILE_ROWS * BLOCK),
            c3 = in(reg) c.add(TILE_ROWS * BLOCK + 16),
            s = in(reg) BLOCK * 4,
            options(nostack),
        );
    }
}

/// Pixels `s..s+16` of `t` into rows 0..16 of `acc`.
///
/// # Safety
/// As [`pair`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn single(t: &AmxTile, s: usize, acc: &mut Accumulators) {
    use std::arch::asm;
    let a_stride = t.px * 2;
    let nkc = t.cin / KCHUNK;
    // SAFETY: as `pair`.
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
        let mut w = t.wgt;
        for ky in 0..t.nky {
            for kx in 0..t.nkx {
                let tap = t.inp.add(ky * t.row + kx * t.tapx);
                for kc in 0..nkc {
                    let a0 = tap.add(s * t.px + kc * KCHUNK);
                    for i in 0..PARTS {
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}]",
                            a0 = in(reg) a0.add(i * t.part),
                            sa = in(reg) a_stride,
                            options(nostack, readonly),
                        );
                        macro_rules! dp2 {
                            () => {
                                asm!(
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    "tdpbf16ps tmm1, tmm4, tmm7",
                                    options(nostack, nomem)
                                )
                            };
                        }
                        load_w!(w, 0);
                        dp2!();
                        if i < 2 {
                            load_w!(w, 1);
                            dp2!();
                        }
                        if i < 1 {
                            load_w!(w, 2);
                            dp2!();
                        }
                    }
                    w = w.add(CHUNK_TILES * TILE_VALUES);
                }
            }
        }
        let c = acc.0.as_mut_ptr();
        asm!(
            "tilestored [{c} + {s}], tmm0",
            "tilestored [{c1} + {s}], tmm1",
            c = in(reg) c,
            c1 = in(reg) c.add(16),
            s = in(reg) BLOCK * 4,
            options(nostack),
        );
    }
}

/// Store the tile of pixels `s..s+16` held in `rows` (16 rows of 32):
/// bias, residual and ReLU, skipping the pixels before `done` (already
/// stored by the previous tile); then `done = s + 16`.
///
/// # Safety
/// As [`run`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn epilogue(t: &AmxTile, rows: &[f32], s: usize, done: &mut usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract covers pixels s..s+16; `rows` holds 16
    // rows of 32.
    unsafe {
        let b0 = _mm512_loadu_ps(t.bias);
        let b1 = _mm512_loadu_ps(t.bias.add(16));
        let zero = _mm512_setzero_ps();
        for r in (*done).max(s) - s..TILE_ROWS {
            let p = s + r;
            let mut v0 = _mm512_add_ps(_mm512_loadu_ps(rows.as_ptr().add(r * BLOCK)), b0);
            let mut v1 = _mm512_add_ps(_mm512_loadu_ps(rows.as_ptr().add(r * BLOCK + 16)), b1);
            if !t.res.is_null() {
                let q = t.res.add(p * t.ostride);
                v0 = _mm512_add_ps(v0, _mm512_loadu_ps(q));
                v1 = _mm512_add_ps(v1, _mm512_loadu_ps(q.add(16)));
            }
            if t.relu {
                v0 = _mm512_max_ps(v0, zero);
                v1 = _mm512_max_ps(v1, zero);
            }
            let o = t.out.add(p * t.ostride);
            _mm512_storeu_ps(o, v0);
            _mm512_storeu_ps(o.add(16), v1);
        }
    }
    *done = s + TILE_ROWS;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_parts_hold_an_f32_to_its_last_bits() {
        let to_f32 = |h: u16| f32::from_bits(u32::from(h) << 16);
        for v in [
            1.0f32,
            -0.1,
            std::f32::consts::PI,
            1e-30,
            -3.4e38,
            0.0,
            1.000_000_1,
            65_504.7,
            f32::MAX,
            -2.5e-20,
        ] {
            let [a, b, c] = split(v);
            let sum = f64::from(to_f32(a)) + f64::from(to_f32(b)) + f64::from(to_f32(c));
            let err = (sum - f64::from(v)).abs();
            assert!(
                err <= f64::from(v.abs()) * 2f64.powi(-24),
                "{v}: {sum} ({err:e})"
            );
        }
    }

    #[test]
    fn split_rows_avoid_a_power_of_two_line_stride() {
        for (px, spx) in [
            (512, 544),
            (1024, 1056),
            (256, 288),
            (64, 64),
            (48, 64),
            (96, 96),
            (7, 32),
        ] {
            assert_eq!(split_pixel_stride(px), spx, "{px} values a pixel");
        }
    }

    #[test]
    fn vector_split_matches_the_scalar_one() {
        let mut src: Vec<f32> = (0..1000)
            .map(|i| ((i * 37) % 101) as f32 * 0.013 - 0.6)
            .collect();
        src.extend([f32::MAX, -3.4e38, 1e-40, -0.0, f32::INFINITY, 3e-36, -1e-33]);
        src.extend((0..64).map(|i| 1.7e-31 * (i as f32 - 30.0)));
        let mut dst = Lines::default();
        for px in [src.len(), 48, 512, 7] {
            let layout = split_into(&src, px, &mut dst);
            let pixels = src.len().div_ceil(px);
            assert_eq!(layout.px, split_pixel_stride(px));
            assert_eq!(layout.part, pixels * layout.px);
            for (k, &v) in src.iter().enumerate() {
                let at = k / px * layout.px + k % px;
                for (i, p) in split(v).iter().enumerate() {
                    assert_eq!(
                        dst.as_slice()[i * layout.part + at],
                        *p,
                        "px {px}: value {k} part {i}"
                    );
                }
            }
        }
    }
}
