//! Random-weight checkpoints in the contract's layout, for users and
//! benchmarks without a trained model. Scales follow the usual
//! initialisations (Kaiming for convolutions, PyTorch's uniform default for
//! linears, S4D-real `A_log`, inverse-softplus `dt_proj.bias`) and BatchNorm
//! statistics that keep activations in a realistic, finite range.

use std::collections::HashMap;
use std::path::Path;

use half::{bf16, f16};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use safetensors::tensor::TensorView;

use crate::checkpoint::DType;
use crate::config::ModelConfig;
use crate::error::{ConfigError, LoadError};
use crate::layout;
use crate::plan::{TensorRole, TensorSpec};

/// One named tensor of a checkpoint being written, values in F32.
#[derive(Debug, Clone)]
pub struct NamedTensor {
    /// The safetensors key.
    pub name: String,
    /// The shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// Random values for every tensor of the contract, deterministic in `seed`.
/// Fails, before anything is allocated, when `cfg` is outside the limits of
/// [`crate::config`].
pub fn random_tensors(cfg: &ModelConfig, seed: u64) -> Result<Vec<NamedTensor>, ConfigError> {
    let mut rng = StdRng::seed_from_u64(seed);
    Ok(layout::expected_tensors(cfg)?
        .into_iter()
        .map(|spec| {
            let data = random_values(&spec, cfg, &mut rng);
            NamedTensor {
                name: spec.name,
                shape: spec.shape,
                data,
            }
        })
        .collect())
}

/// [`random_tensors`], with a configuration error reported against `path`.
fn random_tensors_for(
    path: &Path,
    cfg: &ModelConfig,
    seed: u64,
) -> Result<Vec<NamedTensor>, LoadError> {
    random_tensors(cfg, seed).map_err(|error| LoadError::Config {
        path: path.to_path_buf(),
        error,
    })
}

fn uniform(rng: &mut StdRng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
}

fn normal(rng: &mut StdRng, n: usize, mean: f32, std: f32) -> Vec<f32> {
    let dist = Normal::new(mean, std).expect("finite std");
    (0..n).map(|_| dist.sample(rng)).collect()
}

/// Values for one tensor, chosen by its role in the plan.
fn random_values(spec: &TensorSpec, cfg: &ModelConfig, rng: &mut StdRng) -> Vec<f32> {
    let shape = &spec.shape;
    let n: usize = shape.iter().product();
    let fan_in = shape
        .get(1..)
        .map(|s| s.iter().product::<usize>())
        .unwrap_or(1)
        .max(1);
    let (di, ns) = (cfg.d_inner(), cfg.d_state);
    match spec.role {
        TensorRole::ConvWeight => normal(rng, n, 0.0, (2.0 / fan_in as f32).sqrt()),
        // Smaller gains on the residual branch keep the stack's variance bounded.
        TensorRole::BnWeight { residual_branch } => (0..n)
            .map(|_| rng.random_range(if residual_branch { 0.2..0.5 } else { 0.5..1.0 }))
            .collect(),
        TensorRole::BnBias => normal(rng, n, 0.0, 0.1),
        TensorRole::BnMean => normal(rng, n, 0.0, 0.2),
        TensorRole::BnVar => (0..n).map(|_| rng.random_range(0.5..2.0)).collect(),
        TensorRole::PosEmbed => normal(rng, n, 0.0, 0.02),
        TensorRole::ActionQueries => normal(rng, n, 0.0, 1.0),
        TensorRole::ProprioMean => (0..n)
            .map(|i| if i < cfg.joints { 30.0 } else { 200.0 })
            .collect(),
        TensorRole::ProprioStd => (0..n)
            .map(|i| if i < cfg.joints { 20.0 } else { 150.0 })
            .collect(),
        TensorRole::ActionMean => (0..n).map(|i| if i == 5 { -30.0 } else { 30.0 }).collect(),
        TensorRole::ActionStd => vec![20.0; n],
        TensorRole::ALog => (0..di)
            .flat_map(|_| (1..=ns).map(|s| (s as f32).ln()))
            .collect(),
        TensorRole::Skip => vec![1.0; n],
        TensorRole::DtProjBias => (0..n)
            .map(|_| {
                // dt log-uniform in [1e-3, 1e-1]; bias = softplus⁻¹(dt).
                let dt = (rng.random_range(1e-3f32.ln()..1e-1f32.ln())).exp();
                dt + (-(-dt).exp_m1()).ln()
            })
            .collect(),
        TensorRole::NormWeight => normal(rng, n, 1.0, 0.05),
        TensorRole::NormBias => normal(rng, n, 0.0, 0.02),
        TensorRole::DtProjWeight => uniform(rng, n, (cfg.dt_rank as f32).powf(-0.5)),
        TensorRole::LinearWeight
        | TensorRole::LinearBias
        | TensorRole::Conv1dWeight
        | TensorRole::Conv1dBias => uniform(rng, n, 1.0 / (fan_in as f32).sqrt()),
    }
}

fn encode(dtype: DType, data: &[f32]) -> Vec<u8> {
    match dtype {
        DType::F32 => data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F16 => data
            .iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect(),
        DType::BF16 => data
            .iter()
            .flat_map(|v| bf16::from_f32(*v).to_le_bytes())
            .collect(),
    }
}

/// Write `tensors` as a checkpoint for `cfg`, storing weights as `dtype`
/// (the `norm.*` statistics always as F32, as the contract says).
pub fn write_checkpoint(
    path: impl AsRef<Path>,
    cfg: &ModelConfig,
    tensors: &[NamedTensor],
    dtype: DType,
) -> Result<(), LoadError> {
    let path = path.as_ref();
    let bytes = serialize_checkpoint(path, cfg, tensors, dtype)?;
    write_new_file(path, &bytes)
}

/// Write `bytes` to a file that does not exist yet: an existing name (a
/// file, or a symbolic link, dangling or not) is refused, so nothing is
/// written through a link or over a file this program did not create. A
/// failed write removes the partial file it created.
fn write_new_file(path: &Path, bytes: &[u8]) -> Result<(), LoadError> {
    use std::io::Write;
    let write_err = |e: std::io::Error| LoadError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut file = match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            return Err(LoadError::Write {
                path: path.to_path_buf(),
                reason: "it already exists (a checkpoint is never written over an existing file or through a link; remove it or choose another name)".into(),
            });
        }
        Err(e) => return Err(write_err(e)),
    };
    if let Err(e) = file.write_all(bytes).and_then(|()| file.sync_all()) {
        drop(file);
        let _ = std::fs::remove_file(path);
        return Err(write_err(e));
    }
    Ok(())
}

/// The safetensors bytes of a checkpoint (see [`write_checkpoint`]); `path`
/// names it in errors.
pub fn serialize_checkpoint(
    path: &Path,
    cfg: &ModelConfig,
    tensors: &[NamedTensor],
    dtype: DType,
) -> Result<Vec<u8>, LoadError> {
    let encoded: Vec<(String, DType, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|t| {
            let dt = if t.name.starts_with("norm.") {
                DType::F32
            } else {
                dtype
            };
            (t.name.clone(), dt, t.shape.clone(), encode(dt, &t.data))
        })
        .collect();
    let write_err = |reason: String| LoadError::Write {
        path: path.to_path_buf(),
        reason,
    };
    let views = encoded
        .iter()
        .map(|(name, dt, shape, bytes)| {
            TensorView::new(dt.to_safetensors(), shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| write_err(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta: HashMap<String, String> = cfg.to_metadata();
    safetensors::serialize(views, Some(meta)).map_err(|e| write_err(e.to_string()))
}

/// A validated random-weight model for `cfg` built in memory, with weights
/// rounded through `dtype` exactly as a checkpoint written by `init` would be.
pub fn random_weights(
    cfg: &ModelConfig,
    seed: u64,
    dtype: DType,
) -> Result<crate::ModelWeights, LoadError> {
    let name = Path::new("<random weights>");
    let bytes = serialize_checkpoint(name, cfg, &random_tensors_for(name, cfg, seed)?, dtype)?;
    crate::ModelWeights::from_checkpoint(&crate::Checkpoint::from_bytes(name, bytes)?)
}

/// Write a random-weight checkpoint for `cfg` (see [`random_tensors`]).
pub fn write_random_checkpoint(
    path: impl AsRef<Path>,
    cfg: &ModelConfig,
    seed: u64,
    dtype: DType,
) -> Result<(), LoadError> {
    let path = path.as_ref();
    write_checkpoint(path, cfg, &random_tensors_for(path, cfg, seed)?, dtype)
}
