//! Host side of `kernels/head.wgsl`: head LayerNorm, action head and
//! un-normalisation (the GPU twin of `ops::head`).

use autograsp_loaders::{ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::pipeline::Kernel;
use crate::gpu::profile::{Cost, F32_BYTES, NORM_FLOPS_PER_ELEMENT};
use autograsp_kernels::head::Params;

/// Upload `head_norm gain | bias | action_head.weight | bias | action_mean
/// | action_std` (F32).
pub fn upload_params(ctx: &mut GpuContext, w: &ModelWeights) -> wgpu::Buffer {
    let mut data = w.head_norm.weight.data.clone();
    data.extend(&w.head_norm.bias.data);
    data.extend(&w.action_head.weight.data);
    match &w.action_head.bias {
        Some(b) => data.extend(&b.data),
        None => data.extend(std::iter::repeat_n(0.0, w.config.joints)),
    }
    data.extend(&w.norm.action_mean);
    data.extend(&w.norm.action_std);
    ctx.upload_f32("head.params", &data)
}

/// Prepare the head on the `k` action tokens starting at row `first_row`
/// of `x`; `out` receives `a_norm [k, J]` then `a [k, J]`.
pub fn head(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    cfg: &ModelConfig,
    first_row: usize,
    x: &wgpu::Buffer,
    params: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let d = cfg.d_model;
    let wg = if d >= 256 { 128.0 } else { 32.0 };
    // The normalised row and three reduction arrays live in workgroup memory.
    let shared = (d + 3 * wg as usize) * 4;
    let limit = ctx.limits().max_compute_workgroup_storage_size as usize;
    if shared > limit {
        return Err(EngineError::Gpu(format!(
            "{}: d_model = {d} needs {shared} bytes of workgroup memory, the device allows {limit}",
            Kernel::Head.name()
        )));
    }
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: DeviceDType::F32,
            constants: &[("WG", wg), ("D", d as f64)],
            label: label.into(),
            workgroups: cfg.chunk as u32,
        },
        &Params {
            first_row: first_row as u32,
            d: d as u32,
            joints: cfg.joints as u32,
            chunk: cfg.chunk as u32,
            eps: cfg.layer_norm_eps,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        },
        &[x, params, out],
    )
    .map(|dsp| dsp.with_cost(head_cost(cfg)))
}

/// The work and minimum traffic of the head on `k` action tokens: a
/// LayerNorm per row, the `J×d` action head and its bias, then
/// `a = a_norm·std + mean`; the k rows, every parameter and both outputs.
pub fn head_cost(cfg: &ModelConfig) -> Cost {
    let (k, d, j) = (cfg.chunk as f64, cfg.d_model as f64, cfg.joints as f64);
    let flops = k * (NORM_FLOPS_PER_ELEMENT * d + (2.0 * d + 1.0) * j + 2.0 * j);
    let values = k * d + (2.0 * d + j * d + 3.0 * j) + 2.0 * k * j;
    Cost::new(flops, values * F32_BYTES)
}
