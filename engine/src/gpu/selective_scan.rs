//! Host side of `kernels/selective_scan.wgsl`: the Δ projection and its
//! softplus, discretisation, the recurrence, the D skip and the `silu(g)`
//! gate in one kernel (the GPU twin of `dt_proj` + `ops::activation::softplus`
//! + `ops::selective_scan` + `ops::gate`).

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::flip::IndexMap;
use autograsp_kernels::selective_scan::Params;

/// Time steps per chunk between the workgroup's reductions (fewer when
/// the chunk's workgroup arrays would not fit).
const TCH: u32 = 16;
/// Workgroup memory the scan may use (the portable minimum).
const SHARED_BYTES: u32 = 16 << 10;

/// Sizes of one scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanShape {
    /// Sequence length L.
    pub len: usize,
    /// Channels (d_inner).
    pub d_inner: usize,
    /// State size N.
    pub n_state: usize,
    /// Rank R of Δ (offset of B within a row of `dbc`).
    pub dt_rank: usize,
}

/// The buffers a scan reads and writes.
#[derive(Debug, Clone, Copy)]
pub struct ScanBuffers<'a> {
    /// in_proj output `[L, 2*d_inner]` (the gate is its second half).
    pub xz: &'a wgpu::Buffer,
    /// conv1d + SiLU output `[L, d_inner]`.
    pub u: &'a wgpu::Buffer,
    /// `dt_proj.weight [d_inner, R]` (F32 or F16).
    pub dt_w: &'a GpuWeight,
    /// x_proj output `[L, R + 2N]`: dr, B, C.
    pub dbc: &'a wgpu::Buffer,
    /// `[A_log (d_inner*N) | D (d_inner) | dt_proj.bias (d_inner)]`.
    pub a_log_d: &'a wgpu::Buffer,
    /// Gated output `[L, d_inner]`.
    pub out: &'a wgpu::Buffer,
}

/// Invocations per workgroup for state size `n`: a multiple of `n`, 64 or
/// more where possible, within the 256-invocation limit.
fn workgroup(n: usize) -> Result<u32, EngineError> {
    if n == 0 || n > 256 {
        return Err(EngineError::Gpu(format!(
            "selective scan: d_state = {n} is outside 1..=256"
        )));
    }
    let n = n as u32;
    Ok(n * (64 / n).max(1))
}

/// Prepare the fused scan of `shape` with the order given by `map`.
pub fn selective_scan(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: ScanShape,
    map: IndexMap,
    b: ScanBuffers<'_>,
) -> Result<Dispatch, EngineError> {
    let wg = workgroup(shape.n_state)?;
    let n = shape.n_state as u32;
    let per_wg = wg / n;
    let r = shape.dt_rank as u32;
    if b.dt_w.len != shape.d_inner * shape.dt_rank {
        return Err(EngineError::Gpu(format!(
            "selective scan: dt_proj weight has {} values, needs {}x{}",
            b.dt_w.len, shape.d_inner, shape.dt_rank
        )));
    }
    // Per step: s·C of every invocation, Δ and Δ·u per channel, B, C, dr.
    let per_step = (wg + 2 * per_wg + 2 * n + r) * 4;
    let tch = TCH.min(SHARED_BYTES / per_step).max(1);
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: b.dt_w.dtype,
            constants: &[
                ("WG", wg as f64),
                ("N_STATE", n as f64),
                ("DT_RANK", r as f64),
                ("TCH", tch as f64),
            ],
            label: label.into(),
            workgroups: (shape.d_inner as u32).div_ceil(per_wg),
        },
        &Params {
            len: shape.len as u32,
            d_inner: shape.d_inner as u32,
            n_state: shape.n_state as u32,
            dt_rank: shape.dt_rank as u32,
            ld_xz: 2 * shape.d_inner as u32,
            ld_dbc: (shape.dt_rank + 2 * shape.n_state) as u32,
            l_rev: map.l_rev as u32,
            rev: map.reversed as u32,
        },
        &[b.xz, b.u, &b.dt_w.buffer, b.dbc, b.a_log_d, b.out],
    )
}
