//! Host side of `kernels/conv2d.wgsl`: HWC convolution as an implicit GEMM
//! with inference BatchNorm, optional residual and optional ReLU fused (the
//! GPU twin of `ops::conv2d`), plus the weight repacking it needs.

use autograsp_loaders::plan::{POOL_WINDOW, window_out_size};
use autograsp_loaders::{ConvBn, DType};

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchShape, LaunchSpec};
use crate::gpu::gemm::{
    BK, COLS_PER_INVOCATION, ROWS_PER_INVOCATION, TilePlan, Tiling, split_scratch, tile_rows,
    tiling,
};
use crate::gpu::profile::{Cost, F32_BYTES};
use autograsp_kernels::conv2d::Params;

/// Input size and convolution geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dShape {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes).
    pub pad: usize,
}

impl Conv2dShape {
    /// Output rows ([`window_out_size`]; 0 where the window does not fit).
    pub fn ho(&self) -> usize {
        window_out_size(self.h, self.kernel, self.stride, self.pad).unwrap_or(0)
    }

    /// Output columns ([`window_out_size`]; 0 where the window does not
    /// fit).
    pub fn wo(&self) -> usize {
        window_out_size(self.w, self.kernel, self.stride, self.pad).unwrap_or(0)
    }

    /// Output values, `ho*wo*cout`.
    pub fn out_len(&self) -> usize {
        self.ho() * self.wo() * self.cout
    }
}

/// A convolution's weights on the device: the raw weight repacked to
/// `[Cout, kh, kw, Cin]` in its stored dtype, and `[scale | bias]` of the
/// folded BatchNorm in F32.
#[derive(Debug)]
pub struct GpuConv {
    /// Geometry of the weight (input size filled in per use).
    pub cout: usize,
    /// Input channels.
    pub cin: usize,
    /// Kernel size.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Padding.
    pub pad: usize,
    /// Repacked weight.
    pub weight: GpuWeight,
    /// `[scale (Cout) | bias (Cout)]`.
    pub scale_bias: wgpu::Buffer,
}

/// Repack PyTorch's `[Cout, Cin, kh, kw]` into `[Cout, kh, kw, Cin]`, the
/// order of the implicit GEMM's K index on HWC input.
pub fn repack_ohwi(weight: &[f32], cout: usize, cin: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0.0; weight.len()];
    for o in 0..cout {
        for i in 0..cin {
            for y in 0..k {
                for x in 0..k {
                    out[((o * k + y) * k + x) * cin + i] = weight[((o * cin + i) * k + y) * k + x];
                }
            }
        }
    }
    out
}

impl GpuConv {
    /// Upload one conv + BN (raw weight in its stored dtype, BN as
    /// scale and bias applied in the epilogue).
    pub fn upload(ctx: &mut GpuContext, label: &str, conv: &ConvBn) -> Self {
        let packed = repack_ohwi(&conv.weight.data, conv.cout, conv.cin, conv.kernel);
        let weight = ctx.upload_weight(label, &packed, conv.weight.dtype == DType::F16);
        let sb: Vec<f32> = conv.scale.iter().chain(&conv.bias).copied().collect();
        let scale_bias = ctx.upload_f32(&format!("{label}.scale_bias"), &sb);
        Self {
            cout: conv.cout,
            cin: conv.cin,
            kernel: conv.kernel,
            stride: conv.stride,
            pad: conv.pad,
            weight,
            scale_bias,
        }
    }

    /// The geometry on an `h×w` input.
    pub fn shape(&self, h: usize, w: usize) -> Conv2dShape {
        Conv2dShape {
            h,
            w,
            cin: self.cin,
            cout: self.cout,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
        }
    }
}

/// Prepare `out = [relu](conv(x)·scale + bias [+ residual])` on an `h×w`
/// HWC input.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    conv: &GpuConv,
    h: usize,
    w: usize,
    x: &wgpu::Buffer,
    residual: Option<&wgpu::Buffer>,
    relu: bool,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let entry = if conv.cin.is_multiple_of(BK as usize) {
        "conv_vec4"
    } else {
        "conv_scalar"
    };
    let reads = Reads::plain(x, residual);
    prepare(ctx, label.into(), conv, h, w, reads, entry, None, relu, out)
}

/// A map that a convolution reads as its max pool ([`POOL_WINDOW`]: 3×3,
/// stride 2, padding 1 whose cells never win), the pool taken as the
/// values are read, so it needs no launch of its own (the twin of
/// `ops::maxpool` then the read).
#[derive(Debug, Clone, Copy)]
pub struct PooledMap<'a> {
    /// The map before the pool (HWC).
    pub map: &'a wgpu::Buffer,
    /// Its rows.
    pub h: usize,
    /// Its columns.
    pub w: usize,
}

/// What a convolution reads as its input or its residual.
#[derive(Debug, Clone, Copy)]
pub enum ConvRead<'a> {
    /// A map as it is.
    Map(&'a wgpu::Buffer),
    /// The max pool of a map, taken as it is read.
    Pooled(PooledMap<'a>),
}

impl<'a> ConvRead<'a> {
    fn buffer(&self) -> &'a wgpu::Buffer {
        match *self {
            ConvRead::Map(b) => b,
            ConvRead::Pooled(p) => p.map,
        }
    }

    fn pooled(&self) -> Option<PooledMap<'a>> {
        match *self {
            ConvRead::Map(_) => None,
            ConvRead::Pooled(p) => Some(p),
        }
    }
}

/// Whether [`conv2d_pooled`] takes `conv` on an `h×w` input with these
/// reads: a pooled input needs the vec4 kernel (input channels a multiple
/// of 16) and pools to `h×w`; a pooled residual pools to the output's size;
/// both pooled, the same map size before the pool.
pub fn pooled_reads_fit(
    conv: &GpuConv,
    (h, w): (usize, usize),
    x: Option<(usize, usize)>,
    residual: Option<(usize, usize)>,
) -> bool {
    pool_misfit(conv, (h, w), x, residual).is_none()
}

/// The first condition of [`pooled_reads_fit`] that fails, as an
/// [`EngineError::Shape`] operand with what it needs and what it got
/// (`x`, `residual`: the sizes before the pool of the pooled reads).
fn pool_misfit(
    conv: &GpuConv,
    (h, w): (usize, usize),
    x: Option<(usize, usize)>,
    residual: Option<(usize, usize)>,
) -> Option<(&'static str, usize, usize)> {
    let s = conv.shape(h, w);
    let pooled = |(ph, pw): (usize, usize)| POOL_WINDOW.out_hw(ph, pw).unwrap_or((0, 0));
    let mut checks = Vec::new();
    if let Some(pre) = x {
        let bk = BK as usize;
        let (ph, pw) = pooled(pre);
        checks.extend([
            (
                "input channels of a pooled read (a multiple of 16)",
                conv.cin.next_multiple_of(bk),
                conv.cin,
            ),
            ("pooled input rows", h, ph),
            ("pooled input columns", w, pw),
        ]);
    }
    if let Some(pre) = residual {
        let (ph, pw) = pooled(pre);
        checks.extend([
            ("pooled residual rows", s.ho(), ph),
            ("pooled residual columns", s.wo(), pw),
        ]);
    }
    if let (Some(a), Some(b)) = (x, residual) {
        checks.extend([
            ("rows before the pool (input and residual)", a.0, b.0),
            ("columns before the pool (input and residual)", a.1, b.1),
        ]);
    }
    checks.into_iter().find(|&(_, want, got)| want != got)
}

/// Prepare `out = [relu](conv(x)·scale + bias [+ residual])` on an `h×w`
/// input where `x` and the residual may each be read through the max pool
/// of a map ([`ConvRead::Pooled`]: the discrete plan's layer1.0 reads the
/// stem's output so, with no max-pool launch). An error unless
/// [`pooled_reads_fit`].
#[allow(clippy::too_many_arguments)]
pub fn conv2d_pooled(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    conv: &GpuConv,
    h: usize,
    w: usize,
    x: ConvRead<'_>,
    residual: Option<ConvRead<'_>>,
    relu: bool,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let label = label.into();
    let pre = |r: &ConvRead<'_>| r.pooled().map(|p| (p.h, p.w));
    let (xp, rp) = (pre(&x), residual.as_ref().and_then(pre));
    if let Some((operand, want, got)) = pool_misfit(conv, (h, w), xp, rp) {
        tracing::debug!("{label}: the max pool cannot fold into this convolution's reads");
        return Err(EngineError::shape("conv2d+maxpool", operand, want, got));
    }
    let entry = if conv.cin.is_multiple_of(BK as usize) {
        "conv_vec4"
    } else {
        "conv_scalar"
    };
    let reads = Reads {
        x: x.buffer(),
        pool_x: xp.is_some(),
        residual: residual.as_ref().map(ConvRead::buffer),
        pool_res: rp.is_some(),
        pool: xp.or(rp).unwrap_or((0, 0)),
    };
    prepare(ctx, label, conv, h, w, reads, entry, None, relu, out)
}

/// The input and residual buffers of a launch, and whether each is read
/// through the max pool of a map of `pool` (rows, columns) before it.
#[derive(Debug, Clone, Copy)]
struct Reads<'a> {
    x: &'a wgpu::Buffer,
    pool_x: bool,
    residual: Option<&'a wgpu::Buffer>,
    pool_res: bool,
    pool: (usize, usize),
}

impl<'a> Reads<'a> {
    fn plain(x: &'a wgpu::Buffer, residual: Option<&'a wgpu::Buffer>) -> Self {
        Self {
            x,
            pool_x: false,
            residual,
            pool_res: false,
            pool: (0, 0),
        }
    }
}

/// A residual block's downsample fused into its conv2: the 1×1 convolution
/// of the block input and the `[scale2 | bias2 | scale_ds | bias_ds]` the
/// fused epilogue reads.
#[derive(Debug)]
pub struct FusedDownsample<'a> {
    /// The downsample convolution (1×1, no padding).
    pub conv: &'a GpuConv,
    /// `[conv2 scale | conv2 bias | downsample scale | downsample bias]`,
    /// see [`block_scale_bias`].
    pub scale_bias: &'a wgpu::Buffer,
    /// The block input (HWC).
    pub x: &'a wgpu::Buffer,
    /// Block input rows.
    pub h: usize,
    /// Block input columns.
    pub w: usize,
}

/// Upload `[conv2 scale | conv2 bias | downsample scale | downsample bias]`
/// for [`conv2d_downsampled`].
pub fn block_scale_bias(
    ctx: &mut GpuContext,
    label: &str,
    conv2: &ConvBn,
    ds: &ConvBn,
) -> wgpu::Buffer {
    let v: Vec<f32> = [&conv2.scale, &conv2.bias, &ds.scale, &ds.bias]
        .iter()
        .flat_map(|p| p.iter().copied())
        .collect();
    ctx.upload_f32(label, &v)
}

/// Whether [`conv2d_downsampled`] takes `conv2` on an `h×w` input with
/// downsample `ds` on an `ds_h×ds_w` block input: both run the vec4 path
/// (channels multiples of 16), the downsample is 1×1 without padding, its
/// weights have conv2's device dtype and its output conv2's size and
/// channels.
pub fn downsample_fits(
    conv2: &GpuConv,
    (h, w): (usize, usize),
    ds: &GpuConv,
    (ds_h, ds_w): (usize, usize),
) -> bool {
    downsample_misfit(conv2, (h, w), ds, (ds_h, ds_w)).is_none()
}

/// The first condition of [`downsample_fits`] that fails, as an
/// [`EngineError::Shape`] operand with what it needs and what it got.
fn downsample_misfit(
    conv2: &GpuConv,
    (h, w): (usize, usize),
    ds: &GpuConv,
    (ds_h, ds_w): (usize, usize),
) -> Option<(&'static str, usize, usize)> {
    let (s, d) = (conv2.shape(h, w), ds.shape(ds_h, ds_w));
    let bk = BK as usize;
    [
        (
            "conv2 input channels (a multiple of 16)",
            conv2.cin.next_multiple_of(bk),
            conv2.cin,
        ),
        (
            "downsample input channels (a multiple of 16)",
            ds.cin.next_multiple_of(bk),
            ds.cin,
        ),
        ("downsample kernel", 1, ds.kernel),
        ("downsample padding", 0, ds.pad),
        ("downsample output channels", conv2.cout, ds.cout),
        (
            "downsample weight bytes per value",
            conv2.weight.dtype.size(),
            ds.weight.dtype.size(),
        ),
        ("downsample output rows", s.ho(), d.ho()),
        ("downsample output columns", s.wo(), d.wo()),
    ]
    .into_iter()
    .find(|&(_, want, got)| want != got)
}

/// Prepare `out = [relu](conv2(x)·scale2 + bias2 + ds(block)·scale_ds +
/// bias_ds)`: a residual block's conv2 with its downsample shortcut
/// computed in the same launch (the twin of `ops::conv2d` of the
/// downsample, then of conv2 with that residual). An error unless
/// [`downsample_fits`].
#[allow(clippy::too_many_arguments)]
pub fn conv2d_downsampled(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    conv2: &GpuConv,
    h: usize,
    w: usize,
    x: &wgpu::Buffer,
    ds: FusedDownsample<'_>,
    relu: bool,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let label = label.into();
    if let Some((operand, want, got)) = downsample_misfit(conv2, (h, w), ds.conv, (ds.h, ds.w)) {
        tracing::debug!("{label}: the downsample cannot fuse into conv2");
        return Err(EngineError::shape("conv2d+downsample", operand, want, got));
    }
    let reads = Reads::plain(x, None);
    prepare(
        ctx,
        label,
        conv2,
        h,
        w,
        reads,
        "conv_vec4",
        Some(ds),
        relu,
        out,
    )
}

/// Prepare `out = [relu](conv(image_norm(frame))·scale + bias)`: the stem on
/// the `h×w` RGB8 frame (bytes packed four to a little-endian u32, as
/// `image_norm::pack_bytes`), the ImageNet normalisation fused into the
/// A-load (the twin of `ops::image_norm` then `ops::conv2d`). An error
/// unless the convolution takes 3 input channels.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_rgb8(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    conv: &GpuConv,
    h: usize,
    w: usize,
    frame: &wgpu::Buffer,
    relu: bool,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let label = label.into();
    if conv.cin != 3 {
        return Err(EngineError::shape(
            "conv2d_rgb8",
            "input channels (an RGB8 frame has 3 channels)",
            3,
            conv.cin,
        ));
    }
    let reads = Reads::plain(frame, None);
    prepare(ctx, label, conv, h, w, reads, "conv_rgb8", None, relu, out)
}

#[allow(clippy::too_many_arguments)]
fn prepare(
    ctx: &mut GpuContext,
    label: String,
    conv: &GpuConv,
    h: usize,
    w: usize,
    reads: Reads<'_>,
    entry: &'static str,
    ds: Option<FusedDownsample<'_>>,
    relu: bool,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let (x, residual) = (reads.x, reads.residual);
    let s = conv.shape(h, w);
    let m = (s.ho() * s.wo()) as u32;
    let kdim = (s.kernel * s.kernel * s.cin) as u32;
    // The vec4 kernel's K tiles must lie in one input pixel (and in the
    // downsample's input channels): the deepest tile dividing them.
    let ds_cin = ds.as_ref().map_or(0, |d| d.conv.cin);
    let plan = ctx.tile_plan();
    let max_depth = if entry != "conv_vec4" {
        plan.max_depth()
    } else {
        vec4_depth(conv.cin, ds_cin, plan.max_depth())
    };
    let t = conv_tiling(&s, &plan, max_depth);
    let check = !(m.is_multiple_of(t.tile_m)
        && (s.cout as u32).is_multiple_of(t.tile_n)
        && kdim.is_multiple_of(t.k_depth));
    if entry == "conv_vec4" && !(s.cin as u32).is_multiple_of(t.k_depth) {
        return Err(EngineError::Gpu(format!(
            "{label}: the vec4 kernel needs input channels in whole K tiles of {}",
            t.k_depth
        )));
    }
    let tiles = t.tiles(m, s.cout as u32);
    let mut params = conv_params(&s, ds.as_ref());
    if reads.pool_x || reads.pool_res {
        params.pool_h = reads.pool.0 as u32;
        params.pool_w = reads.pool.1 as u32;
    }
    let blocks = 1 + ds.is_some() as u32;
    let scratch = split_scratch(ctx, &label, t, m, s.cout as u32, blocks);
    let flag = |b: bool| b as u8 as f64;
    let constants = [
        ("WG_X", (t.tile_n / COLS_PER_INVOCATION) as f64),
        ("WG_Y", (t.tile_m / ROWS_PER_INVOCATION) as f64),
        ("SK", t.k_groups as f64),
        ("BK", t.k_depth as f64),
        ("TILE_MEM", t.tile_mem_vec4s() as f64),
        ("SPLITS", t.splits as f64),
        // the discrete plan's register prefetch (vec4 kernel only)
        (
            "PREFETCH",
            flag(plan.across_workgroups && entry == "conv_vec4" && t.prefetch_fits()),
        ),
        ("CHECK_BOUNDS", flag(check)),
        ("HAS_RES", flag(residual.is_some())),
        ("HAS_DS", flag(ds.is_some())),
        ("RELU", flag(relu)),
        ("POOL_A", flag(reads.pool_x)),
        ("POOL_RES", flag(reads.pool_res)),
    ];
    let mut cost = conv_cost(&s, conv, entry, residual.is_some(), ds.as_ref(), relu);
    if reads.pool_x || reads.pool_res {
        cost = cost + pool_read_cost(&s, reads);
    }
    let res = residual.unwrap_or(&conv.scale_bias);
    let ro = ctx.placeholder(false);
    let (sb, ds_x, ds_w) = match &ds {
        Some(d) => (d.scale_bias, d.x, &d.conv.weight.buffer),
        None => (&conv.scale_bias, &ro, &ro),
    };
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry,
            dtype: conv.weight.dtype,
            constants: &constants,
            label,
            workgroups: tiles * t.splits,
        },
        &params,
        &[x, &conv.weight.buffer, sb, res, out, ds_x, ds_w, &scratch],
    )
    .map(|d| {
        d.with_cost(cost).with_shape(LaunchShape::Tiled {
            m,
            n: s.cout as u32,
            k: kdim,
            ds_k: ds_cin as u32,
        })
    })
}

/// The kernel's parameters for convolution `s` (and a fused downsample).
fn conv_params(s: &Conv2dShape, ds: Option<&FusedDownsample<'_>>) -> Params {
    Params {
        h: s.h as u32,
        w: s.w as u32,
        cin: s.cin as u32,
        ho: s.ho() as u32,
        wo: s.wo() as u32,
        cout: s.cout as u32,
        kw: s.kernel as u32,
        stride: s.stride as u32,
        pad: s.pad as u32,
        m: (s.ho() * s.wo()) as u32,
        kdim: (s.kernel * s.kernel * s.cin) as u32,
        ds_h: ds.map_or(0, |d| d.h as u32),
        ds_w: ds.map_or(0, |d| d.w as u32),
        ds_cin: ds.map_or(0, |d| d.conv.cin as u32),
        ds_stride: ds.map_or(1, |d| d.conv.stride as u32),
        pool_h: 0,
        pool_w: 0,
        pool_k: POOL_WINDOW.kernel as u32,
        pool_stride: POOL_WINDOW.stride as u32,
        pool_pad: POOL_WINDOW.pad as u32,
    }
}

/// What the pooled reads add to a convolution's [`conv_cost`]: the
/// comparisons of every pooled value read (`k² − 1` each: an A element per
/// row and K index, a residual per output), and for the input the map
/// before the pool read in place of the pooled one.
fn pool_read_cost(s: &Conv2dShape, reads: Reads<'_>) -> Cost {
    let cmp = (POOL_WINDOW.kernel * POOL_WINDOW.kernel - 1) as f64;
    let m = (s.ho() * s.wo()) as f64;
    let kdim = (s.kernel * s.kernel * s.cin) as f64;
    let mut flops = 0.0;
    let mut bytes = 0.0;
    let pre = (reads.pool.0 * reads.pool.1) as f64;
    if reads.pool_x {
        flops += cmp * m * kdim;
        bytes += (pre - (s.h * s.w) as f64) * s.cin as f64 * F32_BYTES;
    }
    if reads.pool_res {
        flops += cmp * m * s.cout as f64;
        bytes += (pre - m) * s.cout as f64 * F32_BYTES;
    }
    Cost::new(flops, bytes)
}

/// The work and minimum traffic of one convolution launch (an implicit
/// GEMM of `M = ho·wo`, `N = cout`, `K = k²·cin`): `2·M·N·K`, then `2·M·N`
/// for the BatchNorm, `M·N` each for a residual and the ReLU; the fused
/// downsample adds its own product and BatchNorm and the RGB8 stem two
/// operations per frame value. The weights once in their device dtype, the
/// input once (bytes for the RGB8 frame), the scale/bias, the output, the
/// residual, and the downsample's weights and block input.
fn conv_cost(
    s: &Conv2dShape,
    conv: &GpuConv,
    entry: &str,
    residual: bool,
    ds: Option<&FusedDownsample<'_>>,
    relu: bool,
) -> Cost {
    let m = (s.ho() * s.wo()) as f64;
    let n = s.cout as f64;
    let kdim = (s.kernel * s.kernel * s.cin) as f64;
    let input = (s.h * s.w * s.cin) as f64;
    let wsize = conv.weight.dtype.size() as f64;
    let flag = |b: bool| b as u8 as f64;
    let mut flops = 2.0 * m * n * kdim + (2.0 + flag(residual) + flag(relu)) * m * n;
    let mut bytes = n * kdim * wsize + (2.0 * n + m * n * (1.0 + flag(residual))) * F32_BYTES;
    if entry == "conv_rgb8" {
        flops += 2.0 * input;
        bytes += input;
    } else {
        bytes += input * F32_BYTES;
    }
    if let Some(d) = ds {
        let dk = d.conv.cin as f64;
        flops += 2.0 * m * n * dk + 2.0 * m * n;
        bytes += n * dk * wsize + (2.0 * n + (d.h * d.w * d.conv.cin) as f64) * F32_BYTES;
    }
    Cost::new(flops, bytes)
}

/// The deepest K tile of at most `max_depth` the vec4 kernel can take for
/// `cin` input channels (and a fused downsample's `ds_cin`, 0 without):
/// one that divides them, so that a K tile lies in one input pixel; at
/// least [`BK`] (the vec4 kernel needs channels in multiples of it).
pub fn vec4_depth(cin: usize, ds_cin: usize, max_depth: u32) -> u32 {
    let mut d = max_depth.max(BK);
    while d > BK && !(cin.is_multiple_of(d as usize) && ds_cin.is_multiple_of(d as usize)) {
        d /= 2;
    }
    d
}

/// The tiling of convolution `s` under `plan` with K tiles at most
/// `max_depth` deep ([`tile_rows`]: 64-row tiles for large images, the
/// least padding otherwise; 32-column tiles for narrow outputs).
pub fn conv_tiling(s: &Conv2dShape, plan: &TilePlan, max_depth: u32) -> Tiling {
    let m = (s.ho() * s.wo()) as u32;
    let kdim = (s.kernel * s.kernel * s.cin) as u32;
    let tile_n: u32 = if s.cout >= 64 { 64 } else { 32 };
    tiling(
        m,
        s.cout as u32,
        kdim,
        (tile_rows(m), tile_n),
        plan,
        max_depth,
    )
}
