//! Reading a checkpoint for the model plan: every tensor checked against
//! the plan's list (name, shape, dtype, finite values), then handed to the
//! plan steps, which each take their own ([`Tensors`]) into the typed
//! weights declared beside them in [`crate::plan`] (re-exported here);
//! BatchNorm is folded into the convolutions ([`fold_batch_norm`]).
//!
//! Layouts stay PyTorch's (row-major, `[out, in]` for linear weights,
//! `[Cout, Cin, kh, kw]` for convolutions); engines repack as they need.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use crate::checkpoint::{Checkpoint, DType};
use crate::config::ModelConfig;
use crate::error::{LoadError, WeightsMismatch};
use crate::layout;
pub use crate::plan::{
    BasicBlock, DecoderBlock, EncoderBlock, HeadParams, LayerNormParams, Linear, MambaParams,
    ModelWeights, Normalization, ResNet18, TokenParams,
};
use crate::plan::{ModelPlan, TensorRole, TensorSpec};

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
    /// A tensor with no shape and no values.
    fn empty() -> Self {
        Self {
            shape: Vec::new(),
            data: Vec::new(),
            dtype: DType::F32,
        }
    }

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

impl ModelWeights {
    /// Open, validate and load a checkpoint file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LoadError> {
        Self::from_checkpoint(&Checkpoint::open(path)?)
    }

    /// Validate every key of `ckpt` against the contract (the model plan's
    /// tensor list) and build the model from the plan.
    pub fn from_checkpoint(ckpt: &Checkpoint) -> Result<Self, LoadError> {
        let path = ckpt.path();
        let config = ModelConfig::from_metadata(path, ckpt.metadata())?;
        let plan = ModelPlan::new(&config).map_err(|error| LoadError::Config {
            path: path.to_path_buf(),
            error,
        })?;
        let expected = plan.tensors_by_part();
        let names: Vec<TensorSpec> = expected.iter().map(|(_, t)| t.clone()).collect();
        check_names(ckpt, &names)?;
        let loaded = read_tensors(ckpt, &expected)?;
        let mut t = Tensors {
            tensors: loaded.tensors,
            eps: config.batch_norm_eps,
            path,
        };
        plan.load_weights(&mut t, loaded.parameter_counts, loaded.dtype_counts)
    }
}

impl ModelWeights {
    /// Check every tensor against `plan` (which should be the plan of
    /// [`ModelWeights::config`]): shapes, lengths, biases where the plan
    /// has them, each convolution's window and the block structure. A
    /// loaded model always passes; weights assembled in code may not.
    pub fn check_plan(&self, plan: &ModelPlan) -> Result<(), WeightsMismatch> {
        plan.check_weights(self)
    }
}

/// A held tensor's shape (`None` for a statistics vector, held as a plain
/// vector) and length (`None` for an absent bias), as a plan step's check
/// compares it with its tensor list.
pub(crate) type Held<'a> = (Option<&'a [usize]>, Option<usize>);

/// A held [`Param`].
pub(crate) fn held(p: &Param) -> Held<'_> {
    (Some(p.shape.as_slice()), Some(p.data.len()))
}

/// A held optional bias (`(None, None)` when absent).
pub(crate) fn held_bias(p: &Option<Param>) -> Held<'_> {
    p.as_ref().map_or((None, None), held)
}

/// Each held tensor against its spec, in the step's list order: the first
/// that differs in shape or length is the error, naming its key.
pub(crate) fn check_held(specs: &[TensorSpec], held: &[Held<'_>]) -> Result<(), WeightsMismatch> {
    if specs.len() != held.len() {
        let (e, a) = (specs.len(), held.len());
        let part = specs.first().map_or("model", |s| s.name.as_str());
        return Err(WeightsMismatch {
            tensor: part.to_string(),
            expected: format!("{e} tensors"),
            actual: format!("{a} tensors"),
        });
    }
    for (spec, &(shape, len)) in specs.iter().zip(held) {
        let want = spec.checked_len();
        if shape.is_some_and(|s| s != spec.shape.as_slice()) || want != len {
            let actual = match (shape, len) {
                (Some(s), Some(n)) => format!("shape {s:?} with {n} values"),
                (None, Some(n)) => format!("{n} values"),
                _ => "no tensor".into(),
            };
            return Err(WeightsMismatch {
                tensor: spec.name.clone(),
                expected: format!("shape {:?}", spec.shape),
                actual,
            });
        }
    }
    Ok(())
}

/// Every key of `ckpt` is in `expected`, or a BatchNorm counter of the
/// contract ([`check_counter`]); anything else is an unknown tensor.
fn check_names(ckpt: &Checkpoint, expected: &[TensorSpec]) -> Result<(), LoadError> {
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
            path: ckpt.path().to_path_buf(),
            key: name,
            shape,
        });
    }
    Ok(())
}

/// The checked tensors of a checkpoint and what they hold.
struct Loaded {
    tensors: HashMap<String, Param>,
    parameter_counts: Vec<(layout::Part, usize)>,
    dtype_counts: Vec<(DType, usize)>,
}

/// Read and check every tensor of `expected` ([`read_tensor`]), counting
/// parameters per part and tensors per stored dtype.
fn read_tensors(
    ckpt: &Checkpoint,
    expected: &[(layout::Part, TensorSpec)],
) -> Result<Loaded, LoadError> {
    let mut tensors: HashMap<String, Param> = HashMap::with_capacity(expected.len());
    let mut parts: HashMap<layout::Part, usize> = HashMap::new();
    let mut dtypes: HashMap<DType, usize> = HashMap::new();
    for (part, spec) in expected {
        let param = read_tensor(ckpt, spec)?;
        *parts.entry(*part).or_default() += param.len();
        *dtypes.entry(param.dtype).or_default() += 1;
        tensors.insert(spec.name.clone(), param);
    }
    let mut parameter_counts: Vec<_> = parts.into_iter().collect();
    parameter_counts.sort();
    let mut dtype_counts: Vec<_> = dtypes.into_iter().collect();
    dtype_counts.sort_by_key(|(d, _)| d.to_string());
    Ok(Loaded {
        tensors,
        parameter_counts,
        dtype_counts,
    })
}

/// One tensor of the contract: present, of the expected shape, F32 for the
/// `norm.*` statistics, finite, positive for a `std` and not negative for
/// a BatchNorm `running_var` (zero, a dead channel's variance, is kept:
/// the metadata's `batch_norm_eps` is positive, so `var + eps` is too).
fn read_tensor(ckpt: &Checkpoint, spec: &TensorSpec) -> Result<Param, LoadError> {
    let path = ckpt.path();
    let missing = || LoadError::MissingTensor {
        path: path.to_path_buf(),
        key: spec.name.clone(),
        expected: spec.shape.clone(),
    };
    let raw = ckpt.raw(&spec.name).ok_or_else(missing)?;
    if raw.shape != spec.shape.as_slice() {
        return Err(LoadError::ShapeMismatch {
            path: path.to_path_buf(),
            key: spec.name.clone(),
            expected: spec.shape.clone(),
            actual: raw.shape.to_vec(),
        });
    }
    let (data, dtype) = ckpt.read_f32(&spec.name)?.ok_or_else(missing)?;
    let statistic = matches!(
        spec.role,
        TensorRole::ProprioMean
            | TensorRole::ProprioStd
            | TensorRole::ActionMean
            | TensorRole::ActionStd
    );
    if statistic && dtype != DType::F32 {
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
    if matches!(spec.role, TensorRole::ProprioStd | TensorRole::ActionStd)
        && let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| **v <= 0.0)
    {
        return Err(LoadError::NonPositiveStd {
            path: path.to_path_buf(),
            key: spec.name.clone(),
            index,
            value,
        });
    }
    if matches!(spec.role, TensorRole::BnVar)
        && let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| **v < 0.0)
    {
        return Err(LoadError::NegativeVariance {
            path: path.to_path_buf(),
            key: spec.name.clone(),
            index,
            value,
        });
    }
    Ok(Param {
        shape: spec.shape.clone(),
        data,
        dtype,
    })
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

/// The checked tensors of a checkpoint, which each plan step takes its own
/// tensors from (by its own tensor list) as it builds its typed weights.
pub struct Tensors<'a> {
    tensors: HashMap<String, Param>,
    /// The metadata's BatchNorm epsilon, for folding.
    pub(crate) eps: f32,
    path: &'a Path,
}

impl Tensors<'_> {
    /// The tensor of `spec` (every tensor was read and checked against the
    /// same plan's list, so each a step asks for is present once).
    fn take_one(&mut self, spec: &TensorSpec) -> Result<Param, LoadError> {
        self.tensors
            .remove(&spec.name)
            .ok_or_else(|| LoadError::MissingTensor {
                path: self.path.to_path_buf(),
                key: spec.name.clone(),
                expected: spec.shape.clone(),
            })
    }

    /// The tensors of a fixed list, in its order.
    pub(crate) fn take_n<const N: usize>(
        &mut self,
        specs: &[TensorSpec; N],
    ) -> Result<[Param; N], LoadError> {
        let mut error = None;
        let taken = specs.each_ref().map(|spec| {
            self.take_one(spec).unwrap_or_else(|e| {
                error.get_or_insert(e);
                Param::empty()
            })
        });
        match error {
            Some(e) => Err(e),
            None => Ok(taken),
        }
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
