//! Scalar activations used by the Mamba layer.

/// `silu(v) = v·σ(v)`.
#[inline(always)]
pub fn silu(v: f32) -> f32 {
    v / (1.0 + exp_approx(-v))
}

/// `softplus(v) = log(1 + exp(v))`, and `v` itself above 20 (as PyTorch).
#[inline(always)]
pub fn softplus(v: f32) -> f32 {
    let sp = log1p_approx(exp_approx(v));
    if v > 20.0 { v } else { sp }
}

/// `exp(x)` to within a few ULP over the whole f32 range, written so that
/// loops over it vectorise (no libm call, no rounding instruction): range
/// reduction `x = k·ln2 + r` with `k` rounded by the 1.5·2²³ magic-number
/// trick, a degree-6 polynomial for `exp(r)`, and `2^k` built in the
/// exponent bits. Inputs are clamped to [-87, 88] (results below the
/// smallest normal become ≈ 1.6e-38; above, ≈ 1.65e38).
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer.
    let x = x.clamp(-87.0, 88.0);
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

/// Natural log of a positive normal `x`, vectorisable: `x = m·2^e` with
/// `m ∈ [√½, √2)`, and `ln m = 2·atanh(s)`, `s = (m-1)/(m+1)`, as an odd
/// series to `s⁹` (|s| ≤ 0.172, so the first omitted term is < 3e-10).
#[inline(always)]
pub fn ln_approx(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i32;
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let series =
        2.0 * s * (1.0 + s2 * (1.0 / 3.0 + s2 * (0.2 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0)))));
    e as f32 * std::f32::consts::LN_2 + series
}

/// `ln(1 + y)` for `y ≥ 0`, accurate for tiny `y` too (Goldberg's trick:
/// `ln(u)·y/(u-1)` with `u = 1 + y` cancels the rounding of `u`).
#[inline(always)]
pub fn log1p_approx(y: f32) -> f32 {
    let u = 1.0 + y;
    let d = u - 1.0;
    let wide = ln_approx(u) * (y / d);
    if d == 0.0 { y } else { wide }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_matches_libm() {
        let mut worst = 0f32;
        for i in 0..=80_000 {
            let x = -(i as f32) * 1e-3;
            let (a, b) = (exp_approx(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert!(exp_approx(-200.0) < 1e-37);
        assert_eq!(exp_approx(0.0), 1.0);
    }

    #[test]
    fn approximations_match_libm() {
        let rel = |a: f32, b: f64| ((a as f64 - b) / b.abs().max(1e-30)).abs();
        let (mut e, mut l, mut sp, mut si) = (0f64, 0f64, 0f64, 0f64);
        for i in -40_000..=40_000 {
            let x = i as f32 * 2e-3; // -80 .. 80
            let xd = x as f64;
            e = e.max(rel(exp_approx(x), xd.exp()));
            if x > 0.0 {
                l = l.max(rel(ln_approx(x), xd.ln()));
            }
            let want_sp = if xd > 20.0 { xd } else { xd.exp().ln_1p() };
            sp = sp.max(rel(softplus(x), want_sp));
            if x != 0.0 {
                si = si.max(rel(silu(x), xd / (1.0 + (-xd).exp())));
            }
        }
        assert!(e < 5e-7, "exp: worst relative error {e:e}");
        assert!(l < 5e-7, "ln: worst relative error {l:e}");
        assert!(sp < 1e-6, "softplus: worst relative error {sp:e}");
        assert!(si < 1e-6, "silu: worst relative error {si:e}");
        assert_eq!(softplus(25.0), 25.0);
        assert!(log1p_approx(1e-12) == 1e-12);
        assert!(ln_approx(1e-30).is_finite() && exp_approx(200.0).is_finite());
    }
}
