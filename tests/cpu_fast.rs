//! The fast CPU kernels against their reference ops, on every instruction
//! set this CPU has (each path is forced through its `Isa` argument), on
//! the paper model's shapes and on awkward ones. Tolerance: 1e-5 of the
//! largest reference value.

mod common;

use autograsp_engine::ops::conv2d::{Conv2dWeights, conv2d};
use autograsp_engine::ops::conv2d_fast::{PackedConv, conv2d_fast, linear_fast};
use autograsp_engine::ops::image_norm::normalize_imagenet;
use autograsp_engine::ops::image_norm_fast::normalize_imagenet_fast;
use autograsp_engine::ops::isa::Isa;
use autograsp_engine::ops::layer_norm::{NormParams, layer_norm, two_norm};
use autograsp_engine::ops::layer_norm_fast::{layer_norm_fast, two_norm_fast};
use autograsp_engine::ops::linear::{LinearWeights, linear, linear_accumulate};
use autograsp_engine::ops::mamba::{MambaScratch, MambaWeights, mamba_residual};
use autograsp_engine::ops::mamba_fast::{MambaFast, mamba_residual_fast};
use autograsp_engine::ops::maxpool::maxpool_3x3_s2;
use autograsp_engine::ops::maxpool_fast::maxpool_3x3_s2_fast;
use autograsp_engine::ops::selective_scan::{ScanInputs, selective_scan, selective_scan_naive};
use autograsp_engine::ops::selective_scan_fast::{
    Delta, ScanFast, pack_a, pack_dt_weight, selective_scan_fast,
};
use autograsp_engine::ops::tokens::{TokenWeights, assemble_tokens};
use autograsp_engine::ops::tokens_fast::{TokenWeightsFast, assemble_tokens_fast};
use autograsp_engine::ops::winograd::{WinogradConv, conv2d_winograd};
use autograsp_engine::{CpuDecoder, Policy, PolicyInput, Trace};
use autograsp_loaders::init::random_weights;
use autograsp_loaders::{DType, ModelConfig, ModelWeights};
use common::{FixtureCase, Tolerance};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const FAST: Tolerance = Tolerance { rel_to_max: 1e-5 };

fn random(rng: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

fn paths() -> Vec<Isa> {
    let all = Isa::available();
    assert_eq!(all.last(), Some(&Isa::Portable), "portable always runs");
    all
}

/// One convolution case on every path: plain, and with residual + ReLU.
#[allow(clippy::too_many_arguments)]
fn check_conv(rng: &mut StdRng, h: usize, w: usize, cin: usize, cout: usize, k: usize, s: usize) {
    let p = k / 2;
    let x = random(rng, h * w * cin, 1.0);
    let wt = random(rng, cout * cin * k * k, (2.0 / (cin * k * k) as f32).sqrt());
    let b = random(rng, cout, 0.5);
    let reference = Conv2dWeights::from_oihw(&wt, cout, cin, k, s, p, b.clone());
    let packed = PackedConv::from_oihw(&wt, cout, cin, k, s, p, &b);
    let (oh, ow) = (reference.out_size(h), reference.out_size(w));
    let res = random(rng, oh * ow * cout, 1.0);
    let mut scratch = Vec::new();
    let mut want = vec![0.0; oh * ow * cout];
    let mut want_fused = vec![0.0; oh * ow * cout];
    conv2d(&x, h, w, &reference, None, false, &mut scratch, &mut want).unwrap();
    conv2d(
        &x,
        h,
        w,
        &reference,
        Some(&res),
        true,
        &mut scratch,
        &mut want_fused,
    )
    .unwrap();
    for isa in paths() {
        let label = format!("{isa:?} conv {h}x{w}x{cin}->{cout} k{k}s{s}p{p}");
        let mut got = vec![f32::NAN; oh * ow * cout];
        let dims = conv2d_fast(
            isa,
            &x,
            h,
            w,
            &packed,
            None,
            false,
            &mut Vec::new(),
            &mut got,
        )
        .unwrap();
        assert_eq!(dims, (oh, ow), "{label}");
        FAST.check(&label, &got, &want);
        got.fill(f32::NAN);
        conv2d_fast(
            isa,
            &x,
            h,
            w,
            &packed,
            Some(&res),
            true,
            &mut Vec::new(),
            &mut got,
        )
        .unwrap();
        FAST.check(&format!("{label} +res relu"), &got, &want_fused);
    }
}

#[test]
fn conv_fast_matches_reference_on_awkward_shapes() {
    let mut rng = StdRng::seed_from_u64(11);
    // (h, w, cin, cout, k, stride): 1×1 inputs, kernels wider than the
    // input, channel counts that are not multiples of 32 (masked stores),
    // rows shorter and longer than every tile size.
    for (h, w, cin, cout, k, s) in [
        (1, 1, 3, 5, 3, 1),
        (1, 1, 2, 4, 7, 2),
        (2, 3, 3, 33, 7, 2),
        (5, 7, 3, 9, 7, 2),
        (6, 5, 4, 7, 3, 2),
        (7, 9, 5, 3, 3, 1),
        (4, 3, 6, 10, 1, 2),
        (3, 3, 2, 2, 1, 1),
        (2, 9, 1, 1, 3, 1),
        (3, 29, 16, 40, 3, 1),
        (4, 31, 8, 64, 3, 2),
        (2, 50, 9, 31, 1, 1),
        // 1×1 stride-1 convolutions the AMX tile kernel takes (channels in
        // 32s, 128+ outputs): rows of a pair plus a moved-back tile, and of
        // exactly one tile, with the residual and ReLU in its store.
        (3, 37, 64, 128, 1, 1),
        (2, 16, 32, 160, 1, 1),
    ] {
        check_conv(&mut rng, h, w, cin, cout, k, s);
    }
}

#[test]
fn conv_fast_matches_reference_on_paper_shapes() {
    let mut rng = StdRng::seed_from_u64(12);
    // The paper backbone's distinct convolutions (240×320 frames), with the
    // larger maps cropped in height to keep the test short (widths, channels,
    // kernels and strides as in the model).
    for (h, w, cin, cout, k, s) in [
        (13, 320, 3, 64, 7, 2),
        (6, 80, 64, 64, 3, 1),
        (6, 80, 64, 128, 3, 2),
        (6, 80, 64, 128, 1, 2),
        (5, 40, 128, 128, 3, 1),
        (5, 40, 128, 256, 3, 2),
        (4, 20, 256, 256, 3, 1),
        (15, 20, 256, 512, 3, 2),
        (8, 10, 512, 512, 3, 1),
    ] {
        check_conv(&mut rng, h, w, cin, cout, k, s);
    }
}

/// One 3×3 stride-1 convolution through Winograd F(2,3) on every path
/// against the reference op: plain, and with residual + ReLU. Returns the
/// worst error reached.
fn check_winograd(rng: &mut StdRng, h: usize, w: usize, cin: usize, cout: usize) -> f32 {
    let x = random(rng, h * w * cin, 1.0);
    let wt = random(rng, cout * cin * 9, (2.0 / (cin * 9) as f32).sqrt());
    let b = random(rng, cout, 0.5);
    let reference = Conv2dWeights::from_oihw(&wt, cout, cin, 3, 1, 1, b.clone());
    let wino = WinogradConv::from_oihw(&wt, cout, cin, 3, 1, 1, &b).expect("eligible");
    let res = random(rng, h * w * cout, 1.0);
    let mut scratch = Vec::new();
    let mut want = vec![0.0; h * w * cout];
    let mut want_fused = vec![0.0; h * w * cout];
    conv2d(&x, h, w, &reference, None, false, &mut scratch, &mut want).unwrap();
    conv2d(
        &x,
        h,
        w,
        &reference,
        Some(&res),
        true,
        &mut scratch,
        &mut want_fused,
    )
    .unwrap();
    let mut worst = 0f32;
    // A dirty scratch, reused: nothing may depend on its contents.
    let mut wscratch = vec![f32::NAN; 7];
    for isa in paths() {
        let label = format!("{isa:?} winograd {h}x{w}x{cin}->{cout}");
        let mut got = vec![f32::NAN; h * w * cout];
        let dims =
            conv2d_winograd(isa, &x, h, w, &wino, None, false, &mut wscratch, &mut got).unwrap();
        assert_eq!(dims, (h, w), "{label}");
        worst = worst.max(FAST.check(&label, &got, &want));
        got.fill(f32::NAN);
        conv2d_winograd(
            isa,
            &x,
            h,
            w,
            &wino,
            Some(&res),
            true,
            &mut wscratch,
            &mut got,
        )
        .unwrap();
        worst = worst.max(FAST.check(&format!("{label} +res relu"), &got, &want_fused));
    }
    worst
}

#[test]
fn winograd_matches_reference_on_awkward_shapes() {
    let mut rng = StdRng::seed_from_u64(21);
    // Odd sides (partial tiles), sides of 1, channel counts that are not
    // multiples of 16 or 32, a single channel, more tiles than one task,
    // and inputs wide enough to split the outputs into groups that share
    // one transformed input (in parallel and, for the small one, not).
    for (h, w, cin, cout) in [
        (1, 1, 3, 5),
        (1, 7, 2, 33),
        (9, 1, 17, 9),
        (2, 2, 1, 1),
        (3, 5, 5, 31),
        (7, 9, 16, 40),
        (13, 11, 33, 65),
        (31, 29, 20, 24),
        (5, 7, 300, 70),
        (1, 3, 260, 40),
    ] {
        check_winograd(&mut rng, h, w, cin, cout);
    }
}

#[test]
fn winograd_matches_reference_on_paper_shapes() {
    let mut rng = StdRng::seed_from_u64(22);
    // Layers 1–4 of the paper backbone (240×320 frames); layer 1's map is
    // cropped in height to keep the test short.
    let mut worst = 0f32;
    for (h, w, c) in [(12, 80, 64), (30, 40, 128), (15, 20, 256), (8, 10, 512)] {
        worst = worst.max(check_winograd(&mut rng, h, w, c, c));
    }
    println!("winograd worst error on paper shapes: {worst:.2e}");
}

#[test]
fn winograd_takes_only_eligible_convolutions() {
    let w = vec![0.1; 4 * 2 * 9];
    let b = vec![0.0; 4];
    assert!(WinogradConv::from_oihw(&w, 4, 2, 3, 1, 1, &b).is_some());
    assert!(
        WinogradConv::from_oihw(&w, 4, 2, 3, 2, 1, &b).is_none(),
        "stride 2"
    );
    assert!(
        WinogradConv::from_oihw(&w, 4, 2, 3, 1, 0, &b).is_none(),
        "no padding"
    );
    assert!(
        WinogradConv::from_oihw(&w[..9], 4, 2, 3, 1, 1, &b).is_none(),
        "short weight"
    );
    let big = vec![0.0; 513 * 9];
    assert!(
        WinogradConv::from_oihw(&big, 513, 1, 3, 1, 1, &[0.0; 513]).is_none(),
        "wider than MAX_CHANNELS stays direct"
    );
    assert!(WinogradConv::from_oihw(&big[..512 * 9], 512, 1, 3, 1, 1, &[0.0; 512]).is_some());
    let wino = WinogradConv::from_oihw(&w, 4, 2, 3, 1, 1, &b).unwrap();
    let x = vec![1.0; 5 * 5 * 2];
    let mut out = vec![0.0; 5 * 5 * 4];
    for isa in paths() {
        assert!(
            conv2d_winograd(
                isa,
                &x[..9],
                5,
                5,
                &wino,
                None,
                false,
                &mut Vec::new(),
                &mut out
            )
            .is_err()
        );
        assert!(
            conv2d_winograd(
                isa,
                &x,
                5,
                5,
                &wino,
                Some(&[1.0]),
                false,
                &mut Vec::new(),
                &mut out
            )
            .is_err()
        );
        assert!(
            conv2d_winograd(
                isa,
                &x,
                5,
                5,
                &wino,
                None,
                false,
                &mut Vec::new(),
                &mut out[..99]
            )
            .is_err()
        );
        assert!(
            conv2d_winograd(isa, &x, 0, 5, &wino, None, false, &mut Vec::new(), &mut out).is_err()
        );
    }
}

/// Scan operands: `x_dbl`-like rows holding Δ's rank part, B and C.
struct ScanCase {
    len: usize,
    ch: usize,
    n: usize,
    rank: usize,
    u: Vec<f32>,
    delta: Vec<f32>,
    a: Vec<f32>,
    rows: Vec<f32>,
    d: Vec<f32>,
    /// `dt_proj.weight`, `[ch, rank]`, and packed for the fast scan.
    dt_w: Vec<f32>,
    dt_packed: Vec<f32>,
    dt_bias: Vec<f32>,
    gate: Vec<f32>,
}

impl ScanCase {
    fn new(rng: &mut StdRng, len: usize, ch: usize, n: usize, rank: usize) -> Self {
        let stride = rank + 2 * n;
        Self {
            len,
            ch,
            n,
            rank,
            u: random(rng, len * ch, 1.0),
            // Δ as softplus gives it: positive, mostly small, some large.
            delta: (0..len * ch)
                .map(|i| {
                    if i % 97 == 0 {
                        3.0
                    } else {
                        rng.random_range(1e-3..0.3)
                    }
                })
                .collect(),
            // A = -exp(A_log) with A_log = ln(1..=n) as at init, jittered.
            a: (0..ch * n)
                .map(|i| -((i % n + 1) as f32) * rng.random_range(0.8..1.2))
                .collect(),
            rows: random(rng, len * stride, 1.0),
            d: random(rng, ch, 1.0),
            dt_w: Vec::new(),
            dt_packed: Vec::new(),
            dt_bias: random(rng, ch, 2.0),
            gate: random(rng, len * 2 * ch, 3.0),
        }
    }

    fn with_dt(mut self, rng: &mut StdRng) -> Self {
        self.dt_w = random(rng, self.ch * self.rank, 0.5);
        self.dt_packed = pack_dt_weight(&self.dt_w, self.ch, self.rank);
        self
    }

    fn stride(&self) -> usize {
        self.rank + 2 * self.n
    }

    fn reference(&self, delta: &[f32]) -> Vec<f32> {
        let x = ScanInputs {
            len: self.len,
            channels: self.ch,
            n: self.n,
            u: &self.u,
            delta,
            a: &self.a,
            b: &self.rows[self.rank..],
            c: &self.rows[self.rank + self.n..],
            bc_stride: self.stride(),
            d: &self.d,
        };
        let mut y = vec![0.0; self.len * self.ch];
        selective_scan(&x, &mut Vec::new(), &mut y).unwrap();
        // The reference op itself against the textbook recurrence.
        FAST.check("reference scan vs naive", &y, &selective_scan_naive(&x));
        y
    }

    fn fast<'a>(&'a self, a2: &'a [f32], delta: Delta<'a>, gate: bool) -> ScanFast<'a> {
        ScanFast {
            len: self.len,
            channels: self.ch,
            n: self.n,
            u: &self.u,
            delta,
            a2,
            b: &self.rows[self.rank..],
            c: &self.rows[self.rank + self.n..],
            bc_stride: self.stride(),
            d: &self.d,
            gate: gate.then_some((&self.gate[self.ch..], 2 * self.ch)),
        }
    }
}

#[test]
fn scan_fast_matches_reference() {
    let mut rng = StdRng::seed_from_u64(23);
    let mut worst = 0f32;
    // (len, channels, N, R): the paper's L2 × d_inner × N, the tiny model's,
    // and awkward ones (one token, one channel, N past one register chunk,
    // channels not a multiple of 16).
    for (len, ch, n, rank) in [
        (131, 1024, 16, 32),
        (11, 64, 8, 2),
        (1, 1, 1, 1),
        (7, 17, 5, 3),
        (40, 33, 17, 4),
        (3, 16, 33, 1),
    ] {
        let case = ScanCase::new(&mut rng, len, ch, n, rank).with_dt(&mut rng);
        let a2 = pack_a(&case.a, ch, n);
        let want = case.reference(&case.delta);
        // Δ projected in the scan: the reference gets it from the plain
        // formula.
        let projected: Vec<f32> = (0..len * ch)
            .map(|i| {
                let (t, c) = (i / ch, i % ch);
                let row = &case.rows[t * case.stride()..][..rank];
                let v = case.dt_bias[c]
                    + (0..rank)
                        .map(|r| row[r] * case.dt_w[c * rank + r])
                        .sum::<f32>();
                if v > 20.0 {
                    v
                } else {
                    (v as f64).exp().ln_1p() as f32
                }
            })
            .collect();
        let want_projected = case.reference(&projected);
        let gated: Vec<f32> = want_projected
            .iter()
            .enumerate()
            .map(|(i, y)| {
                let g = case.gate[(i / ch) * 2 * ch + ch + i % ch] as f64;
                (*y as f64 * g / (1.0 + (-g).exp())) as f32
            })
            .collect();
        let dt = Delta::Projected {
            x: &case.rows,
            stride: case.stride(),
            rank,
            weight_t: &case.dt_packed,
            bias: &case.dt_bias,
        };
        for isa in paths() {
            let label = format!("{isa:?} scan L{len} C{ch} N{n} R{rank}");
            let mut got = vec![f32::NAN; len * ch];
            let given = case.fast(&a2, Delta::Given(&case.delta), false);
            selective_scan_fast(isa, &given, &mut got).unwrap();
            worst = worst.max(FAST.check(&label, &got, &want));
            got.fill(f32::NAN);
            selective_scan_fast(isa, &case.fast(&a2, dt, false), &mut got).unwrap();
            worst = worst.max(FAST.check(&format!("{label} projected"), &got, &want_projected));
            got.fill(f32::NAN);
            selective_scan_fast(isa, &case.fast(&a2, dt, true), &mut got).unwrap();
            worst = worst.max(FAST.check(&format!("{label} projected gated"), &got, &gated));
        }
    }
    println!("fast scan worst error: {worst:.2e}");
}

#[test]
fn scan_fast_rejects_short_operands() {
    let mut rng = StdRng::seed_from_u64(24);
    let case = ScanCase::new(&mut rng, 5, 20, 4, 2).with_dt(&mut rng);
    let a2 = pack_a(&case.a, 20, 4);
    let mut y = vec![0.0; 5 * 20];
    let ok = case.fast(&a2, Delta::Given(&case.delta), true);
    for isa in paths() {
        assert!(selective_scan_fast(isa, &ok, &mut y).is_ok());
        assert!(selective_scan_fast(isa, &ok, &mut y[..99]).is_err());
        let bad = [
            ScanFast {
                u: &case.u[1..],
                ..ok
            },
            ScanFast { a2: &a2[1..], ..ok },
            ScanFast {
                d: &case.d[1..],
                ..ok
            },
            ScanFast {
                b: &case.rows[case.rows.len() - 3..],
                ..ok
            },
            ScanFast { bc_stride: 3, ..ok },
            ScanFast {
                delta: Delta::Given(&case.delta[1..]),
                ..ok
            },
            ScanFast {
                gate: Some((&case.gate, 19)),
                ..ok
            },
            ScanFast {
                delta: Delta::Projected {
                    x: &case.rows,
                    stride: case.stride(),
                    rank: 2,
                    weight_t: &case.dt_packed[1..],
                    bias: &case.dt_bias,
                },
                ..ok
            },
        ];
        for (i, x) in bad.iter().enumerate() {
            assert!(selective_scan_fast(isa, x, &mut y).is_err(), "case {i}");
        }
    }
}

#[test]
fn linear_fast_matches_reference() {
    let mut rng = StdRng::seed_from_u64(13);
    // (rows, in, out): the paper Mamba projections at L1/L2 and awkward ones.
    for (rows, inf, outf) in [
        (111, 512, 2048),
        (131, 1024, 64),
        (131, 1024, 512),
        (1, 7, 3),
        (13, 33, 65),
        (5, 1, 40),
        // The AMX tile kernel's cases (128+ outputs, inputs in 32s): one
        // tile, a pair, a pair and a single, a last tile overlapping the
        // one before, and 15 rows (the vector kernel).
        (16, 32, 128),
        (32, 64, 128),
        (47, 96, 160),
        (17, 32, 256),
        (15, 32, 128),
    ] {
        let wt = random(&mut rng, outf * inf, 1.0 / (inf as f32).sqrt());
        let b = random(&mut rng, outf, 0.5);
        let x = random(&mut rng, rows * inf, 1.0);
        let reference = LinearWeights::from_rows(&wt, outf, inf, Some(b.clone()));
        let packed = PackedConv::from_linear_rows(&wt, outf, inf, Some(&b));
        let tiles = Isa::Amx.is_available() && outf >= 128 && inf % 32 == 0;
        assert_eq!(packed.has_amx(), tiles, "{rows}x{inf}->{outf}");
        let mut want = vec![0.0; rows * outf];
        linear(&x, rows, &reference, &mut want).unwrap();
        let start = random(&mut rng, rows * outf, 1.0);
        let mut want_acc = start.clone();
        linear_accumulate(&x, rows, &reference, &mut want_acc).unwrap();
        for isa in paths() {
            let label = format!("{isa:?} linear {rows}x{inf}->{outf}");
            let mut got = vec![f32::NAN; rows * outf];
            linear_fast(isa, &x, rows, inf, &packed, &mut got, outf, false).unwrap();
            FAST.check(&label, &got, &want);
            let mut acc = start.clone();
            linear_fast(isa, &x, rows, inf, &packed, &mut acc, outf, true).unwrap();
            FAST.check(&format!("{label} accumulate"), &acc, &want_acc);
        }
    }
    // Strided rows (Δ's rank-R columns of x_dbl): lda > in; and on the
    // tile kernel, rows not on 64-byte lines.
    for (rows, inf, lda, outf) in [(9, 4, 20, 37), (40, 64, 81, 128)] {
        strided_linear(&mut rng, rows, inf, lda, outf);
    }
}

fn strided_linear(rng: &mut StdRng, rows: usize, inf: usize, lda: usize, outf: usize) {
    let wt = random(rng, outf * inf, 0.5);
    let x = random(rng, rows * lda, 1.0);
    let dense: Vec<f32> = x.chunks(lda).flat_map(|r| r[..inf].to_vec()).collect();
    let mut want = vec![0.0; rows * outf];
    linear(
        &dense,
        rows,
        &LinearWeights::from_rows(&wt, outf, inf, None),
        &mut want,
    )
    .unwrap();
    let packed = PackedConv::from_linear_rows(&wt, outf, inf, None);
    for isa in paths() {
        let mut got = vec![0.0; rows * outf];
        linear_fast(isa, &x, rows, lda, &packed, &mut got, outf, false).unwrap();
        FAST.check(&format!("{isa:?} strided linear {rows}x{inf}"), &got, &want);
    }
}

#[test]
fn layer_norms_fast_match_reference() {
    let mut rng = StdRng::seed_from_u64(16);
    // (rows, d, l1): the paper encoder/decoder norms, widths below, at and
    // off the 16 lanes, one row, no rows, and an empty prefix.
    for (rows, d, l1) in [
        (111, 512, 111),
        (131, 512, 111),
        (1, 1, 1),
        (3, 17, 1),
        (5, 16, 0),
        (0, 7, 0),
        (4, 40, 4),
    ] {
        let x = random(&mut rng, rows * d, 4.0);
        let (g1, b1) = (random(&mut rng, d, 2.0), random(&mut rng, d, 1.0));
        let (g2, b2) = (random(&mut rng, d, 2.0), random(&mut rng, d, 1.0));
        let feat = NormParams {
            gamma: &g1,
            beta: &b1,
        };
        let act = NormParams {
            gamma: &g2,
            beta: &b2,
        };
        let mut want = vec![0.0; rows * d];
        layer_norm(&x, rows, &g1, &b1, 1e-5, &mut want).unwrap();
        let mut want_two = vec![0.0; rows * d];
        two_norm(&x, rows, l1, feat, act, 1e-5, &mut want_two).unwrap();
        for isa in paths() {
            let label = format!("{isa:?} layer_norm {rows}x{d}");
            let mut got = vec![f32::NAN; rows * d];
            layer_norm_fast(isa, &x, rows, &g1, &b1, 1e-5, &mut got).unwrap();
            FAST.check(&label, &got, &want);
            let mut got = vec![f32::NAN; rows * d];
            two_norm_fast(isa, &x, rows, l1, feat, act, 1e-5, &mut got).unwrap();
            FAST.check(&format!("{label} two_norm l1={l1}"), &got, &want_two);
        }
    }
    // The reference's checks: a short input or output, a bias of another
    // width, a prefix longer than the rows.
    let (g, b) = (vec![1.0; 4], vec![0.0; 4]);
    let p = NormParams {
        gamma: &g,
        beta: &b[..3],
    };
    let ok = NormParams {
        gamma: &g,
        beta: &b,
    };
    let mut out = vec![0.0; 8];
    for isa in paths() {
        assert!(layer_norm_fast(isa, &[0.0; 7], 2, &g, &b, 1e-5, &mut out).is_err());
        assert!(layer_norm_fast(isa, &[0.0; 8], 2, &g, &b, 1e-5, &mut out[..7]).is_err());
        assert!(layer_norm_fast(isa, &[0.0; 8], 2, &g, &b[..3], 1e-5, &mut out).is_err());
        assert!(two_norm_fast(isa, &[0.0; 8], 2, 1, ok, p, 1e-5, &mut out).is_err());
        assert!(two_norm_fast(isa, &[0.0; 8], 2, 3, ok, ok, 1e-5, &mut out).is_err());
    }
}

#[test]
fn image_norm_fast_matches_reference() {
    let mut rng = StdRng::seed_from_u64(16);
    // Pixels: none, one, a period of 16 and either side of it, a piece of
    // 16 Ki and either side, and the paper frame (several pieces).
    for px in [
        0,
        1,
        15,
        16,
        17,
        1 << 14,
        (1 << 14) + 1,
        3 * (1 << 14) - 1,
        320 * 240,
    ] {
        let frame: Vec<u8> = (0..px * 3).map(|_| rng.random()).collect();
        let mut want = vec![0.0; px * 3];
        normalize_imagenet(&frame, &mut want).unwrap();
        for isa in paths() {
            // One value more than needed: it must stay untouched.
            let mut got = vec![f32::NAN; px * 3 + 1];
            normalize_imagenet_fast(isa, &frame, &mut got).unwrap();
            FAST.check(&format!("{isa:?} normalize {px} px"), &got[..px * 3], &want);
            assert!(got[px * 3].is_nan(), "{isa:?}: wrote past the frame");
        }
    }
    let mut out = vec![0.0; 9];
    for isa in paths() {
        assert!(
            normalize_imagenet_fast(isa, &[0; 8], &mut out).is_err(),
            "not whole pixels"
        );
        assert!(
            normalize_imagenet_fast(isa, &[0; 12], &mut out).is_err(),
            "output too short"
        );
    }
}

#[test]
fn tokens_fast_match_reference() {
    let mut rng = StdRng::seed_from_u64(17);
    // (d, latent, proprio width, p, feature width, image rows): the paper
    // model's, the tiny one's shape class, and awkward ones (no history, one
    // image row, widths off the 16/32 blocks, 16+ rows for the AMX kernel).
    for (d, lat, prw, p, feat, rows) in [
        (512, 32, 6, 30, 512, 80),
        (64, 16, 6, 4, 512, 12),
        (33, 5, 7, 0, 40, 1),
        (160, 32, 3, 2, 64, 17),
    ] {
        let lin = |rng: &mut StdRng, o: usize, i: usize| {
            let w = random(rng, o * i, (1.0 / i as f32).sqrt());
            let b = random(rng, o, 0.1);
            (
                LinearWeights::from_rows(&w, o, i, Some(b.clone())),
                PackedConv::from_linear_rows(&w, o, i, Some(&b)),
            )
        };
        let (lat_r, lat_f) = lin(&mut rng, d, lat);
        let (pro_r, pro_f) = lin(&mut rng, d, prw);
        let (img_r, img_f) = lin(&mut rng, d, feat);
        let tokens = 1 + p + rows;
        let pos = random(&mut rng, tokens * d, 0.5);
        let (z, hn, image) = (
            random(&mut rng, lat, 1.0),
            random(&mut rng, p * prw, 1.0),
            random(&mut rng, rows * feat, 1.0),
        );
        let reference = TokenWeights {
            latent_proj: &lat_r,
            proprio_proj: &pro_r,
            image_proj: &img_r,
            pos_embed: &pos,
        };
        let fast = TokenWeightsFast {
            latent_proj: &lat_f,
            proprio_proj: &pro_f,
            image_proj: &img_f,
            pos_embed: &pos,
        };
        let mut want = vec![0.0; tokens * d];
        assemble_tokens(&reference, &z, &hn, p, &image, &mut want).unwrap();
        for isa in paths() {
            let mut got = vec![f32::NAN; tokens * d];
            assemble_tokens_fast(isa, &fast, &z, &hn, p, &image, &mut got).unwrap();
            FAST.check(&format!("{isa:?} tokens d{d} p{p} rows{rows}"), &got, &want);
            // The reference's errors: image values not whole rows, an
            // output of another length.
            let short = &image[..image.len() - 1];
            assert!(assemble_tokens_fast(isa, &fast, &z, &hn, p, short, &mut got).is_err());
            assert!(assemble_tokens_fast(isa, &fast, &z, &hn, p, &image, &mut got[1..]).is_err());
        }
    }
}

#[test]
fn maxpool_fast_equals_reference() {
    let mut rng = StdRng::seed_from_u64(15);
    for (h, w, c) in [(1, 1, 3), (2, 5, 7), (7, 6, 16), (120, 160, 64), (3, 40, 1)] {
        let x = random(&mut rng, h * w * c, 3.0);
        let mut want = vec![0.0; h * w * c];
        let dims = maxpool_3x3_s2(&x, h, w, c, &mut want).unwrap();
        for isa in paths() {
            let mut got = vec![f32::NAN; h * w * c];
            assert_eq!(
                maxpool_3x3_s2_fast(isa, &x, h, w, c, &mut got).unwrap(),
                dims
            );
            let n = dims.0 * dims.1 * c;
            assert_eq!(got[..n], want[..n], "{isa:?} maxpool {h}x{w}x{c}");
        }
        assert!(maxpool_3x3_s2_fast(Isa::Portable, &x[1..], h, w, c, &mut want).is_err());
    }
}

#[test]
fn fast_kernels_reject_bad_shapes() {
    let packed = PackedConv::from_oihw(&[0.5; 4 * 3 * 9], 4, 3, 3, 2, 1, &[0.0; 4]);
    let x = vec![1.0; 5 * 5 * 3];
    let mut out = vec![0.0; 3 * 3 * 4];
    for isa in paths() {
        assert!(
            conv2d_fast(
                isa,
                &x[..9],
                5,
                5,
                &packed,
                None,
                false,
                &mut Vec::new(),
                &mut out
            )
            .is_err()
        );
        assert!(
            conv2d_fast(
                isa,
                &x,
                5,
                5,
                &packed,
                Some(&[1.0]),
                false,
                &mut Vec::new(),
                &mut out
            )
            .is_err()
        );
        assert!(
            conv2d_fast(
                isa,
                &x,
                5,
                5,
                &packed,
                None,
                false,
                &mut Vec::new(),
                &mut out[..3]
            )
            .is_err()
        );
        assert!(linear_fast(isa, &x, 5, 3, &packed, &mut out, 4, false).is_err());
        let lin = PackedConv::from_linear_rows(&[1.0; 6], 2, 3, None);
        assert!(linear_fast(isa, &x[..8], 3, 3, &lin, &mut out, 2, false).is_err());
        assert!(linear_fast(isa, &x, 3, 2, &lin, &mut out, 2, false).is_err());
        assert!(linear_fast(isa, &x, 3, 3, &lin, &mut out[..5], 2, false).is_err());
    }
}

#[test]
fn mamba_fast_matches_reference() {
    // The paper layer width (d = 512, d_inner = 1024, N = 16, R = 32) at
    // the paper's L2, the tiny one, and d_inner = 26 / 3 (not a whole
    // number of 16-lane blocks: masked columns) at lengths 1 and 3.
    for (cfg, len) in [
        (ModelConfig::tiny(), 11),
        (ModelConfig::paper(), ModelConfig::paper().l2()),
        (ModelConfig::tiny().with_d_model(13), 3),
        (ModelConfig::tiny().with_d_model(13), 1),
        (
            ModelConfig {
                expand: 3,
                ..ModelConfig::tiny().with_d_model(1)
            },
            4,
        ),
    ] {
        let cfg = ModelConfig {
            n_encoder_layers: 1,
            n_decoder_layers: 1,
            image_height: 32,
            image_width: 32,
            ..cfg
        };
        let weights = random_weights(&cfg, 5, DType::F32).expect("random model");
        let mixer = &weights.encoder[0].mixer;
        let reference = MambaWeights::from_params(mixer);
        let fast = MambaFast::from_params(mixer);
        let d = cfg.d_model;
        let mut rng = StdRng::seed_from_u64(14);
        let x = random(&mut rng, len * d, 1.0);
        let start = random(&mut rng, len * d, 1.0);
        let mut s = MambaScratch::new(&reference, len);
        let mut want = start.clone();
        mamba_residual(&reference, &x, len, &mut s, &mut want).unwrap();
        for isa in paths() {
            let mut got = start.clone();
            mamba_residual_fast(isa, &fast, &x, len, &mut s, &mut got).unwrap();
            FAST.check(&format!("{isa:?} mamba d={d} L={len}"), &got, &want);
        }
        let mut short = vec![0.0; len * d - 1];
        assert!(mamba_residual_fast(Isa::Portable, &fast, &x, len, &mut s, &mut short).is_err());
    }
}

/// The whole decoder on every path against the PyTorch fixtures (≤ 1e-4 at
/// every stage), printing the error each stage reaches.
#[test]
fn decoder_on_every_path_matches_fixtures() {
    for name in ["tiny", "paper256"] {
        let case = FixtureCase::load(name);
        let weights = ModelWeights::load(&case.checkpoint).expect("fixture checkpoint loads");
        let input = PolicyInput {
            frame: &case.image,
            proprio: &case.proprio,
            latent: &case.latent,
        };
        for isa in paths() {
            let mut decoder = CpuDecoder::with_isa(&weights, isa).expect("decoder");
            let trace = decoder.infer_traced(&input).expect("forward pass");
            for stage in Trace::NAMES {
                let (_, expected) = case.expected(stage);
                let got = &trace.get(stage).expect("stage traced").data;
                let err =
                    Tolerance::FIXTURE.check(&format!("{isa:?} {name}/{stage}"), got, &expected);
                println!("{isa:?} {name}/{stage}: error {err:.2e}");
            }
        }
    }
}

/// Every frame size runs on every path.
#[test]
fn decoder_on_every_path_runs_small_frames() {
    for (h, w) in [(1, 1), (2, 40), (4, 4), (7, 9)] {
        let cfg = ModelConfig {
            image_height: h,
            image_width: w,
            ..ModelConfig::tiny()
        };
        let weights = random_weights(&cfg, 3, DType::F32).expect("random model");
        let frame = vec![128u8; h * w * 3];
        let proprio = vec![0.5; cfg.history * cfg.proprio_width()];
        let latent = vec![0.0; cfg.latent_dim];
        let input = PolicyInput {
            frame: &frame,
            proprio: &proprio,
            latent: &latent,
        };
        let reference = CpuDecoder::with_isa(&weights, Isa::Portable)
            .expect("decoder")
            .infer(&input)
            .unwrap();
        for isa in paths() {
            let got = CpuDecoder::with_isa(&weights, isa)
                .expect("decoder")
                .infer(&input)
                .unwrap();
            Tolerance::FIXTURE.check(&format!("{isa:?} {h}x{w}"), &got.values, &reference.values);
        }
    }
}

/// `bench --json` prints one object with the documented keys, and the text
/// report gives GFLOP/s per stage.
#[test]
fn bench_json_reports_stages_and_gflops() {
    let run = |extra: &[&str]| {
        let mut args = vec![
            "bench", "--device", "cpu", "--config", "tiny", "--steps", "2", "--warmup", "0",
        ];
        args.extend_from_slice(extra);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_autograsp"))
            .args(&args)
            .output()
            .expect("autograsp runs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).expect("utf-8")
    };
    let text = run(&["--json"]);
    let v: serde_json::Value = serde_json::from_str(text.trim()).expect("one JSON object");
    assert!(v["device"].as_str().unwrap().starts_with("cpu"), "{v}");
    assert_eq!(v["steps"], 2, "{v}");
    let positive = |x: &serde_json::Value| x.as_f64().is_some_and(|x| x.is_finite() && x > 0.0);
    for key in ["median_ms", "min_ms", "max_ms"] {
        assert!(positive(&v[key]), "{key}: {v}");
    }
    for stage in ["backbone", "encoder", "decoder"] {
        assert!(positive(&v["stages"][stage]), "stages.{stage}: {v}");
        assert!(positive(&v["gflops"][stage]), "gflops.{stage}: {v}");
    }
    assert!(positive(&v["gflops"]["step"]), "{v}");
    assert!(v["min_ms"].as_f64() <= v["median_ms"].as_f64(), "{v}");
    // The host and the kernel table the step ran on.
    assert!(v["host"]["cores"].as_u64().is_some_and(|n| n >= 1), "{v}");
    assert!(
        v["host"]["cpu_model"]
            .as_str()
            .is_some_and(|s| !s.is_empty()),
        "{v}"
    );
    let table = Isa::detect().kernels();
    assert_eq!(v["cpu_kernels"]["tile"], table.names.tile, "{v}");
    for entry in ["winograd", "scan", "elementwise"] {
        assert!(
            v["cpu_kernels"][entry].is_string(),
            "cpu_kernels.{entry}: {v}"
        );
    }
    assert!(run(&[]).contains("GFLOP/s:"), "text report has GFLOP/s");
}
