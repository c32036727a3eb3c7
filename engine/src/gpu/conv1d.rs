//! Host side of `kernels/conv1d.wgsl`: the Mamba layer's causal depthwise
//! conv1d + SiLU over logical time (the GPU twin of `ops::conv1d`).

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::flip::IndexMap;
use crate::gpu::profile::{Cost, F32_BYTES, SILU_FLOPS};
use autograsp_kernels::conv1d::Params;

const WG: u32 = 256;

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
            _pad0: 0,
            _pad1: 0,
        },
        &[xz, wb, u],
    )
    .map(|dsp| {
        // k multiply-adds, the bias and a SiLU per output; xi read once,
        // the weights and bias, u written.
        let values = (len * d_inner) as f64;
        let flops = (2.0 * k as f64 + 1.0 + SILU_FLOPS) * values;
        let bytes = (2.0 * values + ((k + 1) * d_inner) as f64) * F32_BYTES;
        dsp.with_cost(Cost::new(flops, bytes))
    })
}
