//! Host side of `kernels/conv1d.wgsl`: the Mamba layer's causal depthwise
//! conv1d + SiLU over logical time (the GPU twin of `ops::conv1d`).

use crate::error::EngineError;
use crate::gpu::context::{DeviceDType, GpuContext};
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::flip::IndexMap;
use crate::gpu::pipeline::Kernel;

const WG: u32 = 256;

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    d_inner: u32,
    k: u32,
    ld: u32,
    l_rev: u32,
    rev: u32,
    pad: [u32; 2],
}

/// Prepare `u = silu(conv1d(xi))` where xi is the first `d_inner` columns
/// of `xz` (row stride `ld`), `wb` is `[weight (d_inner*K) | bias]`.
#[allow(clippy::too_many_arguments)]
pub fn conv1d_silu(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    len: usize,
    d_inner: usize,
    k: usize,
    ld: usize,
    map: IndexMap,
    xz: &wgpu::Buffer,
    wb: &wgpu::Buffer,
    u: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    Dispatch::new(
        ctx,
        LaunchSpec {
            kernel: Kernel::Conv1d,
            entry: "main",
            dtype: DeviceDType::F32,
            constants: &[("WG", WG as f64)],
            label: label.into(),
            workgroups: ((len * d_inner) as u32).div_ceil(WG),
        },
        &Params {
            len: len as u32,
            d_inner: d_inner as u32,
            k: k as u32,
            ld: ld as u32,
            l_rev: map.l_rev as u32,
            rev: map.reversed as u32,
            pad: [0; 2],
        },
        &[xz, wb, u],
    )
}
