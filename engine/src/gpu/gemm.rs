//! Host side of `kernels/gemm.wgsl`: `C (+)= A · Wᵀ + bias` with A row-major
//! activations and W a PyTorch `[N, K]` linear weight (the GPU twin of
//! `ops::gemm` / `ops::linear`).

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use autograsp_kernels::gemm::Params;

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
    // An unused bias binding still needs a read-only buffer: the weight.
    let bias_buf = bias.unwrap_or(&w.buffer);
    let flag = |b: bool| b as u8 as f64;
    if v.entry == "matvec" {
        let (mv_wg, mv_t) = (256.0, 32.0);
        let per_wg = (mv_wg / mv_t) as u32;
        return Dispatch::new(
            ctx,
            LaunchSpec {
                entry: v.entry,
                dtype: w.dtype,
                constants: &[
                    ("MV_WG", mv_wg),
                    ("MV_T", mv_t),
                    ("HAS_BIAS", flag(bias.is_some())),
                    ("ACCUMULATE", flag(accumulate)),
                ],
                label,
                workgroups: shape.n.div_ceil(per_wg),
            },
            &gemm_params(&shape, shape.k.max(1), 1, 1),
            &[a, &w.buffer, bias_buf, c],
        );
    }
    let tiles = shape.m.div_ceil(v.tile_m) * shape.n.div_ceil(v.tile_n);
    let (k_chunk, splits) = split_k(tiles, shape.k, ctx.split_k_target());
    let params = gemm_params(&shape, k_chunk, tiles, splits);
    let constants = [
        ("WG_X", (v.tile_n / 4) as f64),
        ("WG_Y", (v.tile_m / 4) as f64),
        ("CHECK_BOUNDS", flag(v.check_bounds)),
        ("HAS_BIAS", flag(bias.is_some())),
        ("ACCUMULATE", flag(accumulate)),
        ("SPLIT", flag(splits > 1)),
    ];
    if splits == 1 {
        return Dispatch::new(
            ctx,
            LaunchSpec {
                entry: v.entry,
                dtype: w.dtype,
                constants: &constants,
                label,
                workgroups: tiles,
            },
            &params,
            &[a, &w.buffer, bias_buf, c],
        );
    }
    let partials = ctx.split_k_scratch((splits * shape.m * shape.n) as usize);
    let first = Dispatch::new(
        ctx,
        LaunchSpec {
            entry: v.entry,
            dtype: w.dtype,
            constants: &constants,
            label: format!("{label}.split{splits}"),
            workgroups: tiles * splits,
        },
        &params,
        &[a, &w.buffer, bias_buf, &partials],
    )?;
    let reduce = Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "splitk_reduce",
            dtype: w.dtype,
            constants: &[
                ("MV_WG", 256.0),
                ("HAS_BIAS", flag(bias.is_some())),
                ("ACCUMULATE", flag(accumulate)),
            ],
            label: format!("{label}.reduce"),
            workgroups: (shape.m * shape.n).div_ceil(256),
        },
        &params,
        &[&partials, &w.buffer, bias_buf, c],
    )?;
    let mut d = first.followed_by(reduce);
    d.label = label;
    Ok(d)
}

/// The kernel's parameters for `s` split `splits` ways over `k_chunk`.
fn gemm_params(s: &GemmShape, k_chunk: u32, tiles: u32, splits: u32) -> Params {
    Params {
        m: s.m,
        n: s.n,
        k: s.k,
        lda: s.lda,
        ldc: s.ldc,
        a_off: s.a_off,
        c_off: s.c_off,
        k_chunk,
        tiles,
        splits,
        _pad0: 0,
        _pad1: 0,
    }
}

/// Split-K for an output of `tiles` tiles over `k`: the K range per split
/// (a multiple of [`BK`]) and the number of splits, so that about `target`
/// workgroups run, each over at least 8 K tiles, at most 16 splits.
pub fn split_k(tiles: u32, k: u32, target: u32) -> (u32, u32) {
    let k = k.max(1);
    let want = if tiles >= target {
        1
    } else {
        target.div_ceil(tiles.max(1))
    };
    let by_k = (k / (8 * BK)).max(1);
    let splits = want.min(by_k).clamp(1, 16);
    let chunk = k.div_ceil(splits).div_ceil(BK) * BK;
    (chunk, k.div_ceil(chunk))
}

#[cfg(test)]
mod tests {
    use super::{BK, split_k};

    #[test]
    fn split_k_covers_k_in_tile_multiples() {
        for (tiles, k, target) in [
            (5, 1024, 256),
            (1, 16, 256),
            (300, 147, 256),
            (24, 4608, 256),
            (3, 100, 64),
        ] {
            let (chunk, splits) = split_k(tiles, k, target);
            assert!(chunk % BK == 0 && chunk * splits >= k && chunk * (splits - 1) < k);
            assert!((1..=16).contains(&splits));
            if tiles >= target {
                assert_eq!(splits, 1);
            }
        }
        assert_eq!(split_k(5, 1024, 256).1, 8);
    }
}
