//! Host side of `kernels/maxpool.wgsl` (the GPU twin of `ops::maxpool`).

use autograsp_loaders::plan::POOL_WINDOW;

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::profile::{Cost, F32_BYTES};
use autograsp_kernels::maxpool::Params;

const WG: u32 = 256;

/// Prepare the 3×3, stride 2, padding 1 max pool ([`POOL_WINDOW`]) of an
/// `h×w×c` HWC input.
pub fn maxpool3x3s2(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    (h, w, c): (usize, usize, usize),
    x: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let label = label.into();
    let (ho, wo) = POOL_WINDOW
        .out_hw(h, w)
        .ok_or_else(|| EngineError::shape("maxpool", "input side (at least)", 1, h.min(w)))?;
    let params = Params {
        h: h as u32,
        w: w as u32,
        c: c as u32,
        ho: ho as u32,
        wo: wo as u32,
        kernel: 3,
        stride: 2,
        pad: 1,
    };
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: crate::gpu::dtype::DeviceDType::F32,
            constants: &[("WG", WG as f64)],
            label,
            workgroups: ((ho * wo * c) as u32).div_ceil(WG),
        },
        &params,
        &[x, out],
    )
    .map(|d| {
        // Eight comparisons per output; the input read once, the output written.
        let (input, output) = ((h * w * c) as f64, (ho * wo * c) as f64);
        d.with_cost(Cost::new(8.0 * output, (input + output) * F32_BYTES))
    })
}
