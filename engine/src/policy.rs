//! The policy interface shared by the CPU and GPU decoders, and device
//! selection.

use autograsp_loaders::{ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::trace::Trace;

/// One control step's inputs.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// `H×W×3` RGB8 frame at the model's size.
    pub frame: &'a [u8],
    /// `p×(J+F)` raw proprioception (joint degrees, then force readings),
    /// oldest row first.
    pub proprio: &'a [f32],
    /// `Z` latent values.
    pub latent: &'a [f32],
}

impl PolicyInput<'_> {
    /// Check every input's length against `cfg` and reject non-finite values.
    pub fn validate(&self, cfg: &ModelConfig) -> Result<(), EngineError> {
        let frame_len = cfg.image_height * cfg.image_width * 3;
        if self.frame.len() != frame_len {
            return Err(EngineError::InputShape {
                name: "frame",
                expected: frame_len,
                actual: self.frame.len(),
            });
        }
        for (name, values, expected) in [
            ("proprio", self.proprio, cfg.history * cfg.proprio_width()),
            ("latent", self.latent, cfg.latent_dim),
        ] {
            if values.len() != expected {
                return Err(EngineError::InputShape {
                    name,
                    expected,
                    actual: values.len(),
                });
            }
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(EngineError::NonFiniteInput { name, index });
            }
        }
        Ok(())
    }
}

/// The `k×J` predicted joint targets of one step, in degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    /// k.
    pub chunk: usize,
    /// J.
    pub joints: usize,
    /// Row-major `k×J`; row 0 is the next control step.
    pub values: Vec<f32>,
}

impl Actions {
    /// Row `i` (the target for `i` steps ahead).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.joints..(i + 1) * self.joints]
    }
}

/// A decoder that turns one step's inputs into actions.
pub trait Policy: Send {
    /// The model's sizes.
    fn config(&self) -> &ModelConfig;
    /// What it runs on, e.g. `cpu (2 threads)`.
    fn device(&self) -> String;
    /// Run one step.
    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError>;
    /// Run one step and return every intermediate stage as well.
    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError>;
    /// Where the last step's time went, when the executor measures it.
    fn last_timing(&self) -> Option<StepTiming> {
        None
    }
}

/// Wall time of one step's parts, in seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTiming {
    /// Image normalisation and ResNet-18 (steps 1–2).
    pub backbone: f64,
    /// Scan order, tokens and the encoder blocks (steps 3–5).
    pub encoder: f64,
    /// The decoder blocks and the head (steps 6–7).
    pub decoder: f64,
}

impl StepTiming {
    /// The whole step.
    pub fn total(&self) -> f64 {
        self.backbone + self.encoder + self.decoder
    }
}

/// Where to run the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// The CPU reference path.
    Cpu,
    /// A GPU adapter; an error when none is usable.
    Gpu,
    /// A hardware GPU when one is usable, otherwise the CPU (the reason is
    /// logged); a software adapter only when `AUTOGRASP_ADAPTER` names it.
    Auto,
}

/// Build the decoder for `weights` on the chosen device.
pub fn load_policy(
    weights: &ModelWeights,
    device: DeviceChoice,
) -> Result<Box<dyn Policy>, EngineError> {
    match device {
        DeviceChoice::Cpu => Ok(Box::new(crate::cpu::CpuDecoder::new(weights))),
        DeviceChoice::Gpu => Ok(Box::new(crate::gpu::GpuDecoder::new(weights)?)),
        DeviceChoice::Auto => match auto_gpu(weights) {
            Ok(gpu) => Ok(Box::new(gpu)),
            Err(reason) => {
                tracing::warn!("{reason}; running on the CPU");
                Ok(Box::new(crate::cpu::CpuDecoder::new(weights)))
            }
        },
    }
}

/// The GPU decoder `auto` takes: a hardware adapter, or a software one
/// (lavapipe) only when `AUTOGRASP_ADAPTER` names it, since on the same CPU
/// the CPU path is many times faster. The error is the reason to fall back.
fn auto_gpu(weights: &ModelWeights) -> Result<crate::gpu::GpuDecoder, String> {
    let opts = crate::gpu::GpuOptions::from_env();
    let ctx =
        crate::gpu::GpuContext::with_options(&opts).map_err(|e| format!("no usable GPU ({e})"))?;
    let adapter = ctx.adapter();
    if adapter.device_type == wgpu::DeviceType::Cpu && opts.adapter.is_none() {
        return Err(format!(
            "the best GPU adapter is the software renderer {:?}, slower than the CPU path (set {}=<name> or use --device gpu to run on it anyway)",
            adapter.name,
            crate::gpu::context::ADAPTER_ENV
        ));
    }
    crate::gpu::GpuDecoder::with_context(ctx, weights)
        .map_err(|e| format!("GPU decoder failed to load ({e})"))
}
