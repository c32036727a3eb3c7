//! The checkpoint contract's tensor names and shapes for a given
//! configuration (MODEL.md, "Checkpoint file").

use crate::config::ModelConfig;
use crate::error::ConfigError;
use crate::plan::ModelPlan;
pub use crate::plan::{BN_PARTS, FEATURE_CHANNELS, STAGE_CHANNELS, TensorRole, TensorSpec};

/// Which part of the model a tensor belongs to (for `inspect`'s counts):
/// the part whose plan step lists it ([`ModelPlan::tensors_by_part`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Part {
    /// ResNet-18 up to layer4.
    Backbone,
    /// Token projections, `pos_embed` and `action_queries`.
    Tokens,
    /// Bidirectional Mamba blocks.
    Encoder,
    /// Prefix bidirectional Mamba blocks.
    Decoder,
    /// `head_norm` and `action_head`.
    Head,
    /// `norm.*` statistics.
    Normalization,
}

impl Part {
    /// Lower-case label.
    pub fn label(self) -> &'static str {
        match self {
            Part::Backbone => "backbone",
            Part::Tokens => "tokens",
            Part::Encoder => "encoder",
            Part::Decoder => "decoder",
            Part::Head => "head",
            Part::Normalization => "normalization",
        }
    }
}

/// Every tensor the contract requires for `cfg`, in a stable order: the
/// model plan's list ([`ModelPlan::tensors`]). The configuration is
/// validated first ([`ModelConfig::validate`]), so the list is never built
/// from an out-of-range size.
pub fn expected_tensors(cfg: &ModelConfig) -> Result<Vec<TensorSpec>, ConfigError> {
    Ok(ModelPlan::new(cfg)?.tensors())
}

/// Suffix of PyTorch's BatchNorm counters, which the loader checks and then
/// ignores.
pub const COUNTER_SUFFIX: &str = ".num_batches_tracked";

/// For a `<prefix>.num_batches_tracked` key, the BatchNorm prefix; `None`
/// for every other key.
pub fn counter_prefix(name: &str) -> Option<&str> {
    name.strip_suffix(COUNTER_SUFFIX)
}

/// True when `prefix` is a BatchNorm layer of the backbone, i.e. the
/// contract has `<prefix>.running_var` (`known` holds the expected names).
pub fn is_batch_norm(prefix: &str, known: &std::collections::HashSet<&str>) -> bool {
    prefix.starts_with("backbone.") && known.contains(format!("{prefix}.running_var").as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_parameter_count() {
        let n: usize = ModelPlan::new(&ModelConfig::paper())
            .unwrap()
            .tensors_by_part()
            .iter()
            .filter(|(part, _)| *part == Part::Backbone)
            .map(|(_, t)| t.shape.iter().product::<usize>())
            .sum();
        // torchvision resnet18 without fc: 11,176,512 parameters incl. BN
        // weight/bias; plus running stats (2 per BN channel = 9,600).
        assert_eq!(n, 11_176_512 + 9_600);
    }

    #[test]
    fn planned_parameter_count_matches_the_list() {
        for cfg in [
            ModelConfig::paper(),
            ModelConfig::tiny(),
            ModelConfig::paper_with_d_model(256),
        ] {
            let listed: usize = expected_tensors(&cfg)
                .unwrap()
                .iter()
                .map(|t| t.shape.iter().product::<usize>())
                .sum();
            assert_eq!(cfg.validate().unwrap().parameters, listed, "{cfg:?}");
        }
    }

    #[test]
    fn the_list_is_not_built_for_an_invalid_config() {
        let cfg = ModelConfig {
            n_encoder_layers: 1_000_000_000_000,
            ..ModelConfig::tiny()
        };
        let err = expected_tensors(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("n_encoder_layers") && err.contains("64"),
            "{err}"
        );
    }

    #[test]
    fn counter_prefixes() {
        let specs = expected_tensors(&ModelConfig::tiny()).unwrap();
        let known: std::collections::HashSet<&str> =
            specs.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            counter_prefix("backbone.bn1.num_batches_tracked"),
            Some("backbone.bn1")
        );
        assert!(is_batch_norm("backbone.bn1", &known));
        assert!(is_batch_norm("backbone.layer2.0.downsample.1", &known));
        assert!(!is_batch_norm("backbone.layer2.0.downsample.0", &known));
        assert!(!is_batch_norm("backbone.bn9", &known));
        assert!(!is_batch_norm("encoder.0.norm", &known));
    }
}
