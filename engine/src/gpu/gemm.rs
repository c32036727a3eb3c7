//! Host side of `kernels/gemm.wgsl`: `C (+)= A · Wᵀ + bias` with A row-major
//! activations and W a PyTorch `[N, K]` linear weight (the GPU twin of
//! `ops::gemm` / `ops::linear`).

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchShape, LaunchSpec};
use crate::gpu::flip::IndexMap;
use crate::gpu::profile::{Cost, F32_BYTES, NORM_FLOPS_PER_ELEMENT, SILU_FLOPS};
use autograsp_kernels::gemm::Params;

/// The K-tile depth every tiled launch can take: the channel granularity of
/// the vec4 convolution (`conv_vec4` needs `Cin % depth == 0`) and of a
/// fused downsample.
pub const BK: u32 = 16;

/// The deepest K tile (the kernels' `BK` override) of the portable plan; a
/// launch takes the deepest of 32, 16 and 8 whose staging fits the
/// workgroup memory.
pub const BK_MAX: u32 = 32;

/// The deepest K tile of the discrete plan, whose tiles are sized from the
/// device's workgroup-memory limit ([`TilePlan::workgroup_bytes`]).
pub const BK_DEEP: u32 = 64;

/// Most workgroups one output tile's K is split over in the discrete plan.
pub const MAX_SPLITS: u32 = 32;

/// How launches are tiled: the portable plan (tiles within the portable
/// 16 KiB, K split over groups of invocations inside a workgroup) or the
/// discrete plan (tiles and K depth sized from the device's
/// workgroup-memory limit, K split over workgroups of one dispatch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TilePlan {
    /// Workgroups a launch should have at least; below it K is split.
    pub target: u32,
    /// Workgroup memory a launch's tile may use, in bytes.
    pub workgroup_bytes: u32,
    /// Split K across workgroups (partials and a per-tile counter, the last
    /// workgroup of a tile reduces, `common/tile.wgsl`) rather than inside
    /// them.
    pub across_workgroups: bool,
}

impl TilePlan {
    /// The portable plan with split-K aimed at `target` workgroups.
    pub const fn portable(target: u32) -> Self {
        Self {
            target,
            workgroup_bytes: WORKGROUP_BYTES,
            across_workgroups: false,
        }
    }

    /// The discrete plan: `target` workgroups, tiles within
    /// `workgroup_bytes`.
    pub const fn discrete(target: u32, workgroup_bytes: u32) -> Self {
        Self {
            target,
            workgroup_bytes,
            across_workgroups: true,
        }
    }

    /// The deepest K tile this plan takes.
    pub fn max_depth(&self) -> u32 {
        if self.across_workgroups {
            BK_DEEP
        } else {
            BK_MAX
        }
    }
}

/// Output rows of one invocation (`TM` in `common/tile.wgsl`).
pub const ROWS_PER_INVOCATION: u32 = 8;

/// Output columns of one invocation (`TN` in `common/tile.wgsl`).
pub const COLS_PER_INVOCATION: u32 = 4;

/// Padding of a K-major staging row in floats (`PAD` in
/// `common/tile.wgsl`): rows of `tile + 4` floats, 4 mod 8, keep a warp's
/// transposing stores on 32 distinct banks.
const PAD: u32 = 4;

/// Workgroup memory a launch of the portable plan may use: the portable
/// limit.
pub const WORKGROUP_BYTES: u32 = 16 * 1024;

/// The kernels' A-load items per invocation at most (`MAX_A`, `MAX_ITEMS`,
/// and the prefetch registers `PF_A`).
const MAX_LOAD_ITEMS: u32 = 8;

/// B-load items per invocation the register prefetch holds at most (`PF_B`
/// in `common/tile.wgsl`).
pub const PREFETCH_B_ITEMS: u32 = 16;

/// Shape and strides of one GEMM, in elements.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GemmShape {
    /// Rows of A and C.
    pub m: u32,
    /// Columns of C (rows of W).
    pub n: u32,
    /// Inner dimension (columns of W).
    pub k: u32,
    /// Row stride of A.
    pub lda: u32,
    /// Row stride of C.
    pub ldc: u32,
    /// First element of A.
    pub a_off: u32,
    /// First element of C.
    pub c_off: u32,
    /// Padding to 32 bytes.
    pub pad: u32,
}

impl GemmShape {
    /// A dense `[m, k] · [n, k]ᵀ → [m, n]` product.
    pub fn dense(m: usize, n: usize, k: usize) -> Self {
        Self {
            m: m as u32,
            n: n as u32,
            k: k as u32,
            lda: k as u32,
            ldc: n as u32,
            a_off: 0,
            c_off: 0,
            pad: 0,
        }
    }
}

/// Which variant a shape runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmVariant {
    /// Entry point: `gemm_vec4`, `gemm_scalar` or `matvec`.
    pub entry: &'static str,
    /// Tile rows (8 × workgroup height).
    pub tile_m: u32,
    /// Tile columns (4 × workgroup width).
    pub tile_n: u32,
    /// K-tile depth (the kernel's `BK`; 0 for `matvec`).
    pub k_depth: u32,
    /// Groups of invocations splitting K inside one workgroup (1: no
    /// split-K).
    pub k_groups: u32,
    /// Whether bounds are checked (off only when the shape fits the tile).
    pub check_bounds: bool,
    /// Workgroups each output tile's K is split over (1: none).
    pub splits: u32,
}

/// Tile and in-workgroup K split of one tiled launch (GEMM or conv).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tiling {
    /// Tile rows.
    pub tile_m: u32,
    /// Tile columns.
    pub tile_n: u32,
    /// k-groups per workgroup (`SK`).
    pub k_groups: u32,
    /// K-tile depth (`BK`).
    pub k_depth: u32,
    /// Workgroups of one dispatch the K of each tile is split over
    /// (`SPLITS`; 1: none).
    pub splits: u32,
}

/// Largest k-group count of a split tile.
pub const MAX_K_GROUPS: u32 = 4;

impl Tiling {
    /// Whether a fused two-norm's row statistics can be taken: the
    /// invocations split evenly over the tile rows (`norm_rows`), and one
    /// vec4 per invocation plus one per row fits the workgroup memory.
    pub fn fits_row_stats(&self) -> bool {
        self.invocations().is_multiple_of(self.tile_m)
            && 4 * (self.invocations() + self.tile_m) * 4 <= WORKGROUP_BYTES
    }

    /// Invocations of one workgroup.
    pub fn invocations(&self) -> u32 {
        (self.tile_m / ROWS_PER_INVOCATION) * (self.tile_n / COLS_PER_INVOCATION) * self.k_groups
    }

    /// Floats of the k-groups' staged A and B tiles (K-major, padded rows).
    fn staged_floats(&self) -> u32 {
        self.k_groups * self.k_depth * (self.tile_m + self.tile_n + 2 * PAD)
    }

    /// Floats of the partial sums k-groups 1.. leave for k-group 0.
    fn partial_floats(&self) -> u32 {
        self.k_groups.saturating_sub(1) * self.tile_m * self.tile_n
    }

    /// The kernel's `TILE_MEM`: vec4s of workgroup memory holding the
    /// staging, the partial sums and (for a fused norm) the row statistics.
    pub fn tile_mem_vec4s(&self) -> u32 {
        let stats = 4 * (self.invocations() + self.tile_m);
        self.staged_floats()
            .max(self.partial_floats())
            .max(stats)
            .div_ceil(4)
    }

    /// Workgroup memory of one workgroup in bytes.
    pub fn workgroup_bytes(&self) -> u32 {
        self.tile_mem_vec4s() * 16
    }

    /// Whether the kernel's invariants hold within the portable limits
    /// (256 invocations, 16 KiB of workgroup memory): [`Tiling::fits`].
    pub fn is_valid(&self) -> bool {
        self.fits(WORKGROUP_BYTES)
    }

    /// Whether the kernel's invariants hold: tiles of whole 16-row (and
    /// 16-column) load blocks, a K depth of 8, 16, 32 or 64, at most 8
    /// A-load items per invocation, at most 256 invocations, at least one
    /// split, and at most `workgroup_bytes` of workgroup memory.
    pub fn fits(&self, workgroup_bytes: u32) -> bool {
        let items = |rows: u32| rows * self.k_depth / 4;
        // (B tiles are loaded in a loop: any count of items.)
        let per_group = self.invocations() / self.k_groups.max(1);
        self.k_groups >= 1
            && self.splits >= 1
            && self.tile_m.is_multiple_of(16)
            && self.tile_n.is_multiple_of(16)
            && self.tile_m > 0
            && self.tile_n > 0
            && matches!(self.k_depth, 8 | 16 | 32 | 64)
            && items(self.tile_m) <= MAX_LOAD_ITEMS * per_group
            && self.invocations() <= 256
            && self.workgroup_bytes() <= workgroup_bytes
    }

    /// Whether the vec4 kernels' register prefetch of the next K tile
    /// (`PREFETCH`, `common/tile.wgsl`) holds this tile's load items: at most
    /// 8 vec4s of A and [`PREFETCH_B_ITEMS`] of B per invocation.
    pub fn prefetch_fits(&self) -> bool {
        let per_group = self.invocations() / self.k_groups.max(1);
        let items = |cols: u32| (cols * self.k_depth / 4).div_ceil(per_group.max(1));
        items(self.tile_m) <= MAX_LOAD_ITEMS && items(self.tile_n) <= PREFETCH_B_ITEMS
    }

    /// `tile_m × tile_n` with `k_groups`, at the deepest K tile of at most
    /// `max_depth` that keeps the invariants within `workgroup_bytes`
    /// ([`Tiling::fits`]).
    fn deepest(
        tile_m: u32,
        tile_n: u32,
        k_groups: u32,
        max_depth: u32,
        workgroup_bytes: u32,
    ) -> Self {
        let at = |k_depth| Tiling {
            tile_m,
            tile_n,
            k_groups,
            k_depth,
            splits: 1,
        };
        [64, 32, 16, 8]
            .into_iter()
            .filter(|&d| d <= max_depth)
            .map(at)
            .find(|t| t.fits(workgroup_bytes))
            .unwrap_or_else(|| at(8))
    }

    /// Output tiles of an `m × n` output.
    pub fn tiles(&self, m: u32, n: u32) -> u32 {
        m.div_ceil(self.tile_m) * n.div_ceil(self.tile_n)
    }

    /// 32-bit words of a cross-workgroup split's scratch buffer for an
    /// `m × n` output with `blocks` sums per invocation (2 with a fused
    /// downsample): the per-tile counters (rounded up to 4), then every
    /// split's partial tile. 0 without splits.
    pub fn split_scratch_words(&self, m: u32, n: u32, blocks: u32) -> u64 {
        if self.splits <= 1 {
            return 0;
        }
        let tiles = self.tiles(m, n) as u64;
        tiles.next_multiple_of(4)
            + tiles * self.splits as u64 * blocks as u64 * (self.tile_m * self.tile_n) as u64
    }
}

/// Tile rows for an `m`-row output: 64 for large images; otherwise the
/// tile of 48, 32 or 16 rows (8 per invocation) that pads `m` least, ties
/// to the larger (the model's token counts: 16 for 80 and 111 rows, 48 for
/// 131, where 32 would pad them by 16 to 29 rows).
pub fn tile_rows(m: u32) -> u32 {
    if m >= 1024 {
        return 64;
    }
    let mut best = 48;
    for t in [32, 16] {
        if m.div_ceil(t) * t < m.div_ceil(best) * best {
            best = t;
        }
    }
    best
}

/// The tiling of an `m × n` output over `k` under `plan`
/// ([`tiling_across`] for the discrete plan). The portable plan:
/// `tile_m × tile_n` tiles without split-K when they give at least
/// `plan.target` workgroups (or K is too short to split); otherwise 32×32
/// tiles with K split over 2 or 4 k-groups inside each workgroup (each
/// k-group taking at least 64 of K), which multiplies the invocations at
/// work without a second launch. The K tile is the deepest of at most
/// `max_depth` that fits (32 unsplit, 16 and 8 with 2 and 4 k-groups: one
/// round covers 32 of K in each case).
pub fn tiling(
    m: u32,
    n: u32,
    k: u32,
    (tile_m, tile_n): (u32, u32),
    plan: &TilePlan,
    max_depth: u32,
) -> Tiling {
    if plan.across_workgroups {
        return tiling_across(m, n, k, (tile_m, tile_n), plan, max_depth);
    }
    let wg_bytes = WORKGROUP_BYTES;
    let max_depth = max_depth.min(BK_MAX);
    let tiles = m.div_ceil(tile_m) * n.div_ceil(tile_n);
    let k_tiles = k.div_ceil(BK);
    if tiles >= plan.target || k_tiles < 2 * 4 {
        return Tiling::deepest(tile_m, tile_n, 1, max_depth, wg_bytes);
    }
    let k_groups = if k_tiles >= MAX_K_GROUPS * 4 {
        MAX_K_GROUPS
    } else {
        2
    };
    Tiling::deepest(32, 32, k_groups, max_depth, wg_bytes)
}

/// The discrete plan's tiling: tiles at the deepest K tile (up to
/// `max_depth`, at most [`BK_DEEP`]) within the device's workgroup memory,
/// no k-groups. Where the tiles give fewer than `plan.target` workgroups,
/// K is split across up to [`MAX_SPLITS`] workgroups per tile (one
/// dispatch, the last workgroup of a tile reduces), in splits of equal
/// whole K rounds. Of `tile_m` and 16 to 64 rows it takes the tile whose
/// launch keeps the most warps busy on rows that are not padding, in a
/// first wave of `plan.target` workgroups (on a tie the one that pads `m`
/// least, then the larger: fewer loads and partials). The model behind it
/// (`cost_model`, `bench --explain`): these launches are latency-bound, so
/// warps in flight are what they lack.
pub fn tiling_across(
    m: u32,
    n: u32,
    k: u32,
    (tile_m, tile_n): (u32, u32),
    plan: &TilePlan,
    max_depth: u32,
) -> Tiling {
    let depth = max_depth.min(BK_DEEP);
    let split = |tm: u32| {
        let t = Tiling::deepest(tm, tile_n, 1, depth, plan.workgroup_bytes);
        let tiles = t.tiles(m, n);
        let rounds = k.div_ceil(t.k_depth);
        if tiles >= plan.target || rounds < 2 {
            return t;
        }
        let wanted = plan.target.div_ceil(tiles).min(MAX_SPLITS);
        let per = rounds.div_ceil(wanted);
        Tiling {
            splits: rounds.div_ceil(per),
            ..t
        }
    };
    // Warps (of 32) at work in the first `target` workgroups, and the rows
    // the tiles cover.
    let busy = |t: &Tiling| {
        let warps = (t.tiles(m, n) * t.splits).min(plan.target) * t.invocations().div_ceil(32);
        (warps as u64, m.div_ceil(t.tile_m) as u64 * t.tile_m as u64)
    };
    let better = |a: &Tiling, b: &Tiling| {
        let ((wa, pa), (wb, pb)) = (busy(a), busy(b));
        // warps on real rows, wa * m / pa against wb * m / pb; then padding
        match (wa * pb).cmp(&(wb * pa)) {
            std::cmp::Ordering::Equal => {
                (pa, std::cmp::Reverse(a.tile_m)) < (pb, std::cmp::Reverse(b.tile_m))
            }
            o => o == std::cmp::Ordering::Greater,
        }
    };
    let mut best = split(tile_m);
    for tm in [16, 32, 48, 64] {
        let t = split(tm);
        if t.fits(plan.workgroup_bytes) && better(&t, &best) {
            best = t;
        }
    }
    best
}

/// Pick the variant for `shape` under `plan`: the matrix-vector kernel for
/// one row, otherwise [`tiled_variant`].
pub fn variant(shape: &GemmShape, plan: &TilePlan) -> GemmVariant {
    if shape.m == 1 {
        return GemmVariant {
            entry: "matvec",
            tile_m: 1,
            tile_n: 8,
            k_depth: 0,
            k_groups: 1,
            check_bounds: true,
            splits: 1,
        };
    }
    tiled_variant(shape, plan)
}

/// The tiled variant for `shape` under `plan` (any number of rows): vec4
/// loads when K, lda and the A offset are multiples of 4, bounds checks
/// off when M, N and K are multiples of the tile.
pub fn tiled_variant(shape: &GemmShape, plan: &TilePlan) -> GemmVariant {
    let vec4 =
        shape.k.is_multiple_of(4) && shape.lda.is_multiple_of(4) && shape.a_off.is_multiple_of(4);
    // Short sequences (the Mamba layers' 80 to 131 rows) get the tile rows
    // that pad them least.
    let t = tiling(
        shape.m,
        shape.n,
        shape.k,
        (tile_rows(shape.m), 64),
        plan,
        plan.max_depth(),
    );
    let check_bounds = !(shape.m.is_multiple_of(t.tile_m)
        && shape.n.is_multiple_of(t.tile_n)
        && shape.k.is_multiple_of(t.k_depth));
    GemmVariant {
        entry: if vec4 { "gemm_vec4" } else { "gemm_scalar" },
        tile_m: t.tile_m,
        tile_n: t.tile_n,
        k_depth: t.k_depth,
        k_groups: t.k_groups,
        check_bounds,
        splits: t.splits,
    }
}

/// An op fused into the GEMM's A-load (`gemm_vec4` only), replacing the
/// launch that wrote A.
#[derive(Debug, Clone, Copy)]
pub enum Prologue<'a> {
    /// A is read as it is.
    None,
    /// A = two_norm(X) (the twin of `ops::layer_norm::two_norm`): rows
    /// before `split` use gain/bias set 0 of `params`
    /// (`[g0 | b0 | g1 | b1]`, K values each), the rest set 1.
    Norm {
        /// `[g0 | b0 | g1 | b1]`.
        params: &'a wgpu::Buffer,
        /// First row of the second set.
        split: u32,
        /// LayerNorm epsilon.
        eps: f32,
    },
    /// A = silu(causal_conv1d(X)) over logical time (the twin of
    /// `ops::conv1d`), X the first K columns of rows `lda` apart; A is also
    /// written to `u` (`[M, K]`, physical rows) for later launches.
    Conv {
        /// `[weightᵀ (taps × K, tap-major) | bias (K)]`, see
        /// [`conv_weights_tap_major`].
        wb: &'a wgpu::Buffer,
        /// Conv taps.
        taps: u32,
        /// The layer's logical → physical token order.
        map: IndexMap,
        /// Where A is stored.
        u: &'a wgpu::Buffer,
    },
}

/// `[weightᵀ | bias]` for [`Prologue::Conv`]: PyTorch's `[channels, taps]`
/// depthwise weight transposed to `[taps, channels]`, then the bias.
pub fn conv_weights_tap_major(weight: &[f32], bias: &[f32]) -> Vec<f32> {
    let channels = bias.len();
    let taps = weight.len() / channels.max(1);
    let mut out = Vec::with_capacity(weight.len() + channels);
    for j in 0..taps {
        out.extend((0..channels).map(|c| weight[c * taps + j]));
    }
    out.extend_from_slice(bias);
    out
}

/// Whether `shape` can take a fused [`Prologue`]: it runs the vec4 tiled
/// kernel (more than one row, K, lda and the A offset multiples of 4).
pub fn prologue_fits(shape: &GemmShape) -> bool {
    shape.m > 1
        && shape.k.is_multiple_of(4)
        && shape.lda.is_multiple_of(4)
        && shape.a_off.is_multiple_of(4)
}

/// Prepare `c (+)= a · wᵀ + bias` for `shape`. With `accumulate`, C's
/// previous contents are added (the residual `x += f(x)`, in place).
#[allow(clippy::too_many_arguments)]
pub fn linear(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: GemmShape,
    a: &wgpu::Buffer,
    w: &GpuWeight,
    bias: Option<&wgpu::Buffer>,
    c: &wgpu::Buffer,
    accumulate: bool,
) -> Result<Dispatch, EngineError> {
    linear_fused(ctx, label, shape, a, w, bias, c, accumulate, Prologue::None)
}

/// [`linear`] with `prologue` fused into the A-load: one launch where the
/// op that produced A took another. An error unless [`prologue_fits`].
#[allow(clippy::too_many_arguments)]
pub fn linear_fused(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: GemmShape,
    a: &wgpu::Buffer,
    w: &GpuWeight,
    bias: Option<&wgpu::Buffer>,
    c: &wgpu::Buffer,
    accumulate: bool,
    prologue: Prologue<'_>,
) -> Result<Dispatch, EngineError> {
    let out = Output::Rows { c, accumulate };
    prepare_linear(ctx, label.into(), shape, a, w, bias, out, prologue)
}

/// Token assembly fused into a GEMM's epilogue (`gemm.wgsl`, TOKENS): the
/// GEMM is image_proj over every feature cell, and the launch writes each
/// cell's row to its token row with `pos_embed` added, and token rows
/// `0..=history` (latent and proprio projections) from workgroups of its
/// own. The host side is `gpu::tokens::image_tokens`.
#[derive(Debug, Clone, Copy)]
pub struct TokenEpilogue<'a> {
    /// The token constants (`gpu::tokens::token_constants`).
    pub consts: &'a wgpu::Buffer,
    /// The step's inputs: z then the proprio history.
    pub inputs: &'a wgpu::Buffer,
    /// Latent size Z.
    pub latent: u32,
    /// Proprio width J+F.
    pub proprio: u32,
    /// Proprio history p.
    pub history: u32,
}

impl TokenEpilogue<'_> {
    /// Values of token rows `0..=history` at width `d`.
    fn head_values(&self, d: u32) -> u32 {
        (self.history + 1) * d
    }
}

/// Prepare the image_proj GEMM `shape` (M feature cells, N = K = the
/// widths) with token assembly in its epilogue ([`TokenEpilogue`]) into
/// the `[L1, N]` token rows at the start of `c` (`ldc`, `c_off` as in
/// `shape`): one launch for image_proj and the tokens. Always a tiled
/// kernel (one cell too).
#[allow(clippy::too_many_arguments)]
pub fn linear_tokens(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: GemmShape,
    a: &wgpu::Buffer,
    w: &GpuWeight,
    bias: Option<&wgpu::Buffer>,
    c: &wgpu::Buffer,
    tokens: TokenEpilogue<'_>,
) -> Result<Dispatch, EngineError> {
    let out = Output::Tokens { c, tokens };
    prepare_linear(ctx, label.into(), shape, a, w, bias, out, Prologue::None)
}

/// Where a GEMM's epilogue writes.
#[derive(Debug, Clone, Copy)]
enum Output<'a> {
    /// Row m of the product to row m of C (added to it with `accumulate`).
    Rows {
        c: &'a wgpu::Buffer,
        accumulate: bool,
    },
    /// Row m to its token row, with the token rows before the image's.
    Tokens {
        c: &'a wgpu::Buffer,
        tokens: TokenEpilogue<'a>,
    },
}

#[allow(clippy::too_many_arguments)]
fn prepare_linear(
    ctx: &mut GpuContext,
    label: String,
    shape: GemmShape,
    a: &wgpu::Buffer,
    w: &GpuWeight,
    bias: Option<&wgpu::Buffer>,
    out: Output<'_>,
    prologue: Prologue<'_>,
) -> Result<Dispatch, EngineError> {
    check_linear(&label, &shape, w, &prologue)?;
    let (c, accumulate, tokens) = match out {
        Output::Rows { c, accumulate } => (c, accumulate, None),
        Output::Tokens { c, tokens } => (c, false, Some(tokens)),
    };
    let plan = ctx.tile_plan();
    let v = if tokens.is_some() {
        tiled_variant(&shape, &plan)
    } else {
        variant(&shape, &plan)
    };
    let mut params = gemm_params(&shape);
    let (aux, side) = prologue_bindings(ctx, &prologue, &mut params);
    let (aux, tok_in) = match tokens {
        Some(t) => {
            params.tok_latent = t.latent;
            params.tok_proprio = t.proprio;
            params.tok_history = t.history;
            (t.consts.clone(), t.inputs.clone())
        }
        None => (aux, ctx.placeholder(false)),
    };
    let scratch = split_scratch(ctx, &label, v.tiling(), shape.m, shape.n, 1);
    let epilogue = Epilogue {
        bias: bias.is_some(),
        accumulate,
        token_rows: tokens.map_or(0, |t| t.head_values(shape.n)),
    };
    // The discrete plan takes a fused norm's statistics in two passes and
    // prefetches the next K tile into registers.
    let discrete = plan.across_workgroups;
    let (constants, workgroups) = if v.entry == "matvec" {
        matvec_launch(&shape, epilogue)
    } else {
        tiled_launch(&label, &shape, &v, epilogue, &prologue, discrete)?
    };
    let mut cost = gemm_cost(&shape, w, bias.is_some(), accumulate, &prologue);
    if let Some(t) = tokens {
        cost = cost + token_epilogue_cost(&shape, &t);
    }
    // An unused bias binding still needs a read-only buffer: the weight.
    let bias_buf = bias.unwrap_or(&w.buffer);
    let spec = LaunchSpec {
        entry: v.entry,
        dtype: w.dtype,
        constants: &constants,
        label,
        workgroups,
    };
    let buffers = [a, &w.buffer, bias_buf, c, &aux, &side, &scratch, &tok_in];
    let dims = LaunchShape::Tiled {
        m: shape.m,
        n: shape.n,
        k: shape.k,
        ds_k: 0,
    };
    Ok(Dispatch::new(ctx, spec, &params, &buffers)?
        .with_cost(cost)
        .with_shape(dims))
}

/// What token assembly adds to the GEMM's cost in [`linear_tokens`]: the
/// latent projection (`2·N·Z` and the bias), the proprio rows (their
/// normalisation `2·(J+F)`, `2·N·(J+F)` and the bias each) and `pos_embed`
/// on every token row; the inputs, both projections' weights and biases,
/// the proprio statistics, `pos_embed`, the cells' token rows and the
/// rows `0..=history` written.
fn token_epilogue_cost(shape: &GemmShape, t: &TokenEpilogue<'_>) -> Cost {
    let (d, cells) = (shape.n as f64, shape.m as f64);
    let (z, pw, hist) = (t.latent as f64, t.proprio as f64, t.history as f64);
    let l1 = 1.0 + hist + cells;
    let flops = (2.0 * z + 1.0) * d + hist * (2.0 * pw + (2.0 * pw + 1.0) * d) + l1 * d;
    let values =
        (z + hist * pw) + d * (z + pw) + (2.0 * d + 2.0 * pw) + l1 * d + cells + (1.0 + hist) * d;
    Cost::new(flops, values * F32_BYTES)
}

impl GemmVariant {
    /// The tiling of a tiled variant.
    pub fn tiling(&self) -> Tiling {
        Tiling {
            tile_m: self.tile_m,
            tile_n: self.tile_n,
            k_groups: self.k_groups,
            k_depth: self.k_depth,
            splits: self.splits,
        }
    }
}

/// The scratch buffer of a launch whose K is split over workgroups
/// (`t.splits > 1`): per-tile counters, zero at creation and left zero by
/// every dispatch, then the partial tiles ([`Tiling::split_scratch_words`]);
/// allocated once, here at plan time. A placeholder for any other launch.
pub fn split_scratch(
    ctx: &mut GpuContext,
    label: &str,
    t: Tiling,
    m: u32,
    n: u32,
    blocks: u32,
) -> wgpu::Buffer {
    let words = t.split_scratch_words(m, n, blocks);
    if words == 0 {
        return ctx.scratch_placeholder();
    }
    // wgpu zero-initialises new buffers: every counter starts at 0.
    ctx.storage(&format!("{label}.split_k"), (words * 4) as usize)
}

/// The caller's shapes checked ([`EngineError::Shape`], as the CPU ops
/// report them): W holds `N·K` values, and a fused prologue gets a shape
/// it takes ([`prologue_fits`]).
fn check_linear(
    label: &str,
    shape: &GemmShape,
    w: &GpuWeight,
    prologue: &Prologue<'_>,
) -> Result<(), EngineError> {
    let needed = (shape.n as usize) * (shape.k as usize);
    if w.len != needed {
        tracing::debug!("{label}: weight of {} values for {shape:?}", w.len);
        return Err(EngineError::shape("gemm", "weight values", needed, w.len));
    }
    if matches!(prologue, Prologue::None) || prologue_fits(shape) {
        return Ok(());
    }
    tracing::debug!("{label}: no fused A prologue for {shape:?}");
    let four = |v: u32| (v.next_multiple_of(4) as usize, v as usize);
    let (operand, (expected, actual)) = if shape.m <= 1 {
        (
            "rows, at least (a fused A prologue needs M > 1 and K, lda, a_off multiples of 4)",
            (2, shape.m as usize),
        )
    } else if !shape.k.is_multiple_of(4) {
        ("K (a fused A prologue needs multiples of 4)", four(shape.k))
    } else if !shape.lda.is_multiple_of(4) {
        (
            "lda (a fused A prologue needs multiples of 4)",
            four(shape.lda),
        )
    } else {
        (
            "a_off (a fused A prologue needs multiples of 4)",
            four(shape.a_off),
        )
    };
    Err(EngineError::shape("gemm", operand, expected, actual))
}

/// The prologue's parameters written into `params`, and the buffers bound
/// at its two bindings (its parameters, and where the conv prologue
/// stores A; placeholders where unused).
fn prologue_bindings(
    ctx: &mut GpuContext,
    prologue: &Prologue<'_>,
    params: &mut Params,
) -> (wgpu::Buffer, wgpu::Buffer) {
    let rw = ctx.placeholder(true);
    match *prologue {
        Prologue::None => (ctx.placeholder(false), rw),
        Prologue::Norm {
            params: gb,
            split,
            eps,
        } => {
            params.norm_split = split;
            params.norm_eps = eps;
            (gb.clone(), rw)
        }
        Prologue::Conv { wb, taps, map, u } => {
            params.conv_k = taps;
            params.l_rev = map.l_rev as u32;
            params.rev = map.reversed as u32;
            (wb.clone(), u.clone())
        }
    }
}

/// What the epilogue adds to the product, and the values of token rows
/// the launch computes besides (TOKENS; 0 without).
#[derive(Debug, Clone, Copy)]
struct Epilogue {
    bias: bool,
    accumulate: bool,
    token_rows: u32,
}

fn flag(b: bool) -> f64 {
    b as u8 as f64
}

type Launch = (Vec<(&'static str, f64)>, u32);

/// The matrix-vector kernel's constants and workgroups: 256 invocations,
/// 32 per output column.
fn matvec_launch(shape: &GemmShape, e: Epilogue) -> Launch {
    let (mv_wg, mv_t) = (256.0, 32.0);
    let per_wg = (mv_wg / mv_t) as u32;
    let constants = vec![
        ("MV_WG", mv_wg),
        ("MV_T", mv_t),
        ("HAS_BIAS", flag(e.bias)),
        ("ACCUMULATE", flag(e.accumulate)),
    ];
    (constants, shape.n.div_ceil(per_wg))
}

/// The tiled kernel's constants and workgroups for variant `v` (`discrete`:
/// the discrete plan's two-pass norm and, in `gemm_vec4` where the tile's
/// items fit, the register prefetch); an error where a fused norm's row
/// statistics do not fit the tile's memory.
fn tiled_launch(
    label: &str,
    shape: &GemmShape,
    v: &GemmVariant,
    e: Epilogue,
    prologue: &Prologue<'_>,
    discrete: bool,
) -> Result<Launch, EngineError> {
    let t = v.tiling();
    let norm = matches!(prologue, Prologue::Norm { .. });
    if norm && !t.fits_row_stats() {
        return Err(EngineError::Gpu(format!(
            "{label}: the row statistics of a {}x{} tile with {} k-groups do not fit its workgroup memory",
            t.tile_m, t.tile_n, t.k_groups
        )));
    }
    let tiles = t.tiles(shape.m, shape.n);
    let constants = vec![
        ("WG_X", (v.tile_n / COLS_PER_INVOCATION) as f64),
        ("WG_Y", (v.tile_m / ROWS_PER_INVOCATION) as f64),
        ("SK", v.k_groups as f64),
        ("BK", v.k_depth as f64),
        ("TILE_MEM", t.tile_mem_vec4s() as f64),
        ("SPLITS", t.splits as f64),
        (
            "PREFETCH",
            flag(discrete && v.entry == "gemm_vec4" && t.prefetch_fits()),
        ),
        ("CHECK_BOUNDS", flag(v.check_bounds)),
        ("HAS_BIAS", flag(e.bias)),
        ("ACCUMULATE", flag(e.accumulate)),
        ("NORM_A", flag(norm)),
        ("NORM_TWO_PASS", flag(norm && discrete)),
        ("CONV_A", flag(matches!(prologue, Prologue::Conv { .. }))),
        ("TOKENS", flag(e.token_rows > 0)),
    ];
    // TOKENS: workgroups past the tiles' compute the token rows 0..=p,
    // one value per invocation.
    let token_workgroups = e.token_rows.div_ceil(t.invocations());
    Ok((constants, tiles * t.splits + token_workgroups))
}

/// The work and minimum traffic of `c (+)= prologue(a) · wᵀ + bias`:
/// `2·M·N·K` for the product, `M·N` each for the bias and the accumulation,
/// plus the prologue's own (a norm per A element, a `taps`-tap conv and a
/// SiLU per A element); W once in its device dtype, A once, C written (and
/// read when accumulating), the prologue's parameters, and `u` where the
/// conv prologue stores it.
pub fn gemm_cost(
    shape: &GemmShape,
    w: &GpuWeight,
    bias: bool,
    accumulate: bool,
    prologue: &Prologue<'_>,
) -> Cost {
    let (m, n, k) = (shape.m as f64, shape.n as f64, shape.k as f64);
    let mut flops = 2.0 * m * n * k + (flag(bias) + flag(accumulate)) * m * n;
    let mut bytes = n * k * w.dtype.size() as f64
        + (m * k + m * n * (1.0 + flag(accumulate)) + n * flag(bias)) * F32_BYTES;
    match prologue {
        Prologue::None => {}
        Prologue::Norm { .. } => {
            flops += NORM_FLOPS_PER_ELEMENT * m * k;
            bytes += 4.0 * k * F32_BYTES;
        }
        Prologue::Conv { taps, .. } => {
            let taps = *taps as f64;
            flops += (2.0 * taps + SILU_FLOPS) * m * k;
            bytes += ((taps + 1.0) * k + m * k) * F32_BYTES;
        }
    }
    Cost::new(flops, bytes)
}

/// The kernel's parameters for `s`.
fn gemm_params(s: &GemmShape) -> Params {
    Params {
        m: s.m,
        n: s.n,
        k: s.k,
        lda: s.lda,
        ldc: s.ldc,
        a_off: s.a_off,
        c_off: s.c_off,
        norm_split: 0,
        norm_eps: 0.0,
        conv_k: 0,
        l_rev: 0,
        rev: 0,
        tok_latent: 0,
        tok_proprio: 0,
        tok_history: 0,
        _pad0: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::{
        BK, BK_DEEP, BK_MAX, MAX_K_GROUPS, MAX_SPLITS, TilePlan, Tiling, tile_rows, tiling,
    };

    fn portable(target: u32) -> TilePlan {
        TilePlan::portable(target)
    }

    #[test]
    fn tilings_keep_the_kernel_invariants_and_split_only_small_grids() {
        for (m, n, k, tm, tn, target) in [
            (131, 48, 1024, 32, 64, 256),
            (131, 2048, 512, 32, 64, 256),
            (1, 16, 16, 32, 64, 256),
            (300, 147, 300, 32, 32, 256),
            (20, 4608, 4608, 32, 64, 256),
            (3, 100, 100, 32, 64, 64),
            (19200, 64, 147, 64, 64, 256),
            (80, 512, 4608, 32, 64, 1),
            (131, 2048, 512, 48, 64, 1),
            (111, 2048, 512, 16, 64, 1),
            (80, 512, 512, 16, 32, 1),
        ] {
            for max_depth in [BK_MAX, BK] {
                let t = tiling(m, n, k, (tm, tn), &portable(target), max_depth);
                assert!(t.is_valid(), "{m}x{n}x{k}: {t:?}");
                assert!(t.fits_row_stats(), "{m}x{n}x{k}: {t:?}");
                assert!((1..=MAX_K_GROUPS).contains(&t.k_groups));
                assert!(t.k_depth <= max_depth, "{m}x{n}x{k}: {t:?}");
                let tiles = m.div_ceil(tm) * n.div_ceil(tn);
                if tiles >= target || k < 8 * BK {
                    assert_eq!(t.k_groups, 1, "{m}x{n}x{k}");
                    assert_eq!((t.tile_m, t.tile_n), (tm, tn));
                } else {
                    assert!(t.k_groups > 1, "{m}x{n}x{k}");
                }
            }
        }
        assert_eq!(
            tiling(131, 48, 1024, (32, 64), &portable(256), BK_MAX).k_groups,
            4
        );
        assert_eq!(
            tiling(131, 48, 160, (32, 64), &portable(256), BK_MAX).k_groups,
            2
        );
    }

    #[test]
    fn k_tiles_are_as_deep_as_the_workgroup_memory_allows() {
        // 32 deep unsplit up to 48x64 tiles; 64x64 tiles would need 17 KiB.
        for (tm, tn) in [(16, 32), (16, 64), (32, 64), (48, 64)] {
            let t = tiling(131, 2048, 512, (tm, tn), &portable(1), BK_MAX);
            assert_eq!(t.k_depth, 32, "{t:?}");
        }
        assert_eq!(
            tiling(19200, 64, 147, (64, 64), &portable(1), BK_MAX).k_depth,
            16
        );
        // Split-K: a round still covers 32 of K (2 x 16, 4 x 8).
        for k in [160, 1024] {
            let t = tiling(131, 48, k, (32, 64), &portable(256), BK_MAX);
            assert_eq!(t.k_depth * t.k_groups, 32, "{t:?}");
        }
        // A caller's cap (the vec4 conv's channel granularity) holds.
        assert_eq!(
            tiling(131, 2048, 512, (32, 64), &portable(1), BK).k_depth,
            16
        );
        // The portable limits are kept, and broken tilings are refused.
        let t = Tiling {
            tile_m: 64,
            tile_n: 64,
            k_groups: 1,
            k_depth: 32,
            splits: 1,
        };
        assert!(t.workgroup_bytes() > 16 * 1024 && !t.is_valid());
        let ragged = Tiling { tile_m: 24, ..t };
        assert!(!ragged.is_valid());
        let shallow = Tiling {
            tile_n: 16,
            k_depth: 32,
            ..t
        };
        assert!(!shallow.is_valid(), "16 A-load items per invocation");
        let none = Tiling { k_groups: 0, ..t };
        assert!(!none.is_valid());
        let no_split = Tiling { splits: 0, ..t };
        assert!(!no_split.fits(64 * 1024));
        // 64x64 tiles 32 deep fit a larger workgroup memory.
        assert!(t.fits(48 * 1024));
    }

    #[test]
    fn the_discrete_plan_sizes_tiles_from_the_memory_and_splits_small_grids_across_workgroups() {
        let plan = TilePlan::discrete(264, 48 * 1024);
        // (m, n, k, tile rows, tile columns): the paper step's launches
        for (m, n, k, tm, tn) in [
            (19200, 64, 147, 64, 64), // stem
            (4800, 64, 576, 64, 64),  // layer1
            (80, 512, 4608, 16, 64),  // layer4 conv2
            (131, 64, 1024, 48, 64),  // x_proj
            (131, 512, 1024, 48, 64), // out_proj
            (131, 2048, 512, 48, 64), // in_proj
            (111, 48, 16, 16, 64),    // K shorter than two rounds
            (20, 70, 517, 16, 64),
        ] {
            let t = tiling(m, n, k, (tm, tn), &plan, BK_DEEP);
            assert!(t.fits(plan.workgroup_bytes), "{m}x{n}x{k}: {t:?}");
            assert!(t.fits_row_stats(), "{m}x{n}x{k}: {t:?}");
            assert_eq!(t.k_groups, 1, "no k-groups: {t:?}");
            assert!([16, 32, 48, 64].contains(&t.tile_m), "{t:?}");
            assert!((1..=MAX_SPLITS).contains(&t.splits), "{t:?}");
            if t.tile_m >= 32 {
                assert!(t.prefetch_fits(), "the prefetch holds {t:?}");
            }
            let rounds = k.div_ceil(t.k_depth);
            // equal splits of whole rounds, none of them empty
            let per = rounds.div_ceil(t.splits);
            assert!((t.splits - 1) * per < rounds, "an empty split: {t:?}");
            if t.tiles(m, n) >= plan.target || rounds < 2 {
                assert_eq!(t.splits, 1, "{m}x{n}x{k}: {t:?}");
            } else {
                assert!(t.splits > 1, "{m}x{n}x{k}: a small grid splits: {t:?}");
            }
            // the scratch holds a counter per tile and every partial tile
            let words = t.split_scratch_words(m, n, 2);
            if t.splits > 1 {
                let tiles = t.tiles(m, n) as u64;
                assert!(
                    words >= tiles + 2 * tiles * t.splits as u64 * (t.tile_m * t.tile_n) as u64
                );
            } else {
                assert_eq!(words, 0);
            }
        }
        // Deeper than the portable 16 KiB allows: 64x64 at 64 deep fit
        // 48 KiB, and the stem's big grid is not split.
        let stem = tiling(19200, 64, 147, (64, 64), &plan, BK_DEEP);
        assert_eq!((stem.tile_m, stem.k_depth, stem.splits), (64, 64, 1));
        // layer1 keeps its 64-row tiles (4 warps each), split 3 ways.
        let l1 = tiling(4800, 64, 576, (64, 64), &plan, BK_DEEP);
        assert_eq!((l1.tile_m, l1.splits), (64, 3));
        // layer4's 80 rows: 48-row tiles (3 warps each), 72 rounds in 15
        // splits, rather than 16-row tiles of one warp.
        let l4 = tiling(80, 512, 4608, (16, 64), &plan, BK_DEEP);
        assert_eq!((l4.tile_m, l4.splits), (48, 15));
        // x_proj: 16 rounds, one each; out_proj: 24 tiles, 8 splits of 2.
        let xp = tiling(131, 64, 1024, (48, 64), &plan, BK_DEEP);
        assert_eq!((xp.tile_m, xp.splits), (48, 16));
        let op = tiling(131, 512, 1024, (48, 64), &plan, BK_DEEP);
        assert_eq!((op.tile_m, op.splits), (48, 8));
        // The prefetch registers hold a 16-row tile's B only up to 32 deep
        // (16 vec4s per invocation of its 32).
        let thin = |k_depth| Tiling {
            tile_m: 16,
            tile_n: 64,
            k_groups: 1,
            k_depth,
            splits: 1,
        };
        assert!(thin(32).prefetch_fits());
        assert!(!thin(64).prefetch_fits());
        // The portable 16 KiB keeps the discrete plan at 32 deep.
        let small = TilePlan::discrete(264, 16 * 1024);
        assert_eq!(
            tiling(131, 512, 1024, (48, 64), &small, BK_DEEP).k_depth,
            32
        );
    }

    #[test]
    fn tile_rows_pad_the_model_token_counts_least() {
        // (rows, tile): 80 and 111 tokens pad to 80 and 112 rows, 131 to 144.
        for (m, want) in [
            (80, 16),
            (111, 16),
            (131, 48),
            (1, 16),
            (96, 48),
            (1024, 64),
        ] {
            assert_eq!(tile_rows(m), want, "{m} rows");
            if m < 1024 {
                let padded = m.div_ceil(want) * want;
                for t in [16, 32, 48] {
                    assert!(padded <= m.div_ceil(t) * t, "{m} rows: {t} pads less");
                }
            }
        }
    }
}
