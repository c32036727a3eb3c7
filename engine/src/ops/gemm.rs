//! Dense matrix multiply through the `gemm` crate (AVX-512/AVX2 kernels,
//! rayon across cores), the workhorse of every linear layer and convolution.

use gemm::Parallelism;

use super::need;
use crate::error::EngineError;

/// Work below this many multiply-adds runs on one thread (threading costs
/// more than it saves).
const PARALLEL_THRESHOLD: usize = 1 << 18;

/// `c = a·b` (or `c += a·b` when `accumulate`), all row-major:
/// `a` is `m×k`, `b` is `k×n`, `c` is `m×n`. An operand too small for
/// those sizes is an [`EngineError::Shape`] (nothing is written).
pub fn matmul(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> Result<(), EngineError> {
    matmul_lda(m, n, k, a, k, b, c, accumulate)
}

/// [`matmul`] with the rows of `a` `lda ≥ k` values apart (a column slice
/// of a wider matrix, such as Δ's rank-R part of `x_proj`'s output).
#[allow(clippy::too_many_arguments)]
pub fn matmul_lda(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> Result<(), EngineError> {
    need("matmul", "lhs row stride (at least k)", Some(k), lda)?;
    let a_need = match m {
        0 => Some(0),
        m => (m - 1).checked_mul(lda).and_then(|v| v.checked_add(k)),
    };
    need("matmul", "lhs values (at least)", a_need, a.len())?;
    need("matmul", "rhs values (at least)", k.checked_mul(n), b.len())?;
    need(
        "matmul",
        "output values (at least)",
        m.checked_mul(n),
        c.len(),
    )?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return Ok(());
    }
    let threads = rayon::current_num_threads();
    let parallelism = if m * n * k >= PARALLEL_THRESHOLD && threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: the checks above bound every index gemm touches: row-major
    // strides (rows lda, k... n apart, columns adjacent) over slices of at
    // least (m-1)·lda+k, k×n and m×n elements; `c` does not alias `a` or `b` (exclusive borrow).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            1,
            lda as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_naive_product() {
        let (m, n, k) = (7, 13, 29);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 11) as f32 - 5.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 13) as f32 - 6.0).collect();
        let mut c = vec![1.0; m * n];
        matmul(m, n, k, &a, &b, &mut c, true).unwrap();
        for i in 0..m {
            for j in 0..n {
                let want: f32 = 1.0 + (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum::<f32>();
                assert_eq!(c[i * n + j], want);
            }
        }
    }
}
