//! Scalar activations used by the Mamba layer.

/// `silu(v) = v·σ(v)`.
#[inline]
pub fn silu(v: f32) -> f32 {
    v / (1.0 + (-v).exp())
}

/// `softplus(v) = log(1 + exp(v))`, and `v` itself above 20 (as PyTorch).
#[inline]
pub fn softplus(v: f32) -> f32 {
    if v > 20.0 { v } else { v.exp().ln_1p() }
}

/// `exp(x)` for `x ≤ 0` to within a few ULP, written so that loops over it
/// vectorise (no libm call, no rounding instruction): range reduction
/// `x = k·ln2 + r` with `k` rounded by the 1.5·2²³ magic-number trick, a
/// degree-6 polynomial for `exp(r)`, and `2^k` built in the exponent bits.
/// Inputs below -87 give `exp(-87)` ≈ 1.6e-38 (the selective scan's decay
/// factors are that small only when the state has long vanished).
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer.
    let x = x.max(-87.0);
    let shifted = x * LOG2E + MAGIC;
    let k = shifted - MAGIC;
    let k_int = shifted.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    p * f32::from_bits(((k_int + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_matches_libm() {
        let mut worst = 0f32;
        for i in 0..=80_000 {
            let x = -(i as f32) * 1e-3;
            let (a, b) = (exp_nonpositive(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert!(exp_nonpositive(-200.0) < 1e-37);
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn softplus_and_silu() {
        assert!((softplus(0.0) - 2f32.ln()).abs() < 1e-7);
        assert_eq!(softplus(25.0), 25.0);
        assert!((silu(1.0) - 1.0 / (1.0 + (-1f32).exp())).abs() < 1e-7);
    }
}
