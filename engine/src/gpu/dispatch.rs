//! One prepared kernel launch: pipeline, bind group (with its own uniform
//! parameter block) and workgroup grid, all created once at plan time.

use std::sync::Arc;

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dtype::DeviceDType;
use autograsp_kernels::KernelParams;

use crate::gpu::pipeline::Kernel;
use crate::gpu::profile::Cost;

/// A kernel launch ready to be encoded into a compute pass any number of
/// times: exactly one `dispatch_workgroups`.
#[derive(Debug)]
pub struct Dispatch {
    /// What this launch computes, e.g. `encoder.2.in_proj`.
    pub label: String,
    /// The kernel file it runs.
    pub kernel: Kernel,
    /// The entry point.
    pub entry: &'static str,
    pipeline: Arc<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
    workgroups: u32,
    constants: Vec<(&'static str, f64)>,
    cost: Cost,
    shape: LaunchShape,
    _params: wgpu::Buffer,
}

/// The sizes of a launch the cost model (`cost_model`, `bench --explain`)
/// needs beyond its constants, grid and cost, set by the planner that
/// knows them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum LaunchShape {
    /// A tiled GEMM or convolution (an implicit GEMM): `m × n` outputs over
    /// a reduction of `k`, plus a fused downsample's `ds_k`.
    Tiled {
        /// Output rows.
        m: u32,
        /// Output columns.
        n: u32,
        /// Reduction length.
        k: u32,
        /// A fused downsample's reduction length (0 without).
        ds_k: u32,
    },
    /// A selective scan over `len` tokens of `d_inner` channels.
    Scan {
        /// Tokens.
        len: u32,
        /// Channels.
        d_inner: u32,
    },
    /// Anything else (its constants and cost say enough).
    #[default]
    Other,
}

/// Spread `total` workgroups over a grid whose dimensions stay within
/// `max_per_dim`; kernels number workgroups `x + y * num_workgroups.x` and
/// ignore the (at most one row of) surplus.
pub fn fold_workgroups(total: u32, max_per_dim: u32) -> [u32; 3] {
    let total = total.max(1);
    if total <= max_per_dim {
        return [total, 1, 1];
    }
    let y = total.div_ceil(max_per_dim);
    [total.div_ceil(y), y, 1]
}

/// What a kernel launch needs besides its parameters and buffers (the
/// kernel is the one its parameter type belongs to).
pub struct LaunchSpec<'a> {
    /// Entry point.
    pub entry: &'static str,
    /// Weight dtype the pipeline is specialised for.
    pub dtype: DeviceDType,
    /// Override constants.
    pub constants: &'a [(&'static str, f64)],
    /// Launch label (for profiling and wgpu labels).
    pub label: String,
    /// Total workgroups (folded onto 2-D when above the limit).
    pub workgroups: u32,
}

impl Dispatch {
    /// Build a launch of `P`'s kernel: `params` becomes the uniform at
    /// binding 0 and `buffers` bindings 1.. in order.
    pub fn new<P: KernelParams>(
        ctx: &mut GpuContext,
        spec: LaunchSpec<'_>,
        params: &P,
        buffers: &[&wgpu::Buffer],
    ) -> Result<Self, EngineError> {
        let kernel = P::KERNEL;
        let expected = kernel.storage_bindings();
        if buffers.len() != expected {
            tracing::debug!("{}: {} buffers bound", spec.label, buffers.len());
            let operand = "storage buffers bound";
            return Err(EngineError::shape(
                kernel.name(),
                operand,
                expected,
                buffers.len(),
            ));
        }
        let pipeline =
            ctx.pipelines
                .get(&ctx.device, kernel, spec.entry, spec.dtype, spec.constants)?;
        let uniform = ctx.uniform(&format!("{}.params", spec.label), params);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }];
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        let layout = ctx.pipelines.bind_group_layout(&ctx.device, kernel);
        let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&spec.label),
            layout,
            entries: &entries,
        });
        let max = ctx.limits().max_compute_workgroups_per_dimension;
        Ok(Self {
            label: spec.label,
            kernel,
            entry: spec.entry,
            pipeline,
            bind_group,
            groups: fold_workgroups(spec.workgroups, max),
            workgroups: spec.workgroups.max(1),
            constants: spec.constants.to_vec(),
            cost: Cost::default(),
            shape: LaunchShape::Other,
            _params: uniform,
        })
    }

    /// The value of override constant `name` this launch's pipeline was
    /// specialised with (`None` where the kernel's default applies).
    pub fn constant(&self, name: &str) -> Option<f64> {
        self.constants
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, v)| v)
    }

    /// This launch with its arithmetic work and minimum traffic set (as
    /// the planner that knows its shapes estimates them).
    pub fn with_cost(self, cost: Cost) -> Self {
        Self { cost, ..self }
    }

    /// This launch with its sizes recorded for the cost model.
    pub fn with_shape(self, shape: LaunchShape) -> Self {
        Self { shape, ..self }
    }

    /// The sizes its planner recorded ([`LaunchShape::Other`] where none).
    pub fn shape(&self) -> LaunchShape {
        self.shape
    }

    /// Workgroups launched (before folding onto a 2-D grid).
    pub fn workgroups(&self) -> u32 {
        self.workgroups
    }

    /// Invocations of one workgroup, from the launch's constants (`WG`,
    /// `WG_X·WG_Y·SK` or `MV_WG`; 1 where it has none of them).
    pub fn invocations(&self) -> u32 {
        let c = |n: &str| self.constant(n).map(|v| v as u32);
        if let Some(wg) = c("WG") {
            return wg;
        }
        if let (Some(x), Some(y)) = (c("WG_X"), c("WG_Y")) {
            return x * y * c("SK").unwrap_or(1);
        }
        c("MV_WG").unwrap_or(1)
    }

    /// The launch's arithmetic work and minimum memory traffic (zero
    /// where its planner set none).
    pub fn cost(&self) -> Cost {
        self.cost
    }

    /// The (folded) workgroup grid.
    pub fn grid(&self) -> [u32; 3] {
        self.groups
    }

    /// Record this launch into `pass`.
    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.groups[0], self.groups[1], self.groups[2]);
    }
}

/// Test support on the context, kept here so the context does not depend
/// on the launch type.
impl GpuContext {
    /// Run `dispatches` in one compute pass and return `outputs` as f32
    /// (for the kernel tests: engine feature `testing`).
    #[cfg(any(test, feature = "testing"))]
    pub fn run(
        &mut self,
        dispatches: &[Dispatch],
        outputs: &[(&wgpu::Buffer, usize)],
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        let mut encoder = self.encoder("run");
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("run"),
                timestamp_writes: None,
            });
            for d in dispatches {
                d.encode(&mut pass);
            }
        }
        self.read_f32s(encoder, outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::fold_workgroups;

    #[test]
    fn folding_stays_within_the_limit_and_covers_the_total() {
        for total in [1u32, 7, 65535, 65536, 200_000, 4_294_967] {
            let [x, y, z] = fold_workgroups(total, 65535);
            assert!(x <= 65535 && y <= 65535 && z == 1, "{total}: {x}x{y}");
            assert!(x as u64 * y as u64 >= total as u64);
            // surplus is less than one row
            assert!((x as u64 * y as u64) - (total as u64) < x as u64);
        }
    }
}
