//! Host side of `kernels/gemm.wgsl`: `C (+)= A · Wᵀ + bias` with A row-major
//! activations and W a PyTorch `[N, K]` linear weight (the GPU twin of
//! `ops::gemm` / `ops::linear`).

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::pipeline::Kernel;

/// K-tile depth of the kernel.
pub const BK: u32 = 16;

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
    /// Tile rows (4 × workgroup height).
    pub tile_m: u32,
    /// Tile columns (4 × workgroup width).
    pub tile_n: u32,
    /// Whether bounds are checked (off only when the shape fits the tile).
    pub check_bounds: bool,
}

/// Pick the variant for `shape`: the matrix-vector kernel for one row, vec4
/// loads when K, lda and the A offset are multiples of 4, bounds checks off
/// when M, N and K are multiples of the tile.
pub fn variant(shape: &GemmShape) -> GemmVariant {
    if shape.m == 1 {
        return GemmVariant {
            entry: "matvec",
            tile_m: 1,
            tile_n: 8,
            check_bounds: true,
        };
    }
    let vec4 =
        shape.k.is_multiple_of(4) && shape.lda.is_multiple_of(4) && shape.a_off.is_multiple_of(4);
    // Short sequences (the Mamba layers' ~100 rows) get 32-row tiles so
    // that more workgroups share the work.
    let tile_m = if shape.m >= 1024 { 64 } else { 32 };
    let tile_n = 64;
    let check_bounds = !(shape.m.is_multiple_of(tile_m)
        && shape.n.is_multiple_of(tile_n)
        && shape.k.is_multiple_of(BK));
    GemmVariant {
        entry: if vec4 { "gemm_vec4" } else { "gemm_scalar" },
        tile_m,
        tile_n,
        check_bounds,
    }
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
    let label = label.into();
    if w.len != (shape.n as usize) * (shape.k as usize) {
        return Err(EngineError::Gpu(format!(
            "{label}: weight has {} values, shape needs {}x{}",
            w.len, shape.n, shape.k
        )));
    }
    let v = variant(&shape);
    let (constants, workgroups) = if v.entry == "matvec" {
        let mv_wg = 256.0;
        let mv_t = 32.0;
        let per_wg = (mv_wg / mv_t) as u32;
        (
            vec![
                ("MV_WG", mv_wg),
                ("MV_T", mv_t),
                ("HAS_BIAS", bias.is_some() as u8 as f64),
                ("ACCUMULATE", accumulate as u8 as f64),
            ],
            shape.n.div_ceil(per_wg),
        )
    } else {
        (
            vec![
                ("WG_X", (v.tile_n / 4) as f64),
                ("WG_Y", (v.tile_m / 4) as f64),
                ("CHECK_BOUNDS", v.check_bounds as u8 as f64),
                ("HAS_BIAS", bias.is_some() as u8 as f64),
                ("ACCUMULATE", accumulate as u8 as f64),
            ],
            shape.m.div_ceil(v.tile_m) * shape.n.div_ceil(v.tile_n),
        )
    };
    // An unused bias binding still needs a read-only buffer: the weight.
    let bias_buf = bias.unwrap_or(&w.buffer);
    Dispatch::new(
        ctx,
        LaunchSpec {
            kernel: Kernel::Gemm,
            entry: v.entry,
            dtype: w.dtype,
            constants: &constants,
            label,
            workgroups,
        },
        &shape,
        &[a, &w.buffer, bias_buf, c],
    )
}
