//! The model configuration read from a checkpoint's `__metadata__`
//! (MODEL.md, "Sizes").

use std::collections::HashMap;
use std::path::Path;

use crate::error::{ConfigError, LoadError};
use crate::plan::{self, BackbonePlan, BufferPlan, Dims};

/// Largest `image_height` and `image_width` (rows and columns of the model
/// input frame). Real cameras give at most 4K; the paper uses 240×320.
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Largest `d_model` (token width; the paper's is 512).
pub const MAX_D_MODEL: usize = 8192;
/// Largest `d_state` (SSM state size; the paper's is 16). Also the GPU
/// scan's workgroup limit.
pub const MAX_D_STATE: usize = 256;
/// Largest `d_conv` (causal conv kernel; the paper's is 4).
pub const MAX_D_CONV: usize = 64;
/// Largest `expand` (`d_inner = expand·d_model`; the paper's is 2).
pub const MAX_EXPAND: usize = 16;
/// Largest `dt_rank` in absolute terms; it must also be at most `d_model`
/// (the paper's is `ceil(d_model/16)`).
pub const MAX_DT_RANK: usize = MAX_D_MODEL;
/// Largest `n_encoder_layers` and `n_decoder_layers` (blocks per stack; the
/// paper has 4 and 6).
pub const MAX_BLOCKS: usize = 64;
/// Largest `history` (proprioception samples; the paper's is 30).
pub const MAX_HISTORY: usize = 4096;
/// Largest `chunk` (predicted actions; the paper's is 20).
pub const MAX_CHUNK: usize = 4096;
/// Largest `latent_dim` (the paper's is 32).
pub const MAX_LATENT_DIM: usize = 4096;
/// Largest `joints` (the Ability Hand has 6).
pub const MAX_JOINTS: usize = 64;
/// Largest `forces` (the Ability Hand has 30 fingertip sensors).
pub const MAX_FORCES: usize = 256;
/// Largest total parameter count (every tensor of the contract, running
/// statistics included): 2 GiB of F32 weights. The paper's model has about
/// 27 million.
pub const MAX_PARAMETERS: usize = 1 << 29;
/// Largest planned activation memory of one step in bytes (see
/// [`ModelConfig::planned_activation_floats`]): 2 GiB.
pub const MAX_ACTIVATION_BYTES: usize = 2 << 30;

/// Value of the `format` metadata key.
pub const FORMAT: &str = "vtm-vae-decoder";
/// Value of the `version` metadata key.
pub const VERSION: &str = "1";

/// Every size of the VTM-VAE decoder, as stored in the checkpoint metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelConfig {
    /// Model input frame rows (H).
    pub image_height: usize,
    /// Model input frame columns (W).
    pub image_width: usize,
    /// Token width (d).
    pub d_model: usize,
    /// SSM state size (N).
    pub d_state: usize,
    /// Causal depthwise conv kernel (K).
    pub d_conv: usize,
    /// Inner expansion (E), `d_inner = E*d`.
    pub expand: usize,
    /// Rank of the Δ projection (R).
    pub dt_rank: usize,
    /// Bidirectional Mamba blocks (N1).
    pub n_encoder_layers: usize,
    /// Prefix bidirectional Mamba blocks (N2).
    pub n_decoder_layers: usize,
    /// Proprioception samples (p).
    pub history: usize,
    /// Predicted future actions (k).
    pub chunk: usize,
    /// Latent size (Z).
    pub latent_dim: usize,
    /// Joint positions (J).
    pub joints: usize,
    /// Fingertip force sensors (F).
    pub forces: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f32,
    /// BatchNorm epsilon.
    pub batch_norm_eps: f32,
}

/// The integer metadata keys, in the order of MODEL.md's table.
pub const INT_KEYS: [&str; 14] = [
    "image_height",
    "image_width",
    "d_model",
    "d_state",
    "d_conv",
    "expand",
    "dt_rank",
    "n_encoder_layers",
    "n_decoder_layers",
    "history",
    "chunk",
    "latent_dim",
    "joints",
    "forces",
];

/// The upper limit of each key of [`INT_KEYS`], in the same order (every
/// key's lower limit is 1; `dt_rank` is also at most `d_model`).
pub const INT_LIMITS: [usize; 14] = [
    MAX_IMAGE_SIDE,
    MAX_IMAGE_SIDE,
    MAX_D_MODEL,
    MAX_D_STATE,
    MAX_D_CONV,
    MAX_EXPAND,
    MAX_DT_RANK,
    MAX_BLOCKS,
    MAX_BLOCKS,
    MAX_HISTORY,
    MAX_CHUNK,
    MAX_LATENT_DIM,
    MAX_JOINTS,
    MAX_FORCES,
];

/// Every size derived from a configuration, computed with checked
/// arithmetic by [`ModelConfig::derived`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DerivedSizes {
    /// ResNet-18 output rows, `ceil(H/32)`.
    pub feat_h: usize,
    /// ResNet-18 output columns, `ceil(W/32)`.
    pub feat_w: usize,
    /// Image tokens, `Hf·Wf`.
    pub image_tokens: usize,
    /// Mamba inner width, `E·d`.
    pub d_inner: usize,
    /// Proprioception width, `J+F`.
    pub proprio_width: usize,
    /// Encoder sequence length, `1 + p + Hf·Wf`.
    pub l1: usize,
    /// Decoder sequence length, `L1 + k`.
    pub l2: usize,
    /// Elements of every tensor of the contract together.
    pub parameters: usize,
    /// Elements of the largest backbone activation (the stem output for
    /// frames of 32 pixels or more per side).
    pub largest_backbone_activation: usize,
    /// Floats of every buffer a step plans (see
    /// [`ModelConfig::planned_activation_floats`]).
    pub activation_floats: usize,
    /// `activation_floats · 4`.
    pub activation_bytes: usize,
}

impl ModelConfig {
    /// The paper's model: 240×320 frames, d = 512, 4 + 6 blocks, p = 30, k = 20.
    pub fn paper() -> Self {
        Self::paper_with_d_model(512)
    }

    /// The paper's shape with another token width (dt_rank follows `ceil(d/16)`).
    pub fn paper_with_d_model(d_model: usize) -> Self {
        Self {
            image_height: 240,
            image_width: 320,
            d_model,
            d_state: 16,
            d_conv: 4,
            expand: 2,
            dt_rank: d_model.div_ceil(16),
            n_encoder_layers: 4,
            n_decoder_layers: 6,
            history: 30,
            chunk: 20,
            latent_dim: 32,
            joints: 6,
            forces: 30,
            layer_norm_eps: 1e-5,
            batch_norm_eps: 1e-5,
        }
    }

    /// The `tiny` fixture's shape: 64×80 frames, d = 32, 2 + 2 blocks.
    pub fn tiny() -> Self {
        Self {
            image_height: 64,
            image_width: 80,
            d_model: 32,
            d_state: 8,
            d_conv: 4,
            expand: 2,
            dt_rank: 2,
            n_encoder_layers: 2,
            n_decoder_layers: 2,
            history: 4,
            chunk: 5,
            latent_dim: 8,
            joints: 6,
            forces: 30,
            layer_norm_eps: 1e-5,
            batch_norm_eps: 1e-5,
        }
    }

    /// Set the token width, keeping `dt_rank = ceil(d/16)`.
    pub fn with_d_model(mut self, d_model: usize) -> Self {
        self.d_model = d_model;
        self.dt_rank = d_model.div_ceil(16);
        self
    }

    // The accessors below are exact for a configuration that passed
    // [`ModelConfig::validate`] (every checkpoint the loaders return). On
    // other values they saturate instead of wrapping, so an unchecked size
    // can never come out small; [`ModelConfig::derived`] is the checked form.

    /// ResNet-18 output rows, `ceil(H/32)` (the backbone plan's output
    /// side, [`BackbonePlan::output_side`]).
    pub fn feat_h(&self) -> usize {
        BackbonePlan::output_side(self.image_height)
    }

    /// ResNet-18 output columns, `ceil(W/32)` (see [`ModelConfig::feat_h`]).
    pub fn feat_w(&self) -> usize {
        BackbonePlan::output_side(self.image_width)
    }

    /// Number of image tokens, `Hf*Wf`.
    pub fn image_tokens(&self) -> usize {
        self.feat_h().saturating_mul(self.feat_w())
    }

    /// Mamba inner width, `E*d`.
    pub fn d_inner(&self) -> usize {
        self.expand.saturating_mul(self.d_model)
    }

    /// Proprioception width, `J+F`.
    pub fn proprio_width(&self) -> usize {
        self.joints.saturating_add(self.forces)
    }

    /// Encoder sequence length, `1 + p + Hf*Wf`.
    pub fn l1(&self) -> usize {
        1usize
            .saturating_add(self.history)
            .saturating_add(self.image_tokens())
    }

    /// Decoder sequence length, `L1 + k`.
    pub fn l2(&self) -> usize {
        self.l1().saturating_add(self.chunk)
    }

    /// The integer sizes in the order of [`INT_KEYS`].
    pub fn int_values(&self) -> [usize; 14] {
        [
            self.image_height,
            self.image_width,
            self.d_model,
            self.d_state,
            self.d_conv,
            self.expand,
            self.dt_rank,
            self.n_encoder_layers,
            self.n_decoder_layers,
            self.history,
            self.chunk,
            self.latent_dim,
            self.joints,
            self.forces,
        ]
    }

    /// Check every size against its documented limit (the `MAX_*`
    /// constants of this module) and every derived size against overflow,
    /// [`MAX_PARAMETERS`] and [`MAX_ACTIVATION_BYTES`]. Nothing is allocated
    /// from a size before this passes.
    pub fn validate(&self) -> Result<DerivedSizes, ConfigError> {
        for ((key, value), max) in INT_KEYS.into_iter().zip(self.int_values()).zip(INT_LIMITS) {
            if !(1..=max).contains(&value) {
                return Err(ConfigError::OutOfRange {
                    key,
                    value,
                    min: 1,
                    max,
                    why: "the documented limit of the loaders",
                });
            }
        }
        if self.dt_rank > self.d_model {
            return Err(ConfigError::OutOfRange {
                key: "dt_rank",
                value: self.dt_rank,
                min: 1,
                max: self.d_model,
                why: "dt_rank is at most d_model",
            });
        }
        let sizes = self.derived()?;
        if sizes.parameters > MAX_PARAMETERS {
            return Err(ConfigError::TooLarge {
                what: "the parameter count",
                value: sizes.parameters,
                limit: MAX_PARAMETERS,
                inputs: self.describe(),
            });
        }
        if sizes.activation_bytes > MAX_ACTIVATION_BYTES {
            return Err(ConfigError::TooLarge {
                what: "the planned activation bytes of one step",
                value: sizes.activation_bytes,
                limit: MAX_ACTIVATION_BYTES,
                inputs: format!(
                    "{}; largest backbone activation {} floats",
                    self.describe(),
                    sizes.largest_backbone_activation
                ),
            });
        }
        Ok(sizes)
    }

    /// Every key and value, `key = value, …`, for error messages.
    pub(crate) fn describe(&self) -> String {
        INT_KEYS
            .iter()
            .zip(self.int_values())
            .map(|(k, v)| format!("{k} = {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Every derived size, read off the model plan's parts with checked
    /// arithmetic: an overflow is an error naming the size and the keys it
    /// comes from. Does not check limits (see [`ModelConfig::validate`]),
    /// and builds nothing per block, so it is safe on any value.
    pub fn derived(&self) -> Result<DerivedSizes, ConfigError> {
        let all = || self.describe();
        let backbone = BackbonePlan::new(self.image_height, self.image_width)?;
        let dims = Dims::new(self, &backbone)?;
        let parameters = plan::parameter_count(&dims, &backbone, &all)?;
        let buffers = BufferPlan::new(&dims, &backbone, &all)?;
        Ok(DerivedSizes {
            feat_h: dims.feat_h,
            feat_w: dims.feat_w,
            image_tokens: dims.image_tokens,
            d_inner: dims.d_inner,
            proprio_width: dims.proprio_width,
            l1: dims.l1,
            l2: dims.l2,
            parameters,
            largest_backbone_activation: buffers.largest_activation,
            activation_floats: buffers.activation_floats,
            activation_bytes: buffers.activation_bytes,
        })
    }

    /// Floats of the buffers one step plans: the frame, four buffers of the
    /// largest backbone activation, the gathered features and history, two
    /// `L2×d` sequences, one Mamba layer's scratch (`L2·(6·d_inner + R + 2N)`)
    /// and the actions. `None` when it overflows.
    pub fn planned_activation_floats(&self) -> Option<usize> {
        self.derived().ok().map(|s| s.activation_floats)
    }

    /// Read and validate the configuration from safetensors metadata.
    pub fn from_metadata(
        path: &Path,
        metadata: Option<&HashMap<String, String>>,
    ) -> Result<Self, LoadError> {
        let empty = HashMap::new();
        let meta = metadata.unwrap_or(&empty);
        let get = |key: &str| {
            meta.get(key).ok_or_else(|| LoadError::MissingMetadata {
                path: path.to_path_buf(),
                key: key.to_string(),
            })
        };
        let bad = |key: &str, expected: &str, actual: &str| LoadError::BadMetadata {
            path: path.to_path_buf(),
            key: key.to_string(),
            expected: expected.to_string(),
            actual: actual.to_string(),
        };
        let format = get("format")?;
        if format != FORMAT {
            return Err(bad("format", &format!("{FORMAT:?}"), format));
        }
        let version = get("version")?;
        if version != VERSION {
            return Err(bad("version", &format!("{VERSION:?}"), version));
        }
        let mut ints = [0usize; INT_KEYS.len()];
        for ((slot, key), max) in ints.iter_mut().zip(INT_KEYS).zip(INT_LIMITS) {
            let raw = get(key)?;
            *slot = raw
                .trim()
                .parse::<usize>()
                .ok()
                .filter(|v| (1..=max).contains(v))
                .ok_or_else(|| {
                    bad(
                        key,
                        &format!("a positive decimal integer at most {max}"),
                        raw,
                    )
                })?;
        }
        let float = |key: &str| -> Result<f32, LoadError> {
            let raw = get(key)?;
            raw.trim()
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0)
                .ok_or_else(|| bad(key, "a positive finite number", raw))
        };
        let [
            image_height,
            image_width,
            d_model,
            d_state,
            d_conv,
            expand,
            dt_rank,
            n_encoder_layers,
            n_decoder_layers,
            history,
            chunk,
            latent_dim,
            joints,
            forces,
        ] = ints;
        let cfg = Self {
            image_height,
            image_width,
            d_model,
            d_state,
            d_conv,
            expand,
            dt_rank,
            n_encoder_layers,
            n_decoder_layers,
            history,
            chunk,
            latent_dim,
            joints,
            forces,
            layer_norm_eps: float("layer_norm_eps")?,
            batch_norm_eps: float("batch_norm_eps")?,
        };
        cfg.validate().map_err(|error| LoadError::Config {
            path: path.to_path_buf(),
            error,
        })?;
        Ok(cfg)
    }

    /// The metadata map that [`ModelConfig::from_metadata`] reads back.
    pub fn to_metadata(&self) -> HashMap<String, String> {
        let ints = self.int_values();
        let mut meta: HashMap<String, String> = INT_KEYS
            .iter()
            .zip(ints)
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        meta.insert("format".into(), FORMAT.into());
        meta.insert("version".into(), VERSION.into());
        meta.insert(
            "layer_norm_eps".into(),
            format!("{:e}", self.layer_norm_eps),
        );
        meta.insert(
            "batch_norm_eps".into(),
            format!("{:e}", self.batch_norm_eps),
        );
        meta
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_sequence_lengths() {
        let c = ModelConfig::paper();
        assert_eq!((c.feat_h(), c.feat_w()), (8, 10));
        assert_eq!((c.l1(), c.l2(), c.dt_rank), (111, 131, 32));
    }

    #[test]
    fn metadata_round_trip() {
        let c = ModelConfig::tiny();
        let back = ModelConfig::from_metadata(Path::new("x"), Some(&c.to_metadata())).unwrap();
        assert_eq!(c, back);
    }
}
