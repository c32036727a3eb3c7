//! Host side of `kernels/layer_norm.wgsl`: LayerNorm and the decoder's
//! two-norm in one kernel (the GPU twin of `ops::layer_norm`).

use autograsp_loaders::LayerNormParams;

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::profile::{Cost, F32_BYTES, NORM_FLOPS_PER_ELEMENT};
use autograsp_kernels::layer_norm::Params;

/// Upload `[gain0 | bias0 | gain1 | bias1]`: rows before the split use the
/// first set, the rest the second (pass the same set twice for a plain
/// LayerNorm).
pub fn upload_params(
    ctx: &mut GpuContext,
    label: &str,
    first: &LayerNormParams,
    second: &LayerNormParams,
) -> wgpu::Buffer {
    let data: Vec<f32> = [&first.weight, &first.bias, &second.weight, &second.bias]
        .iter()
        .flat_map(|p| p.data.iter().copied())
        .collect();
    ctx.upload_f32(label, &data)
}

/// Invocations per row for width `d`.
fn workgroup(d: usize) -> u32 {
    if d >= 512 {
        128
    } else if d >= 128 {
        64
    } else {
        32
    }
}

/// Prepare the (two-)norm of `rows×d` `x` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn two_norm(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    rows: usize,
    d: usize,
    split: usize,
    eps: f32,
    x: &wgpu::Buffer,
    params: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: DeviceDType::F32,
            constants: &[("WG", workgroup(d) as f64)],
            label: label.into(),
            workgroups: rows as u32,
        },
        &Params {
            rows: rows as u32,
            d: d as u32,
            split: split as u32,
            eps,
        },
        &[x, params, out],
    )
    .map(|dsp| {
        // Rows read and written once, and both gain/bias sets.
        let values = (rows * d) as f64;
        let bytes = (2.0 * values + 4.0 * d as f64) * F32_BYTES;
        dsp.with_cost(Cost::new(NORM_FLOPS_PER_ELEMENT * values, bytes))
    })
}
