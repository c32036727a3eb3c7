//! Linear layers, `y = x Wᵀ + b`, with the weight pre-transposed to
//! `[in, out]` so the product is a plain row-major GEMM.

use autograsp_loaders::Linear;

use super::gemm::matmul;
use super::{need, same};
use crate::error::EngineError;

/// A linear layer packed for the CPU: `weight_t` is `[in, out]`.
#[derive(Debug, Clone)]
pub struct LinearWeights {
    /// Input features.
    pub in_features: usize,
    /// Output features.
    pub out_features: usize,
    /// `Wᵀ`, row-major `[in, out]`.
    pub weight_t: Vec<f32>,
    /// `[out]`.
    pub bias: Option<Vec<f32>>,
}

impl LinearWeights {
    /// Pack a loaded `[out, in]` linear layer.
    pub fn from_params(linear: &Linear) -> Self {
        let (out_f, in_f) = (linear.out_features(), linear.in_features());
        Self::from_rows(
            &linear.weight.data,
            out_f,
            in_f,
            linear.bias.as_ref().map(|b| b.data.clone()),
        )
    }

    /// Pack a row-major `[out, in]` weight.
    pub fn from_rows(
        weight: &[f32],
        out_features: usize,
        in_features: usize,
        bias: Option<Vec<f32>>,
    ) -> Self {
        let mut weight_t = vec![0.0; in_features * out_features];
        for o in 0..out_features {
            for i in 0..in_features {
                weight_t[i * out_features + o] = weight[o * in_features + i];
            }
        }
        Self {
            in_features,
            out_features,
            weight_t,
            bias,
        }
    }
}

/// `out[r] = x[r] Wᵀ + b` for `rows` rows of `x` (`rows×in` → `rows×out`).
/// Operands too small for `rows`, or a bias of another width, are an
/// [`EngineError::Shape`] (nothing is written).
pub fn linear(
    x: &[f32],
    rows: usize,
    w: &LinearWeights,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let out = check(x, rows, w, out)?;
    match &w.bias {
        Some(b) => {
            for row in out.chunks_exact_mut(w.out_features) {
                row.copy_from_slice(b);
            }
        }
        None => out.fill(0.0),
    }
    matmul(
        rows,
        w.out_features,
        w.in_features,
        x,
        &w.weight_t,
        out,
        true,
    )
}

/// `out[r] += x[r] Wᵀ (+ b)`: a linear layer added onto `out` (residuals),
/// with the checks of [`linear`].
pub fn linear_accumulate(
    x: &[f32],
    rows: usize,
    w: &LinearWeights,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let out = check(x, rows, w, out)?;
    if let Some(b) = &w.bias {
        for row in out.chunks_exact_mut(w.out_features) {
            row.iter_mut().zip(b).for_each(|(o, b)| *o += b);
        }
    }
    matmul(
        rows,
        w.out_features,
        w.in_features,
        x,
        &w.weight_t,
        out,
        true,
    )
}

/// The first `rows·out` values of `out`, after checking every operand of a
/// linear call.
fn check<'o>(
    x: &[f32],
    rows: usize,
    w: &LinearWeights,
    out: &'o mut [f32],
) -> Result<&'o mut [f32], EngineError> {
    let (i, o) = (w.in_features, w.out_features);
    let weights = i.saturating_mul(o);
    same(
        "linear",
        "weight values (in × out)",
        weights,
        w.weight_t.len(),
    )?;
    if let Some(b) = &w.bias {
        same("linear", "bias values", o, b.len())?;
    }
    need(
        "linear",
        "input values (at least)",
        rows.checked_mul(i),
        x.len(),
    )?;
    let n = rows.checked_mul(o);
    need("linear", "output values (at least)", n, out.len())?;
    Ok(&mut out[..n.unwrap_or(0)])
}
