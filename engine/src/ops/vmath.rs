//! The activations of [`super::activation`] on 16 AVX-512 lanes at once:
//! the same algorithms (Cody–Waite range reduction and a degree-6
//! polynomial for `exp`, the `atanh` series for `ln`, Goldberg's `log1p`),
//! so each lane equals the scalar function to within rounding. The fast
//! scan and conv1d use them where the scalar loops did not vectorise.

#[cfg(target_arch = "x86_64")]
pub use avx512::*;

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// `exp(x)` per lane ([`super::super::activation::exp_approx`]).
    ///
    /// # Safety
    /// Calls from code not compiled for AVX-512F need a CPU that has it.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn exp512(x: __m512) -> __m512 {
        const LN2_HI: f32 = 0.693_145_75;
        const LN2_LO: f32 = 1.428_606_8e-6;
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
            _mm512_set1_ps(88.0),
        );
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(LN2_LO), r);
        let c = |v: f32| _mm512_set1_ps(v);
        let mut p = c(0.001_388_889);
        p = _mm512_fmadd_ps(p, r, c(0.008_333_334));
        p = _mm512_fmadd_ps(p, r, c(0.041_666_668));
        p = _mm512_fmadd_ps(p, r, c(0.166_666_67));
        p = _mm512_fmadd_ps(p, r, c(0.5));
        p = _mm512_fmadd_ps(p, r, c(1.0));
        p = _mm512_fmadd_ps(p, r, c(1.0));
        _mm512_scalef_ps(p, k)
    }

    /// Natural log of positive normal lanes
    /// ([`super::super::activation::ln_approx`]).
    ///
    /// # Safety
    /// Calls from code not compiled for AVX-512F need a CPU that has it.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn ln512(x: __m512) -> __m512 {
        let bits = _mm512_castps_si512(x);
        let mut e = _mm512_sub_epi32(
            _mm512_and_si512(_mm512_srli_epi32::<23>(bits), _mm512_set1_epi32(0xff)),
            _mm512_set1_epi32(127),
        );
        let mut m = _mm512_castsi512_ps(_mm512_or_si512(
            _mm512_and_si512(bits, _mm512_set1_epi32(0x007f_ffff)),
            _mm512_set1_epi32(0x3f80_0000),
        ));
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, _mm512_set1_ps(std::f32::consts::SQRT_2));
        m = _mm512_mask_mul_ps(m, big, m, _mm512_set1_ps(0.5));
        e = _mm512_mask_add_epi32(e, big, e, _mm512_set1_epi32(1));
        let one = _mm512_set1_ps(1.0);
        let s = _mm512_div_ps(_mm512_sub_ps(m, one), _mm512_add_ps(m, one));
        let s2 = _mm512_mul_ps(s, s);
        let c = |v: f32| _mm512_set1_ps(v);
        let mut q = c(1.0 / 9.0);
        q = _mm512_fmadd_ps(q, s2, c(1.0 / 7.0));
        q = _mm512_fmadd_ps(q, s2, c(0.2));
        q = _mm512_fmadd_ps(q, s2, c(1.0 / 3.0));
        q = _mm512_fmadd_ps(q, s2, one);
        let series = _mm512_mul_ps(_mm512_mul_ps(c(2.0), s), q);
        _mm512_fmadd_ps(_mm512_cvtepi32_ps(e), c(std::f32::consts::LN_2), series)
    }

    /// `softplus(v)` per lane, `v` itself above 20
    /// ([`super::super::activation::softplus`]).
    ///
    /// # Safety
    /// Calls from code not compiled for AVX-512F need a CPU that has it.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn softplus512(v: __m512) -> __m512 {
        let y = exp512(v);
        let one = _mm512_set1_ps(1.0);
        let u = _mm512_add_ps(one, y);
        let d = _mm512_sub_ps(u, one);
        // Goldberg: ln(u)·y/(u-1), or y itself where u rounded to 1.
        let tiny = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(d, _mm512_setzero_ps());
        let safe_d = _mm512_mask_mov_ps(d, tiny, one);
        let wide = _mm512_mul_ps(ln512(u), _mm512_div_ps(y, safe_d));
        let sp = _mm512_mask_mov_ps(wide, tiny, y);
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, _mm512_set1_ps(20.0));
        _mm512_mask_mov_ps(sp, big, v)
    }

    /// `silu(v) = v·σ(v)` per lane ([`super::super::activation::silu`]).
    ///
    /// # Safety
    /// Calls from code not compiled for AVX-512F need a CPU that has it.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn silu512(v: __m512) -> __m512 {
        let e = exp512(_mm512_sub_ps(_mm512_setzero_ps(), v));
        _mm512_div_ps(v, _mm512_add_ps(_mm512_set1_ps(1.0), e))
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use std::arch::x86_64::*;

    use super::*;
    use crate::ops::activation::{exp_approx, ln_approx, silu, softplus};

    /// A 16-lane function.
    type Lanes = unsafe fn(__m512) -> __m512;

    /// A case: its name, inputs, lanes version and scalar version.
    type Case<'a> = (&'a str, &'a [f32], Lanes, fn(f32) -> f32);

    /// Each lane of `f` against the scalar `g` on `xs`: the worst
    /// relative difference.
    fn worst(xs: &[f32], f: Lanes, g: fn(f32) -> f32) -> f32 {
        let mut worst = 0f32;
        for c in xs.chunks(16) {
            let mut lanes = [1.0f32; 16];
            lanes[..c.len()].copy_from_slice(c);
            let mut out = [0.0f32; 16];
            // SAFETY: the caller checked AVX-512F; the arrays hold 16 lanes.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), f(_mm512_loadu_ps(lanes.as_ptr()))) };
            for (&x, &got) in c.iter().zip(&out) {
                let want = g(x);
                let err = ((got - want) / want.abs().max(1e-30)).abs();
                assert!(got.is_finite(), "{x}: {got}");
                worst = worst.max(err);
            }
        }
        worst
    }

    #[test]
    fn lanes_match_the_scalar_activations() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        let xs: Vec<f32> = (-100_000..=100_000).map(|i| i as f32 * 1e-3).collect();
        let positive: Vec<f32> = (1..=100_000)
            .map(|i| i as f32 * 1e-2)
            .chain([1e-30, 1e-10, 0.5, 1.0, std::f32::consts::SQRT_2, 3e38])
            .collect();
        let cases: [Case<'_>; 4] = [
            ("exp", &xs, exp512, exp_approx),
            ("ln", &positive, ln512, ln_approx),
            ("softplus", &xs, softplus512, softplus),
            ("silu", &xs, silu512, silu),
        ];
        for (name, xs, f, g) in cases {
            let w = worst(xs, f, g);
            assert!(w < 1e-6, "{name}: worst relative difference {w:e}");
        }
        // Extremes stay finite and saturate as the scalar versions do.
        let ext = [-1e30, -200.0, -88.0, 88.0, 200.0, 1e30];
        for (name, f, g) in [
            (
                "exp",
                exp512 as unsafe fn(__m512) -> __m512,
                exp_approx as fn(f32) -> f32,
            ),
            ("softplus", softplus512, softplus),
            ("silu", silu512, silu),
        ] {
            assert!(worst(&ext, f, g) < 1e-6, "{name} at the extremes");
        }
    }
}
