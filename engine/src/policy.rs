//! The policy interface both decoders implement: a step's inputs, its
//! actions, timing and launch counts. Building one is [`crate::load`].

use autograsp_loaders::ModelConfig;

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
    /// An error naming the first NaN or infinite value (for callers that
    /// run an executor directly rather than through [`crate::load_policy`]).
    pub fn ensure_finite(&self) -> Result<(), EngineError> {
        match self.values.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(EngineError::NonFiniteOutput {
                stage: "actions",
                index,
            }),
            None => Ok(()),
        }
    }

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
    /// The device work the last step launched, for executors that launch
    /// kernels (the GPU path); `None` on the CPU.
    fn last_launches(&self) -> Option<StepLaunches> {
        None
    }
}

/// Kernel launches and queue submissions of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepLaunches {
    /// Compute dispatches, all of them.
    pub dispatches: usize,
    /// Queue submissions.
    pub submissions: usize,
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
