//! autograsp's inference engine for the VTM-VAE decoder (`shared/spec/MODEL.md`).
//!
//! - [`ops`]: every op of the model as a documented CPU reference function;
//!   the WGSL kernels in `kernels/` mirror them one for one.
//! - [`cpu`]: the CPU decoder composed from those ops (the oracle and the
//!   fallback on hosts with no GPU).
//!
//! Both executors implement [`Policy`]: one frame, the proprio history and a
//! latent in, `k×J` joint targets in degrees out.

pub mod cpu;
pub mod error;
pub mod gpu;
pub mod ops;
pub mod policy;
pub mod trace;

pub use cpu::CpuDecoder;
pub use error::EngineError;
pub use policy::{Actions, DeviceChoice, Policy, PolicyInput, StepTiming, load_policy};
pub use trace::{Stage, Trace};
