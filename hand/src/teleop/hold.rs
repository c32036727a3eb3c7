//! [`HoldPolicy`]: the policy of a run without a model (`collect`), so the
//! same control loop (calibration, safety, link handling, fail-safe
//! opening) drives the hand from a teleoperation source.

use autograsp_engine::policy::{Actions, Policy, PolicyInput};
use autograsp_engine::{EngineError, Trace};
use autograsp_loaders::ModelConfig;

/// A policy that predicts holding still: every row of its chunk is the
/// newest measured joint position of the proprio window. With a
/// teleoperation [`StepHook`](super::StepHook) its chunks are never
/// commanded; without one the hand would stay where it is.
#[derive(Debug, Clone)]
pub struct HoldPolicy {
    config: ModelConfig,
}

impl HoldPolicy {
    /// A policy taking `config`'s frame size, history and chunk (only the
    /// sizes are used; there are no weights).
    pub fn new(config: ModelConfig) -> Self {
        HoldPolicy { config }
    }
}

impl Policy for HoldPolicy {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn device(&self) -> String {
        "none (teleoperation)".into()
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        input.validate(&self.config)?;
        let (j, w) = (self.config.joints, self.config.proprio_width());
        let newest = &input.proprio[input.proprio.len() - w..][..j];
        let values = newest
            .iter()
            .copied()
            .cycle()
            .take(self.config.chunk * j)
            .collect();
        Ok(Actions {
            chunk: self.config.chunk,
            joints: j,
            values,
        })
    }

    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        let a = self.infer(input)?;
        let mut t = Trace::default();
        t.push("actions", vec![a.chunk, a.joints], a.values);
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_the_newest_position() {
        let cfg = ModelConfig::tiny();
        let mut p = HoldPolicy::new(cfg.clone());
        let w = cfg.proprio_width();
        let mut proprio = vec![0f32; cfg.history * w];
        let last = (cfg.history - 1) * w;
        proprio[last..last + 6].copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, -6.0]);
        let frame = vec![0u8; cfg.image_width * cfg.image_height * 3];
        let latent = vec![0f32; cfg.latent_dim];
        let a = p
            .infer(&PolicyInput {
                frame: &frame,
                proprio: &proprio,
                latent: &latent,
            })
            .unwrap();
        assert_eq!(a.values.len(), cfg.chunk * 6);
        assert_eq!(a.row(cfg.chunk - 1), &[1.0, 2.0, 3.0, 4.0, 5.0, -6.0]);
        let bad = PolicyInput {
            frame: &frame[1..],
            proprio: &proprio,
            latent: &latent,
        };
        assert!(p.infer(&bad).is_err());
    }
}
