//! The wgpu compute path: hand-written WGSL kernels (`kernels/*.wgsl`, one
//! file per op family, specialised with `override` constants) and the
//! [`GpuDecoder`] that plans the whole model once and runs a step as one
//! command submission.
//!
//! - [`context`]: adapter selection (`AUTOGRASP_ADAPTER`), device with error
//!   capture, batched uploads, submit-and-read with a timeout.
//! - [`pipeline`]: the kernels and the pipeline cache; [`dispatch`]: one
//!   prepared launch.
//! - one host file per kernel, named like the CPU op it mirrors:
//!   [`gemm`], [`conv2d`], [`maxpool`], [`image_norm`], [`layer_norm`],
//!   [`conv1d`], [`selective_scan`], [`tokens`], [`head`]; [`flip`] holds
//!   the index maps that replace the sequence flips; [`mamba`] composes a
//!   layer. A paper-size step is 61 launches: the (two-)norm, conv1d + SiLU
//!   and the image normalisation run fused into the A-loads of in_proj,
//!   x_proj and the stem conv ([`gemm::Prologue`], [`conv2d::conv2d_rgb8`]),
//!   the residual blocks' downsample inside conv2
//!   ([`conv2d::conv2d_downsampled`]); their own kernels remain for shapes
//!   the fused forms do not take. The discrete plan fuses two more (59
//!   launches): the max pool into layer1.0's reads
//!   ([`conv2d::conv2d_pooled`]) and token assembly into image_proj's
//!   epilogue ([`tokens::image_tokens`]).
//! - [`decoder`]: the [`GpuDecoder`]; [`planner`]: its plan-time parts
//!   (weights, activations, the launches of each [`PassStage`]);
//!   [`profile`]: per-launch timestamps, FLOPs and bytes.
//!
//! Weights: matmul and convolution weights stored as F16 stay F16 on the
//! device where the adapter has `SHADER_F16` (arithmetic is F32), unless
//! `AUTOGRASP_FORCE_F32=1`; everything else is F32. GEMMs and convolutions
//! whose output has too few tiles to fill the device split K
//! ([`GpuContext::split_k_target`]): over groups of invocations inside each
//! workgroup in the portable plan, over the workgroups of the dispatch in
//! the discrete plan ([`context::GpuPlan`], tiles sized from the device's
//! workgroup memory), so every launch is one dispatch. [`cost_model`] is
//! the per-dispatch timing model behind `bench --explain`.

pub mod context;
pub mod conv1d;
pub mod conv2d;
pub mod cost_model;
pub mod decoder;
pub mod dispatch;
pub mod dtype;
pub mod flip;
pub mod gemm;
pub mod head;
pub mod image_norm;
pub mod layer_norm;
pub mod mamba;
pub mod maxpool;
pub mod pipeline;
pub mod planner;
pub mod profile;
pub mod selective_scan;
pub mod tokens;

pub use context::{AdapterSummary, GpuContext, GpuOptions, list_adapters};
pub use decoder::GpuDecoder;
pub use dtype::DeviceDType;
pub use planner::PassStage;
pub use profile::{Cost, KernelSummary, KernelTime, Profile, ProfileMode};
/// The wgpu version the engine is built on (for adapter features and limits).
pub use wgpu;
