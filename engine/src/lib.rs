//! autograsp's inference engine for the VTM-VAE decoder (`shared/spec/MODEL.md`).
//!
//! - [`ops`]: every op of the model as a documented CPU reference function;
//!   the WGSL kernels in `kernels/` mirror them one for one.
//! - [`cpu`]: the CPU decoder composed from those ops (the oracle and the
//!   fallback on hosts with no GPU).
//! - `gpu` (cargo feature `gpu`, on by default): the wgpu/WGSL decoder.
//!   Without the feature the engine is CPU-only, with no GPU stack linked.
//! - [`ensemble`]: MODEL.md's run-time temporal ensemble, shared by the
//!   control loop and the C ABI.
//!
//! [`load_policy`] builds either executor from [`EngineOptions`] (the
//! library reads no environment variables) and checks every step.
//!
//! Both executors implement [`Policy`]: one frame, the proprio history and a
//! latent in, `k×J` joint targets in degrees out.

pub mod cpu;
pub mod ensemble;
pub mod error;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod load;
pub mod ops;
pub mod policy;
pub mod trace;

/// The model plan ([`autograsp_loaders::plan`]) both executors walk.
pub use autograsp_loaders::plan;
pub use cpu::CpuDecoder;
pub use ensemble::{EnsembleError, TemporalEnsemble};
pub use error::EngineError;
pub use load::{DeviceChoice, EngineOptions, MAX_CPU_THREADS, load_policy};
pub use policy::{Actions, Policy, PolicyInput, StepLaunches, StepTiming};
pub use trace::{Stage, Trace};
