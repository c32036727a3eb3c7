//! The checkpoint contract's tensor names and shapes for a given
//! configuration (MODEL.md, "Checkpoint file").

use crate::config::ModelConfig;
use crate::error::ConfigError;

/// Output channels of ResNet-18's four stages.
pub const STAGE_CHANNELS: [usize; 4] = [64, 128, 256, 512];
/// Width of the backbone's output features.
pub const FEATURE_CHANNELS: usize = 512;
/// The four BatchNorm parameter suffixes.
pub const BN_PARTS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// Which part of the model a tensor belongs to (for `inspect`'s counts).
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
    /// The part a tensor name belongs to.
    pub fn of(name: &str) -> Part {
        let root = name.split('.').next().unwrap_or("");
        match root {
            "backbone" => Part::Backbone,
            "encoder" => Part::Encoder,
            "decoder" => Part::Decoder,
            "head_norm" | "action_head" => Part::Head,
            "norm" => Part::Normalization,
            _ => Part::Tokens,
        }
    }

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

/// One expected tensor: its key and shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// The safetensors key.
    pub name: String,
    /// The PyTorch shape.
    pub shape: Vec<usize>,
}

/// Every tensor the contract requires for `cfg`, in a stable order. The
/// configuration is validated first ([`ModelConfig::validate`]), so the list
/// is never built from an out-of-range size.
pub fn expected_tensors(cfg: &ModelConfig) -> Result<Vec<TensorSpec>, ConfigError> {
    cfg.validate()?;
    // 116 fixed tensors, 11 per encoder block and 13 per decoder block.
    let mut out = Vec::with_capacity(128 + 11 * cfg.n_encoder_layers + 13 * cfg.n_decoder_layers);
    let mut push = |name: String, shape: &[usize]| {
        out.push(TensorSpec {
            name,
            shape: shape.to_vec(),
        })
    };
    let bn = |push: &mut dyn FnMut(String, &[usize]), prefix: &str, c: usize| {
        for part in BN_PARTS {
            push(format!("{prefix}.{part}"), &[c]);
        }
    };
    push("backbone.conv1.weight".into(), &[64, 3, 7, 7]);
    bn(&mut push, "backbone.bn1", 64);
    let mut cin = 64;
    for (stage, &c) in STAGE_CHANNELS.iter().enumerate() {
        for block in 0..2 {
            let p = format!("backbone.layer{}.{block}", stage + 1);
            let block_in = if block == 0 { cin } else { c };
            push(format!("{p}.conv1.weight"), &[c, block_in, 3, 3]);
            bn(&mut push, &format!("{p}.bn1"), c);
            push(format!("{p}.conv2.weight"), &[c, c, 3, 3]);
            bn(&mut push, &format!("{p}.bn2"), c);
            if block == 0 && stage > 0 {
                push(format!("{p}.downsample.0.weight"), &[c, cin, 1, 1]);
                bn(&mut push, &format!("{p}.downsample.1"), c);
            }
        }
        cin = c;
    }
    let d = cfg.d_model;
    push("image_proj.weight".into(), &[d, FEATURE_CHANNELS]);
    push("image_proj.bias".into(), &[d]);
    push("proprio_proj.weight".into(), &[d, cfg.proprio_width()]);
    push("proprio_proj.bias".into(), &[d]);
    push("latent_proj.weight".into(), &[d, cfg.latent_dim]);
    push("latent_proj.bias".into(), &[d]);
    push("pos_embed".into(), &[cfg.l1(), d]);
    push("action_queries".into(), &[cfg.chunk, d]);
    for i in 0..cfg.n_encoder_layers {
        push(format!("encoder.{i}.norm.weight"), &[d]);
        push(format!("encoder.{i}.norm.bias"), &[d]);
        mamba(&mut push, &format!("encoder.{i}.mixer"), cfg);
    }
    for j in 0..cfg.n_decoder_layers {
        for norm in ["norm_feat", "norm_act"] {
            push(format!("decoder.{j}.{norm}.weight"), &[d]);
            push(format!("decoder.{j}.{norm}.bias"), &[d]);
        }
        mamba(&mut push, &format!("decoder.{j}.mixer"), cfg);
    }
    push("head_norm.weight".into(), &[d]);
    push("head_norm.bias".into(), &[d]);
    push("action_head.weight".into(), &[cfg.joints, d]);
    push("action_head.bias".into(), &[cfg.joints]);
    let pw = cfg.proprio_width();
    push("norm.proprio_mean".into(), &[pw]);
    push("norm.proprio_std".into(), &[pw]);
    push("norm.action_mean".into(), &[cfg.joints]);
    push("norm.action_std".into(), &[cfg.joints]);
    Ok(out)
}

fn mamba(push: &mut dyn FnMut(String, &[usize]), p: &str, cfg: &ModelConfig) {
    let (d, di, n, r, k) = (
        cfg.d_model,
        cfg.d_inner(),
        cfg.d_state,
        cfg.dt_rank,
        cfg.d_conv,
    );
    push(format!("{p}.in_proj.weight"), &[2 * di, d]);
    push(format!("{p}.conv1d.weight"), &[di, 1, k]);
    push(format!("{p}.conv1d.bias"), &[di]);
    push(format!("{p}.x_proj.weight"), &[r + 2 * n, di]);
    push(format!("{p}.dt_proj.weight"), &[di, r]);
    push(format!("{p}.dt_proj.bias"), &[di]);
    push(format!("{p}.A_log"), &[di, n]);
    push(format!("{p}.D"), &[di]);
    push(format!("{p}.out_proj.weight"), &[d, di]);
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
        let n: usize = expected_tensors(&ModelConfig::paper())
            .unwrap()
            .iter()
            .filter(|t| Part::of(&t.name) == Part::Backbone)
            .map(|t| t.shape.iter().product::<usize>())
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
