//! The model configuration read from a checkpoint's `__metadata__`
//! (MODEL.md, "Sizes").

use std::collections::HashMap;
use std::path::Path;

use crate::error::LoadError;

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
const INT_KEYS: [&str; 14] = [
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

    /// ResNet-18 output rows, `ceil(H/32)`.
    pub fn feat_h(&self) -> usize {
        self.image_height.div_ceil(32)
    }

    /// ResNet-18 output columns, `ceil(W/32)`.
    pub fn feat_w(&self) -> usize {
        self.image_width.div_ceil(32)
    }

    /// Number of image tokens, `Hf*Wf`.
    pub fn image_tokens(&self) -> usize {
        self.feat_h() * self.feat_w()
    }

    /// Mamba inner width, `E*d`.
    pub fn d_inner(&self) -> usize {
        self.expand * self.d_model
    }

    /// Proprioception width, `J+F`.
    pub fn proprio_width(&self) -> usize {
        self.joints + self.forces
    }

    /// Encoder sequence length, `1 + p + Hf*Wf`.
    pub fn l1(&self) -> usize {
        1 + self.history + self.image_tokens()
    }

    /// Decoder sequence length, `L1 + k`.
    pub fn l2(&self) -> usize {
        self.l1() + self.chunk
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
        for (slot, key) in ints.iter_mut().zip(INT_KEYS) {
            let raw = get(key)?;
            *slot = raw
                .trim()
                .parse::<usize>()
                .ok()
                .filter(|v| *v > 0)
                .ok_or_else(|| bad(key, "a positive decimal integer", raw))?;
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
        Ok(Self {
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
        })
    }

    /// The metadata map that [`ModelConfig::from_metadata`] reads back.
    pub fn to_metadata(&self) -> HashMap<String, String> {
        let ints = [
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
        ];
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
