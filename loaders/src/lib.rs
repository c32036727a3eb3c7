//! Loaders for autograsp: the VTM-VAE decoder checkpoint (safetensors, see
//! `shared/spec/MODEL.md`), camera frames and proprioception histories.
//!
//! Everything here validates strictly and reports a [`LoadError`] that names
//! the file, the key and the expected and actual value.
//!
//! [`plan`] describes the model once from a [`ModelConfig`]
//! ([`ModelPlan`]): the tensor layout, the derived sizes and limits, random
//! initialisation, the weight builder and the engine's executors all read
//! it.

pub mod bounded;
pub mod checkpoint;
pub mod compare;
pub mod config;
pub mod csv;
pub mod error;
pub mod frame;
pub mod init;
pub mod layout;
pub mod plan;
pub mod weights;

pub use checkpoint::{Checkpoint, DType};
pub use compare::{Comparison, compare};
pub use config::ModelConfig;
pub use error::{ConfigError, LoadError, WeightsMismatch, error_chain, escape_controls};
pub use frame::RgbFrame;
pub use plan::ModelPlan;
pub use weights::{
    BasicBlock, ConvBn, DecoderBlock, EncoderBlock, LayerNormParams, Linear, MambaParams,
    ModelWeights, Normalization, Param, ResNet18,
};
