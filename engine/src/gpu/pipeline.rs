//! A cache of compiled pipelines keyed by (kernel, entry point, weight
//! dtype, override constants), with the bind-group layouts that the
//! kernels' declarations (`autograsp_kernels`) describe.
//!
//! Kernels are specialised with WGSL `override` constants only. The one
//! thing an override cannot change is a type, so a kernel that reads
//! weights declares them as `wt` and the host prepends one of two fixed
//! lines: `alias wt = f32;` or `enable f16; alias wt = f16;`.

use std::collections::HashMap;
use std::sync::Arc;

use autograsp_kernels::Access;
pub use autograsp_kernels::Kernel;

use crate::error::EngineError;
use crate::gpu::dtype::DeviceDType;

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
            for (i, access) in kernel.spec().storage.iter().enumerate() {
                entries.push(wgpu::BindGroupLayoutEntry {
                    binding: i as u32 + 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: *access == Access::Read,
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
        check_declared(kernel, entry, constants)?;
        let dtype = if kernel.spec().weight_type {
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
            let source = kernel.specialised_source(dtype == DeviceDType::F16);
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

/// An entry point or override constant the kernel does not declare is an
/// error here, naming it, rather than a driver message at pipeline creation.
fn check_declared(
    kernel: Kernel,
    entry: &str,
    constants: &[(&'static str, f64)],
) -> Result<(), EngineError> {
    let spec = kernel.spec();
    if !spec.entry_points.contains(&entry) {
        return Err(EngineError::Shader {
            kernel: format!("{}.wgsl", spec.name),
            message: format!("no entry point `{entry}` (it has {:?})", spec.entry_points),
        });
    }
    if let Some((name, _)) = constants.iter().find(|(n, _)| !spec.overrides.contains(n)) {
        return Err(EngineError::Shader {
            kernel: format!("{}.wgsl", spec.name),
            message: format!(
                "no override constant `{name}` (it has {:?})",
                spec.overrides
            ),
        });
    }
    Ok(())
}
