//! Host side of `kernels/image_norm.wgsl` (the GPU twin of
//! `ops::image_norm`): the RGB8 frame as packed bytes in, normalised HWC f32
//! out.

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::profile::{Cost, F32_BYTES};
use autograsp_kernels::image_norm::Params;

const WG: u32 = 256;

/// The frame bytes packed four to a little-endian u32 (zero padded), the
/// form `frame` takes on the device; for tests (cargo feature `testing`;
/// the decoder writes the bytes as they are).
#[cfg(any(test, feature = "testing"))]
pub fn pack_bytes(bytes: &[u8]) -> Vec<u32> {
    bytes
        .chunks(4)
        .map(|c| {
            let mut b = [0u8; 4];
            b[..c.len()].copy_from_slice(c);
            u32::from_le_bytes(b)
        })
        .collect()
}

/// Prepare the normalisation of `len` bytes (`H*W*3`) from `frame`.
pub fn image_norm(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    len: usize,
    frame: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: DeviceDType::F32,
            constants: &[("WG", WG as f64)],
            label: label.into(),
            workgroups: (len as u32).div_ceil(WG),
        },
        &Params {
            len: len as u32,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        },
        &[frame, out],
    )
    // A subtraction and a multiplication per value; bytes in, f32 out.
    .map(|d| d.with_cost(Cost::new(2.0 * len as f64, len as f64 * (1.0 + F32_BYTES))))
}
