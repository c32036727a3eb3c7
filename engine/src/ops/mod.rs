//! The CPU reference of every op of the decoder, one file per op. Each has a
//! WGSL twin of the same name in `kernels/`. The `*_fast` modules are the
//! optimised CPU twins the decoder runs, each tested against its reference;
//! they call the micro-kernels of a table of [`kernels`], which [`isa`]
//! names.
//!
//! Layouts: token sequences are row-major `[tokens, channels]`; images and
//! feature maps are row-major HWC `[rows, cols, channels]`.

pub mod activation;
pub mod amx;
pub mod conv1d;
pub mod conv2d;
pub mod conv2d_fast;
pub mod flip;
pub mod gate;
pub mod gemm;
pub mod head;
pub mod image_norm;
pub mod image_norm_fast;
pub mod isa;
pub mod kernels;
pub mod layer_norm;
pub mod layer_norm_fast;
pub mod linear;
pub mod mamba;
pub mod mamba_fast;
pub mod maxpool;
pub mod maxpool_fast;
pub mod scan_order;
pub mod selective_scan;
pub mod selective_scan_fast;
pub mod tokens;
pub mod tokens_fast;
pub mod vmath;
pub mod winograd;

use crate::error::EngineError;

/// `Ok` when an operand of `actual` values holds at least `expected`
/// (`None`: the needed size overflows), else [`EngineError::Shape`] naming
/// `op` and `operand`.
pub(crate) fn need(
    op: &'static str,
    operand: &'static str,
    expected: Option<usize>,
    actual: usize,
) -> Result<(), EngineError> {
    match expected {
        Some(e) if actual >= e => Ok(()),
        e => Err(EngineError::shape(
            op,
            operand,
            e.unwrap_or(usize::MAX),
            actual,
        )),
    }
}

/// `Ok` when `actual == expected`, else [`EngineError::Shape`].
pub(crate) fn same(
    op: &'static str,
    operand: &'static str,
    expected: usize,
    actual: usize,
) -> Result<(), EngineError> {
    if actual == expected {
        Ok(())
    } else {
        Err(EngineError::shape(op, operand, expected, actual))
    }
}

#[cfg(test)]
mod tests {
    use super::layer_norm::NormParams;
    use super::linear::LinearWeights;
    use super::selective_scan::ScanInputs;
    use super::*;

    /// `r` is a shape error for `op`.
    fn shape_err(r: Result<(), EngineError>, op: &str) {
        match r {
            Err(EngineError::Shape { op: got, .. }) => assert_eq!(got, op),
            other => panic!("expected a {op} shape error, got {other:?}"),
        }
    }

    #[test]
    fn bad_calls_are_shape_errors_and_write_nothing() {
        let w = LinearWeights::from_rows(&[1.0; 6], 2, 3, Some(vec![0.5; 2]));
        let mut out = vec![7.0; 4];
        shape_err(linear::linear(&[1.0; 5], 2, &w, &mut out), "linear");
        shape_err(linear::linear(&[1.0; 6], 2, &w, &mut out[..3]), "linear");
        shape_err(
            linear::linear_accumulate(&[1.0; 3], 2, &w, &mut out),
            "linear",
        );
        shape_err(
            gemm::matmul(2, 2, 3, &[1.0; 5], &[1.0; 6], &mut out, false),
            "matmul",
        );
        shape_err(
            gemm::matmul_lda(2, 2, 3, &[1.0; 6], 2, &[1.0; 6], &mut out, false),
            "matmul",
        );
        assert!(out.iter().all(|v| *v == 7.0), "nothing written on error");
        assert!(linear::linear(&[1.0; 6], 2, &w, &mut out).is_ok());
        assert_eq!(out, [3.5; 4]);

        let (g, b) = ([1.0; 4], [0.0; 4]);
        let mut normed = vec![0.0; 8];
        shape_err(
            layer_norm::layer_norm(&[1.0; 7], 2, &g, &b, 1e-5, &mut normed),
            "layer_norm",
        );
        shape_err(
            layer_norm::layer_norm(&[1.0; 8], 2, &g, &b[..3], 1e-5, &mut normed),
            "layer_norm",
        );
        shape_err(
            layer_norm::layer_norm(&[], 0, &[], &[], 1e-5, &mut normed),
            "layer_norm",
        );
        let np = NormParams {
            gamma: &g,
            beta: &b,
        };
        shape_err(
            layer_norm::two_norm(&[1.0; 8], 2, 3, np, np, 1e-5, &mut normed),
            "two_norm",
        );
        let mut x = vec![1.0; 6];
        shape_err(flip::flip(&mut x, 4, 2), "flip");
        shape_err(flip::conditional_flip(&mut x, 4, 2), "flip");
        shape_err(
            image_norm::normalize_imagenet(&[0; 7], &mut [0.0; 7]),
            "normalize_imagenet",
        );
        shape_err(
            image_norm::normalize_imagenet(&[0; 6], &mut [0.0; 5]),
            "normalize_imagenet",
        );
        shape_err(
            tokens::normalize_proprio(&[1.0; 5], &[0.0; 2], &[1.0; 2], &mut [0.0; 6]),
            "normalize_proprio",
        );
        shape_err(
            tokens::normalize_proprio(&[1.0; 4], &[0.0; 2], &[1.0; 1], &mut [0.0; 4]),
            "normalize_proprio",
        );
        shape_err(
            tokens::gather_scan(&[1.0; 8], 2, 2, &[(0, 2)], &mut [0.0; 2]),
            "gather_scan",
        );
        shape_err(
            tokens::gather_scan(&[1.0; 8], 2, 2, &[(2, 0)], &mut [0.0; 2]),
            "gather_scan",
        );
        shape_err(
            head::unnormalize_actions(&[1.0; 5], &[0.0; 2], &[1.0; 2], &mut [0.0; 6]),
            "unnormalize_actions",
        );
        let mut y = vec![1.0; 4];
        shape_err(gate::gate_silu(&mut y, 2, &[1.0; 5], 4), "gate_silu");
        shape_err(gate::gate_silu(&mut y, 0, &[1.0; 5], 4), "gate_silu");
        shape_err(
            conv1d::causal_conv1d_silu(&[1.0; 5], 2, 3, &[1.0; 4], &[0.0; 2], &mut [0.0; 6]),
            "causal_conv1d",
        );
        shape_err(
            conv1d::causal_conv1d_silu(&[1.0; 6], 2, 3, &[1.0; 3], &[0.0; 2], &mut [0.0; 6]),
            "causal_conv1d",
        );
        let v = [1.0; 8];
        let scan = ScanInputs {
            len: 2,
            channels: 2,
            n: 2,
            u: &v[..4],
            delta: &v[..4],
            a: &v[..4],
            b: &v[..3],
            c: &v[..4],
            bc_stride: 2,
            d: &v[..2],
        };
        shape_err(
            selective_scan::selective_scan(&scan, &mut Vec::new(), &mut [0.0; 4]),
            "selective_scan",
        );
        let scan = ScanInputs { b: &v[..4], ..scan };
        shape_err(
            selective_scan::selective_scan(&scan, &mut Vec::new(), &mut [0.0; 3]),
            "selective_scan",
        );
        assert!(selective_scan::selective_scan(&scan, &mut Vec::new(), &mut [0.0; 4]).is_ok());
    }
}
