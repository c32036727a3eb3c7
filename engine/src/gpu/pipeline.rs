//! The WGSL kernels, their bind-group layouts and a cache of compiled
//! pipelines keyed by (kernel, entry point, weight dtype, override constants).
//!
//! Kernels are specialised with WGSL `override` constants only. The one
//! thing an override cannot change is a type, so a kernel that reads
//! weights declares them as `wt` and the host prepends one of two fixed
//! lines: `alias wt = f32;` or `enable f16; alias wt = f16;`.

use std::collections::HashMap;
use std::sync::Arc;

use crate::error::EngineError;
use crate::gpu::context::DeviceDType;

/// One WGSL kernel file of `kernels/`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kernel {
    /// `gemm.wgsl`: tiled GEMM / linear and the matrix-vector kernel.
    Gemm,
    /// `conv2d.wgsl`: implicit-GEMM conv with fused BN / residual / ReLU.
    Conv2d,
    /// `maxpool.wgsl`.
    Maxpool,
    /// `image_norm.wgsl`.
    ImageNorm,
    /// `layer_norm.wgsl`: LayerNorm and two-norm.
    LayerNorm,
    /// `conv1d.wgsl`: causal depthwise conv + SiLU.
    Conv1d,
    /// `selective_scan.wgsl`: scan with softplus, D skip and gate fused.
    SelectiveScan,
    /// `tokens.wgsl`: token assembly.
    Tokens,
    /// `head.wgsl`: head LayerNorm, action head, un-normalisation.
    Head,
}

/// How a binding after the uniform at binding 0 is accessed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Access {
    Read,
    ReadWrite,
}

use Access::{Read, ReadWrite};

impl Kernel {
    /// Every kernel.
    pub const ALL: [Kernel; 9] = [
        Kernel::Gemm,
        Kernel::Conv2d,
        Kernel::Maxpool,
        Kernel::ImageNorm,
        Kernel::LayerNorm,
        Kernel::Conv1d,
        Kernel::SelectiveScan,
        Kernel::Tokens,
        Kernel::Head,
    ];

    /// The file stem in `kernels/` (and of the CPU op it mirrors).
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Gemm => "gemm",
            Kernel::Conv2d => "conv2d",
            Kernel::Maxpool => "maxpool",
            Kernel::ImageNorm => "image_norm",
            Kernel::LayerNorm => "layer_norm",
            Kernel::Conv1d => "conv1d",
            Kernel::SelectiveScan => "selective_scan",
            Kernel::Tokens => "tokens",
            Kernel::Head => "head",
        }
    }

    /// The WGSL source.
    pub fn source(self) -> &'static str {
        match self {
            Kernel::Gemm => include_str!("../../../kernels/gemm.wgsl"),
            Kernel::Conv2d => include_str!("../../../kernels/conv2d.wgsl"),
            Kernel::Maxpool => include_str!("../../../kernels/maxpool.wgsl"),
            Kernel::ImageNorm => include_str!("../../../kernels/image_norm.wgsl"),
            Kernel::LayerNorm => include_str!("../../../kernels/layer_norm.wgsl"),
            Kernel::Conv1d => include_str!("../../../kernels/conv1d.wgsl"),
            Kernel::SelectiveScan => include_str!("../../../kernels/selective_scan.wgsl"),
            Kernel::Tokens => include_str!("../../../kernels/tokens.wgsl"),
            Kernel::Head => include_str!("../../../kernels/head.wgsl"),
        }
    }

    /// Whether the kernel reads weights of type `wt`.
    fn has_weight_type(self) -> bool {
        matches!(self, Kernel::Gemm | Kernel::Conv2d | Kernel::SelectiveScan)
    }

    /// Storage bindings 1.. (binding 0 is always the uniform params).
    fn storage(self) -> &'static [Access] {
        match self {
            Kernel::Gemm => &[Read, Read, Read, ReadWrite],
            Kernel::Conv2d => &[Read, Read, Read, Read, ReadWrite],
            Kernel::Maxpool | Kernel::ImageNorm => &[Read, ReadWrite],
            Kernel::LayerNorm | Kernel::Conv1d | Kernel::Head => &[Read, Read, ReadWrite],
            Kernel::SelectiveScan => &[Read, Read, Read, Read, Read, ReadWrite],
            Kernel::Tokens => &[Read, Read, Read, Read, Read, ReadWrite],
        }
    }

    /// Number of storage buffers bound (at most 8, the portable limit).
    pub fn storage_bindings(self) -> usize {
        self.storage().len()
    }

    /// The source with the dtype prelude for `dtype`.
    pub fn specialised_source(self, dtype: DeviceDType) -> String {
        let prelude = match (self.has_weight_type(), dtype) {
            (false, _) => "",
            (true, DeviceDType::F32) => "alias wt = f32;\n",
            (true, DeviceDType::F16) => "enable f16;\nalias wt = f16;\n",
        };
        format!("{prelude}{}", self.source())
    }
}

type PipelineKey = (Kernel, &'static str, DeviceDType, Vec<(&'static str, u64)>);

/// Compiled modules, layouts and pipelines, each created once.
#[derive(Default)]
pub struct PipelineCache {
    modules: HashMap<(Kernel, DeviceDType), wgpu::ShaderModule>,
    layouts: HashMap<Kernel, (wgpu::BindGroupLayout, wgpu::PipelineLayout)>,
    pipelines: HashMap<PipelineKey, Arc<wgpu::ComputePipeline>>,
}

fn scoped<T>(
    device: &wgpu::Device,
    what: impl FnOnce() -> String,
    f: impl FnOnce() -> T,
) -> Result<T, EngineError> {
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let value = f();
    match pollster::block_on(scope.pop()) {
        None => Ok(value),
        Some(e) => Err(EngineError::Shader {
            kernel: what(),
            message: e.to_string(),
        }),
    }
}

impl PipelineCache {
    /// The bind-group layout of `kernel`.
    pub fn bind_group_layout(
        &mut self,
        device: &wgpu::Device,
        kernel: Kernel,
    ) -> &wgpu::BindGroupLayout {
        &self.layout(device, kernel).0
    }

    fn layout(
        &mut self,
        device: &wgpu::Device,
        kernel: Kernel,
    ) -> &(wgpu::BindGroupLayout, wgpu::PipelineLayout) {
        self.layouts.entry(kernel).or_insert_with(|| {
            let mut entries = vec![wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }];
            for (i, access) in kernel.storage().iter().enumerate() {
                entries.push(wgpu::BindGroupLayoutEntry {
                    binding: i as u32 + 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: *access == Read,
                        },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                });
            }
            let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(kernel.name()),
                entries: &entries,
            });
            let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(kernel.name()),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
            (bgl, pl)
        })
    }

    /// The pipeline for `entry` of `kernel` with weights of `dtype` and the
    /// given override constants; compiled on first use, with shader and
    /// pipeline validation errors returned as [`EngineError::Shader`].
    pub fn get(
        &mut self,
        device: &wgpu::Device,
        kernel: Kernel,
        entry: &'static str,
        dtype: DeviceDType,
        constants: &[(&'static str, f64)],
    ) -> Result<Arc<wgpu::ComputePipeline>, EngineError> {
        let dtype = if kernel.has_weight_type() {
            dtype
        } else {
            DeviceDType::F32
        };
        let key: PipelineKey = (
            kernel,
            entry,
            dtype,
            constants.iter().map(|(k, v)| (*k, v.to_bits())).collect(),
        );
        if let Some(p) = self.pipelines.get(&key) {
            return Ok(p.clone());
        }
        if let std::collections::hash_map::Entry::Vacant(e) = self.modules.entry((kernel, dtype)) {
            let source = kernel.specialised_source(dtype);
            let module = scoped(
                device,
                || format!("{}.wgsl ({dtype:?})", kernel.name()),
                || {
                    device.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(kernel.name()),
                        source: wgpu::ShaderSource::Wgsl(source.into()),
                    })
                },
            )?;
            e.insert(module);
        }
        self.layout(device, kernel);
        let module = &self.modules[&(kernel, dtype)];
        let layout = &self.layouts[&kernel].1;
        let label = format!("{}::{entry} {dtype:?} {constants:?}", kernel.name());
        let pipeline = scoped(
            device,
            || label.clone(),
            || {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: Some(layout),
                    module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
            },
        )?;
        let pipeline = Arc::new(pipeline);
        self.pipelines.insert(key, pipeline.clone());
        Ok(pipeline)
    }

    /// Number of distinct pipelines compiled.
    pub fn len(&self) -> usize {
        self.pipelines.len()
    }

    /// True before the first pipeline is compiled.
    pub fn is_empty(&self) -> bool {
        self.pipelines.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::{DeviceDType, Kernel};

    /// Every kernel, in both weight dtypes, parses and validates with naga
    /// (wgpu's shader compiler) without a device, so CI hosts with no
    /// adapter still check the WGSL; and each stays within the portable
    /// limit of 8 storage buffers per stage.
    #[test]
    fn every_kernel_validates_offline_within_portable_limits() {
        for kernel in Kernel::ALL {
            assert!(kernel.storage_bindings() <= 8, "{}", kernel.name());
            for dtype in [DeviceDType::F32, DeviceDType::F16] {
                let src = kernel.specialised_source(dtype);
                let module = naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| {
                    panic!(
                        "{}.wgsl ({dtype:?}): {}",
                        kernel.name(),
                        e.emit_to_string(&src)
                    )
                });
                naga::valid::Validator::new(
                    naga::valid::ValidationFlags::all(),
                    naga::valid::Capabilities::all(),
                )
                .validate(&module)
                .unwrap_or_else(|e| {
                    panic!(
                        "{}.wgsl ({dtype:?}): {}",
                        kernel.name(),
                        e.emit_to_string(&src)
                    )
                });
                assert!(
                    !module.entry_points.is_empty(),
                    "{}.wgsl has no entry point",
                    kernel.name()
                );
            }
        }
    }
}
