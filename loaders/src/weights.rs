//! The decoder's weights as typed structures, validated against the
//! checkpoint contract, with BatchNorm folded into the convolutions.
//!
//! Layouts stay PyTorch's (row-major, `[out, in]` for linear weights,
//! `[Cout, Cin, kh, kw]` for convolutions); engines repack as they need.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use crate::checkpoint::{Checkpoint, DType};
use crate::config::ModelConfig;
use crate::error::LoadError;
use crate::layout::{self, STAGE_CHANNELS};

/// One tensor widened to F32, remembering the dtype it was stored in (the
/// GPU path keeps F16 weights as F16: widening F16 to F32 and back is exact).
#[derive(Debug, Clone, PartialEq)]
pub struct Param {
    /// PyTorch shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
    /// The dtype in the checkpoint.
    pub dtype: DType,
}

impl Param {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True for a zero-element tensor.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}

/// A convolution followed by inference-form BatchNorm, both as loaded and
/// folded: `conv(x, folded_weight) + bias == bn(conv(x, weight))`.
#[derive(Debug, Clone)]
pub struct ConvBn {
    /// Output channels.
    pub cout: usize,
    /// Input channels.
    pub cin: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes).
    pub pad: usize,
    /// The stored convolution weight `[Cout, Cin, k, k]`, unfolded.
    pub weight: Param,
    /// Per-output-channel BN scale, `gamma / sqrt(var + eps)`.
    pub scale: Vec<f32>,
    /// Folded bias, `beta - mean * scale`.
    pub bias: Vec<f32>,
    /// `weight * scale[cout]`, `[Cout, Cin, k, k]`.
    pub folded_weight: Vec<f32>,
}

/// One ResNet BasicBlock.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    /// First 3×3 conv (stride 2 in the first block of layers 2–4).
    pub conv1: ConvBn,
    /// Second 3×3 conv.
    pub conv2: ConvBn,
    /// 1×1/2 shortcut conv in the first block of layers 2–4.
    pub downsample: Option<ConvBn>,
}

/// ResNet-18 up to layer4.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    /// 7×7/2 stem.
    pub conv1: ConvBn,
    /// layer1..layer4, two blocks each, in order.
    pub blocks: Vec<BasicBlock>,
}

/// A linear layer, `y = x Wᵀ + b`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Param,
    /// `[out]`, absent for Mamba's bias-free projections.
    pub bias: Option<Param>,
}

impl Linear {
    /// Output features.
    pub fn out_features(&self) -> usize {
        self.weight.shape[0]
    }

    /// Input features.
    pub fn in_features(&self) -> usize {
        self.weight.shape[1]
    }
}

/// LayerNorm gain and bias.
#[derive(Debug, Clone)]
pub struct LayerNormParams {
    /// Gain `[d]`.
    pub weight: Param,
    /// Bias `[d]`.
    pub bias: Param,
}

/// One Mamba mixer (names and shapes of the reference layer).
#[derive(Debug, Clone)]
pub struct MambaParams {
    /// `[2*d_inner, d]`, no bias.
    pub in_proj: Linear,
    /// Depthwise causal conv weight `[d_inner, 1, K]`.
    pub conv1d_weight: Param,
    /// `[d_inner]`.
    pub conv1d_bias: Param,
    /// `[R + 2N, d_inner]`, no bias.
    pub x_proj: Linear,
    /// `[d_inner, R]` with bias `[d_inner]`.
    pub dt_proj: Linear,
    /// `[d_inner, N]`.
    pub a_log: Param,
    /// Skip `[d_inner]`.
    pub d: Param,
    /// `[d, d_inner]`, no bias.
    pub out_proj: Linear,
}

/// A Bidirectional Mamba block of the encoder.
#[derive(Debug, Clone)]
pub struct EncoderBlock {
    /// Pre-norm.
    pub norm: LayerNormParams,
    /// The mixer.
    pub mixer: MambaParams,
}

/// A Prefix Bidirectional Mamba block of the decoder (two-norm).
#[derive(Debug, Clone)]
pub struct DecoderBlock {
    /// LayerNorm of the first L1 (feature) tokens.
    pub norm_feat: LayerNormParams,
    /// LayerNorm of the last k (action) tokens.
    pub norm_act: LayerNormParams,
    /// The mixer.
    pub mixer: MambaParams,
}

/// Normalisation statistics of proprioception and actions.
#[derive(Debug, Clone)]
pub struct Normalization {
    /// `[J+F]`.
    pub proprio_mean: Vec<f32>,
    /// `[J+F]`, positive.
    pub proprio_std: Vec<f32>,
    /// `[J]`.
    pub action_mean: Vec<f32>,
    /// `[J]`, positive.
    pub action_std: Vec<f32>,
}

/// Every weight of the decoder, validated.
#[derive(Debug, Clone)]
pub struct ModelWeights {
    /// The sizes from the metadata.
    pub config: ModelConfig,
    /// ResNet-18 with folded BatchNorm.
    pub backbone: ResNet18,
    /// `[d, 512]`.
    pub image_proj: Linear,
    /// `[d, J+F]`.
    pub proprio_proj: Linear,
    /// `[d, Z]`.
    pub latent_proj: Linear,
    /// `[L1, d]`.
    pub pos_embed: Param,
    /// `[k, d]`.
    pub action_queries: Param,
    /// N1 blocks.
    pub encoder: Vec<EncoderBlock>,
    /// N2 blocks.
    pub decoder: Vec<DecoderBlock>,
    /// Final LayerNorm on the action tokens.
    pub head_norm: LayerNormParams,
    /// `[J, d]`.
    pub action_head: Linear,
    /// Normalisation statistics.
    pub norm: Normalization,
    /// Number of parameters per part, from the file (running stats included).
    pub parameter_counts: Vec<(layout::Part, usize)>,
    /// Stored dtypes and how many tensors use each.
    pub dtype_counts: Vec<(DType, usize)>,
}

impl ModelWeights {
    /// Open, validate and load a checkpoint file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LoadError> {
        Self::from_checkpoint(&Checkpoint::open(path)?)
    }

    /// Validate every key of `ckpt` against the contract and build the model.
    pub fn from_checkpoint(ckpt: &Checkpoint) -> Result<Self, LoadError> {
        let path = ckpt.path();
        let config = ModelConfig::from_metadata(path, ckpt.metadata())?;
        let expected = layout::expected_tensors(&config).map_err(|error| LoadError::Config {
            path: path.to_path_buf(),
            error,
        })?;
        let known: HashSet<&str> = expected.iter().map(|t| t.name.as_str()).collect();
        for name in ckpt.names() {
            if known.contains(name.as_str()) {
                continue;
            }
            if let Some(prefix) = layout::counter_prefix(&name) {
                check_counter(ckpt, &name, prefix, &known)?;
                continue;
            }
            let shape = ckpt
                .raw(&name)
                .map(|r| r.shape.to_vec())
                .unwrap_or_default();
            return Err(LoadError::UnknownTensor {
                path: path.to_path_buf(),
                key: name,
                shape,
            });
        }
        let mut tensors: HashMap<String, Param> = HashMap::with_capacity(expected.len());
        let mut parts: HashMap<layout::Part, usize> = HashMap::new();
        let mut dtypes: HashMap<DType, usize> = HashMap::new();
        for spec in &expected {
            let raw = ckpt
                .raw(&spec.name)
                .ok_or_else(|| LoadError::MissingTensor {
                    path: path.to_path_buf(),
                    key: spec.name.clone(),
                    expected: spec.shape.clone(),
                })?;
            if raw.shape != spec.shape.as_slice() {
                return Err(LoadError::ShapeMismatch {
                    path: path.to_path_buf(),
                    key: spec.name.clone(),
                    expected: spec.shape.clone(),
                    actual: raw.shape.to_vec(),
                });
            }
            let (data, dtype) = ckpt.read_f32(&spec.name)?.expect("present");
            if spec.name.starts_with("norm.") && dtype != DType::F32 {
                return Err(LoadError::UnsupportedDtype {
                    path: path.to_path_buf(),
                    key: spec.name.clone(),
                    expected: "F32 (normalisation statistics are always F32)".into(),
                    actual: dtype.to_string(),
                });
            }
            if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(LoadError::NonFinite {
                    path: path.to_path_buf(),
                    key: spec.name.clone(),
                    index,
                    value,
                });
            }
            if spec.name.ends_with("_std")
                && let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| **v <= 0.0)
            {
                return Err(LoadError::NonPositiveStd {
                    path: path.to_path_buf(),
                    key: spec.name.clone(),
                    index,
                    value,
                });
            }
            *parts.entry(layout::Part::of(&spec.name)).or_default() += data.len();
            *dtypes.entry(dtype).or_default() += 1;
            tensors.insert(
                spec.name.clone(),
                Param {
                    shape: spec.shape.clone(),
                    data,
                    dtype,
                },
            );
        }
        let mut b = Builder {
            tensors,
            eps: config.batch_norm_eps,
        };
        let mut parameter_counts: Vec<_> = parts.into_iter().collect();
        parameter_counts.sort();
        let mut dtype_counts: Vec<_> = dtypes.into_iter().collect();
        dtype_counts.sort_by_key(|(d, _)| d.to_string());
        Ok(Self {
            backbone: b.resnet(),
            image_proj: b.linear("image_proj", true),
            proprio_proj: b.linear("proprio_proj", true),
            latent_proj: b.linear("latent_proj", true),
            pos_embed: b.take("pos_embed"),
            action_queries: b.take("action_queries"),
            encoder: (0..config.n_encoder_layers)
                .map(|i| EncoderBlock {
                    norm: b.layer_norm(&format!("encoder.{i}.norm")),
                    mixer: b.mamba(&format!("encoder.{i}.mixer")),
                })
                .collect(),
            decoder: (0..config.n_decoder_layers)
                .map(|j| DecoderBlock {
                    norm_feat: b.layer_norm(&format!("decoder.{j}.norm_feat")),
                    norm_act: b.layer_norm(&format!("decoder.{j}.norm_act")),
                    mixer: b.mamba(&format!("decoder.{j}.mixer")),
                })
                .collect(),
            head_norm: b.layer_norm("head_norm"),
            action_head: b.linear("action_head", true),
            norm: Normalization {
                proprio_mean: b.take("norm.proprio_mean").data,
                proprio_std: b.take("norm.proprio_std").data,
                action_mean: b.take("norm.action_mean").data,
                action_std: b.take("norm.action_std").data,
            },
            parameter_counts,
            dtype_counts,
            config,
        })
    }
}

/// A `<prefix>.num_batches_tracked` key is accepted (and then ignored) only
/// as an I64 or I32 scalar (shape `[]` or `[1]`) at a BatchNorm layer that
/// the contract has.
fn check_counter(
    ckpt: &Checkpoint,
    name: &str,
    prefix: &str,
    known: &HashSet<&str>,
) -> Result<(), LoadError> {
    let bad = |reason: String| LoadError::BadCounter {
        path: ckpt.path().to_path_buf(),
        key: name.to_string(),
        reason,
    };
    if !layout::is_batch_norm(prefix, known) {
        return Err(bad(format!(
            "a BatchNorm counter at `{prefix}`, which is not a BatchNorm layer of the contract"
        )));
    }
    let raw = ckpt
        .raw(name)
        .ok_or_else(|| bad("listed but absent".into()))?;
    if !matches!(raw.dtype, safetensors::Dtype::I64 | safetensors::Dtype::I32) {
        return Err(bad(format!(
            "a BatchNorm counter must be I64 or I32, found {:?}",
            raw.dtype
        )));
    }
    if !(raw.shape.is_empty() || raw.shape == [1]) {
        return Err(bad(format!(
            "a BatchNorm counter must be a scalar (shape [] or [1]), found shape {:?}",
            raw.shape
        )));
    }
    Ok(())
}

/// Moves validated tensors into the typed structures. Every name it asks
/// for is in `layout::expected_tensors`, which was checked to be present.
struct Builder {
    tensors: HashMap<String, Param>,
    eps: f32,
}

impl Builder {
    fn take(&mut self, name: &str) -> Param {
        self.tensors
            .remove(name)
            .unwrap_or_else(|| panic!("layout and builder disagree on `{name}`"))
    }

    fn linear(&mut self, prefix: &str, bias: bool) -> Linear {
        Linear {
            weight: self.take(&format!("{prefix}.weight")),
            bias: bias.then(|| self.take(&format!("{prefix}.bias"))),
        }
    }

    fn layer_norm(&mut self, prefix: &str) -> LayerNormParams {
        LayerNormParams {
            weight: self.take(&format!("{prefix}.weight")),
            bias: self.take(&format!("{prefix}.bias")),
        }
    }

    fn mamba(&mut self, p: &str) -> MambaParams {
        MambaParams {
            in_proj: self.linear(&format!("{p}.in_proj"), false),
            conv1d_weight: self.take(&format!("{p}.conv1d.weight")),
            conv1d_bias: self.take(&format!("{p}.conv1d.bias")),
            x_proj: self.linear(&format!("{p}.x_proj"), false),
            dt_proj: self.linear(&format!("{p}.dt_proj"), true),
            a_log: self.take(&format!("{p}.A_log")),
            d: self.take(&format!("{p}.D")),
            out_proj: self.linear(&format!("{p}.out_proj"), false),
        }
    }

    fn conv_bn(&mut self, conv: &str, bn: &str, stride: usize, pad: usize) -> ConvBn {
        let weight = self.take(&format!("{conv}.weight"));
        let [gamma, beta, mean, var] =
            layout::BN_PARTS.map(|part| self.take(&format!("{bn}.{part}")).data);
        fold_batch_norm(weight, &gamma, &beta, &mean, &var, self.eps, stride, pad)
    }

    fn resnet(&mut self) -> ResNet18 {
        let conv1 = self.conv_bn("backbone.conv1", "backbone.bn1", 2, 3);
        let mut blocks = Vec::with_capacity(8);
        for stage in 0..STAGE_CHANNELS.len() {
            for block in 0..2 {
                let p = format!("backbone.layer{}.{block}", stage + 1);
                let stride = if block == 0 && stage > 0 { 2 } else { 1 };
                blocks.push(BasicBlock {
                    conv1: self.conv_bn(&format!("{p}.conv1"), &format!("{p}.bn1"), stride, 1),
                    conv2: self.conv_bn(&format!("{p}.conv2"), &format!("{p}.bn2"), 1, 1),
                    downsample: (stride == 2).then(|| {
                        self.conv_bn(
                            &format!("{p}.downsample.0"),
                            &format!("{p}.downsample.1"),
                            2,
                            0,
                        )
                    }),
                });
            }
        }
        ResNet18 { conv1, blocks }
    }
}

/// Fold inference-form BatchNorm into the convolution before it:
/// `scale = gamma / sqrt(var + eps)`, `W' = W * scale`, `b' = beta - mean * scale`.
#[allow(clippy::too_many_arguments)]
pub fn fold_batch_norm(
    weight: Param,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
    stride: usize,
    pad: usize,
) -> ConvBn {
    let (cout, cin, kernel) = (weight.shape[0], weight.shape[1], weight.shape[2]);
    let scale: Vec<f32> = gamma
        .iter()
        .zip(var)
        .map(|(g, v)| g / (v + eps).sqrt())
        .collect();
    let bias = beta
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    let per_out = cin * kernel * kernel;
    let folded_weight = weight
        .data
        .chunks_exact(per_out)
        .zip(&scale)
        .flat_map(|(w, s)| w.iter().map(move |v| v * s))
        .collect();
    ConvBn {
        cout,
        cin,
        kernel,
        stride,
        pad,
        weight,
        scale,
        bias,
        folded_weight,
    }
}
