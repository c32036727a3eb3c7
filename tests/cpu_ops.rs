//! CPU reference ops against naive implementations and their metamorphic
//! properties, on awkward shapes.

mod common;

use autograsp_engine::ops::{
    activation::{silu, softplus},
    conv1d::{causal_conv1d_silu, transpose_weight},
    conv2d::{Conv2dWeights, conv2d, conv2d_naive},
    flip::{conditional_flip, flip, flipped_index},
    layer_norm::{NormParams, layer_norm, two_norm},
    linear::{LinearWeights, linear},
    maxpool::maxpool_3x3_s2,
    scan_order::central_aware_scan,
    selective_scan::{ScanInputs, selective_scan, selective_scan_naive},
};
use autograsp_loaders::weights::fold_batch_norm;
use autograsp_loaders::{DType, Param};
use common::Tolerance;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn random(rng: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

const TIGHT: Tolerance = Tolerance { rel_to_max: 2e-6 };

#[test]
fn scan_order_small_grids() {
    assert_eq!(central_aware_scan(1, 1), vec![(0, 0)]);
    assert_eq!(
        central_aware_scan(1, 5),
        (0..5).map(|c| (0, c)).collect::<Vec<_>>()
    );
    assert_eq!(
        central_aware_scan(5, 1),
        (0..5).map(|r| (r, 0)).collect::<Vec<_>>()
    );
    assert_eq!(
        central_aware_scan(2, 3),
        vec![(0, 0), (0, 1), (0, 2), (1, 2), (1, 1), (1, 0)]
    );
    assert_eq!(
        central_aware_scan(3, 3),
        vec![
            (0, 0),
            (0, 1),
            (0, 2),
            (1, 2),
            (2, 2),
            (2, 1),
            (2, 0),
            (1, 0),
            (1, 1)
        ]
    );
    // A 3×4 grid leaves a one-row ring of two cells in the middle.
    assert_eq!(&central_aware_scan(3, 4)[10..], &[(1, 1), (1, 2)]);
    // A 4×3 grid leaves a one-column ring of two cells.
    assert_eq!(&central_aware_scan(4, 3)[10..], &[(1, 1), (2, 1)]);
}

#[test]
fn scan_order_8x10_rings() {
    let order = central_aware_scan(8, 10);
    assert_eq!(order.len(), 80);
    let mut seen = [[false; 10]; 8];
    for &(r, c) in &order {
        assert!(!seen[r][c], "({r},{c}) visited twice");
        seen[r][c] = true;
    }
    // Ring sizes 32, 24, 16, 8: ring i holds the cells at distance i from the border.
    let ring = |&(r, c): &(usize, usize)| r.min(c).min(7 - r).min(9 - c);
    let rings: Vec<usize> = order.iter().map(ring).collect();
    let mut bounds = vec![0];
    for (i, w) in rings.windows(2).enumerate() {
        assert!(w[1] >= w[0], "rings go outside in");
        if w[1] != w[0] {
            bounds.push(i + 1);
        }
    }
    bounds.push(80);
    let sizes: Vec<usize> = bounds.windows(2).map(|w| w[1] - w[0]).collect();
    assert_eq!(sizes, vec![32, 24, 16, 8]);
    assert_eq!(
        &order[..11],
        &[
            (0, 0),
            (0, 1),
            (0, 2),
            (0, 3),
            (0, 4),
            (0, 5),
            (0, 6),
            (0, 7),
            (0, 8),
            (0, 9),
            (1, 9)
        ]
    );
    assert_eq!(order[32], (1, 1));
    assert_eq!(*order.last().unwrap(), (4, 3));
}

#[test]
fn conv2d_matches_naive_on_padding_and_stride_edges() {
    let mut rng = StdRng::seed_from_u64(1);
    // (h, w, cin, cout, kernel, stride, pad)
    let cases = [
        (1, 1, 3, 5, 3, 1, 1),
        (1, 1, 2, 4, 7, 2, 3),
        (5, 7, 3, 9, 7, 2, 3),
        (6, 5, 4, 7, 3, 2, 1),
        (7, 9, 5, 3, 3, 1, 1),
        (4, 3, 6, 10, 1, 2, 0),
        (3, 3, 2, 2, 1, 1, 0),
        (2, 9, 1, 1, 3, 1, 1),
    ];
    let mut scratch = Vec::new();
    for (h, w, cin, cout, k, s, p) in cases {
        let x = random(&mut rng, h * w * cin, 1.0);
        let wt = random(&mut rng, cout * cin * k * k, 0.5);
        let b = random(&mut rng, cout, 0.5);
        let (want, oh, ow) = conv2d_naive(&x, h, w, &wt, &b, cout, cin, k, s, p);
        let packed = Conv2dWeights::from_oihw(&wt, cout, cin, k, s, p, b.clone());
        let res = random(&mut rng, oh * ow * cout, 1.0);
        let mut out = vec![f32::NAN; oh * ow * cout];
        let dims = conv2d(&x, h, w, &packed, None, false, &mut scratch, &mut out).unwrap();
        assert_eq!(dims, (oh, ow));
        let label = format!("conv {h}x{w}x{cin}->{cout} k{k}s{s}p{p}");
        TIGHT.check(&label, &out, &want);
        conv2d(&x, h, w, &packed, Some(&res), true, &mut scratch, &mut out).unwrap();
        let fused: Vec<f32> = want
            .iter()
            .zip(&res)
            .map(|(a, r)| (a + r).max(0.0))
            .collect();
        TIGHT.check(&format!("{label} +res relu"), &out, &fused);
    }
}

#[test]
fn folded_batch_norm_equals_unfolded() {
    let mut rng = StdRng::seed_from_u64(2);
    let (h, w, cin, cout, k) = (6, 5, 4, 8, 3);
    let x = random(&mut rng, h * w * cin, 1.0);
    let wt = random(&mut rng, cout * cin * k * k, 0.5);
    let gamma = random(&mut rng, cout, 1.0);
    let beta = random(&mut rng, cout, 1.0);
    let mean = random(&mut rng, cout, 1.0);
    let var: Vec<f32> = (0..cout).map(|_| rng.random_range(0.1..3.0)).collect();
    let eps = 1e-5;
    let param = Param {
        shape: vec![cout, cin, k, k],
        data: wt.clone(),
        dtype: DType::F32,
    };
    let folded = fold_batch_norm(param, &gamma, &beta, &mean, &var, eps, 2, 1);
    let (raw, oh, ow) = conv2d_naive(&x, h, w, &wt, &vec![0.0; cout], cout, cin, k, 2, 1);
    let unfolded: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let c = i % cout;
            (v - mean[c]) / (var[c] + eps).sqrt() * gamma[c] + beta[c]
        })
        .collect();
    let mut out = vec![0.0; oh * ow * cout];
    conv2d(
        &x,
        h,
        w,
        &Conv2dWeights::from_conv_bn(&folded),
        None,
        false,
        &mut Vec::new(),
        &mut out,
    )
    .unwrap();
    Tolerance { rel_to_max: 1e-5 }.check("folded BN", &out, &unfolded);
}

#[test]
fn maxpool_matches_naive_with_padding() {
    let mut rng = StdRng::seed_from_u64(3);
    for (h, w, c) in [(1, 1, 3), (2, 2, 1), (5, 7, 4), (8, 3, 2), (120, 160, 2)] {
        let x = random(&mut rng, h * w * c, 1.0);
        let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        let mut out = vec![0.0; oh * ow * c];
        assert_eq!(maxpool_3x3_s2(&x, h, w, c, &mut out).unwrap(), (oh, ow));
        for oy in 0..oh {
            for ox in 0..ow {
                for ch in 0..c {
                    let mut m = f32::NEG_INFINITY;
                    for iy in (2 * oy).saturating_sub(1)..=(2 * oy + 1).min(h - 1) {
                        for ix in (2 * ox).saturating_sub(1)..=(2 * ox + 1).min(w - 1) {
                            m = m.max(x[(iy * w + ix) * c + ch]);
                        }
                    }
                    assert_eq!(
                        out[(oy * ow + ox) * c + ch],
                        m,
                        "{h}x{w}x{c} at ({oy},{ox},{ch})"
                    );
                }
            }
        }
    }
}

/// Random `(u, Δ, A, [dr|B|C], D)` for a scan with a 3-wide Δ rank.
type ScanData = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);

fn scan_inputs(rng: &mut StdRng, len: usize, ch: usize, n: usize) -> ScanData {
    let u = random(rng, len * ch, 2.0);
    let delta: Vec<f32> = (0..len * ch)
        .map(|_| softplus(rng.random_range(-5.0..2.0)))
        .collect();
    let a: Vec<f32> = (0..ch * n)
        .map(|i| -((1 + i % n) as f32) * rng.random_range(0.5..1.5))
        .collect();
    let bc = random(rng, len * (3 + 2 * n), 1.0);
    let d = random(rng, ch, 1.0);
    (u, delta, a, bc, d)
}

#[test]
fn selective_scan_matches_triple_loop() {
    let mut rng = StdRng::seed_from_u64(4);
    for (len, ch, n) in [
        (1, 1, 1),
        (1, 33, 16),
        (7, 5, 3),
        (31, 70, 16),
        (131, 64, 16),
        (40, 97, 8),
    ] {
        let (u, delta, a, bc, d) = scan_inputs(&mut rng, len, ch, n);
        let stride = 3 + 2 * n;
        let x = ScanInputs {
            len,
            channels: ch,
            n,
            u: &u,
            delta: &delta,
            a: &a,
            b: &bc[3..],
            c: &bc[3 + n..],
            bc_stride: stride,
            d: &d,
        };
        let want = selective_scan_naive(&x);
        let mut y = vec![f32::NAN; len * ch];
        selective_scan(&x, &mut Vec::new(), &mut y).unwrap();
        Tolerance { rel_to_max: 2e-5 }.check(&format!("scan L{len} C{ch} N{n}"), &y, &want);
    }
}

#[test]
fn flip_twice_is_identity_and_conditional_flip_keeps_the_tail() {
    let mut rng = StdRng::seed_from_u64(5);
    for (rows, d) in [(1, 4), (2, 3), (111, 8), (131, 5)] {
        let x = random(&mut rng, rows * d, 1.0);
        let mut y = x.clone();
        flip(&mut y, rows, d).unwrap();
        for i in 0..rows {
            assert_eq!(
                &y[i * d..(i + 1) * d],
                &x[flipped_index(i, rows) * d..][..d]
            );
        }
        flip(&mut y, rows, d).unwrap();
        assert_eq!(x, y);
        let l1 = rows.div_ceil(2);
        conditional_flip(&mut y, l1, d).unwrap();
        assert_eq!(&y[l1 * d..], &x[l1 * d..], "tokens after L1 stay");
        assert_eq!(&y[..d], &x[(l1 - 1) * d..l1 * d]);
        conditional_flip(&mut y, l1, d).unwrap();
        assert_eq!(x, y);
    }
}

#[test]
fn layer_norm_and_two_norm_match_f64() {
    let mut rng = StdRng::seed_from_u64(6);
    let (rows, l1, d) = (9, 6, 37);
    let x: Vec<f32> = random(&mut rng, rows * d, 3.0)
        .iter()
        .map(|v| v + 5.0)
        .collect();
    let (g1, b1, g2, b2) = (
        random(&mut rng, d, 1.0),
        random(&mut rng, d, 1.0),
        random(&mut rng, d, 1.0),
        random(&mut rng, d, 1.0),
    );
    let reference = |row: &[f32], g: &[f32], b: &[f32]| -> Vec<f32> {
        let mean = row.iter().map(|v| *v as f64).sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        (0..d)
            .map(|j| {
                ((row[j] as f64 - mean) / (var + 1e-5).sqrt() * g[j] as f64 + b[j] as f64) as f32
            })
            .collect()
    };
    let mut out = vec![0.0; rows * d];
    two_norm(
        &x,
        rows,
        l1,
        NormParams {
            gamma: &g1,
            beta: &b1,
        },
        NormParams {
            gamma: &g2,
            beta: &b2,
        },
        1e-5,
        &mut out,
    )
    .unwrap();
    let want: Vec<f32> = x
        .chunks(d)
        .enumerate()
        .flat_map(|(t, row)| {
            if t < l1 {
                reference(row, &g1, &b1)
            } else {
                reference(row, &g2, &b2)
            }
        })
        .collect();
    Tolerance { rel_to_max: 1e-5 }.check("two_norm", &out, &want);
    layer_norm(&x, 1, &g1, &b1, 1e-5, &mut out).unwrap();
    Tolerance { rel_to_max: 1e-5 }.check(
        "layer_norm 1 row",
        &out[..d],
        &reference(&x[..d], &g1, &b1),
    );
}

#[test]
fn causal_conv1d_matches_naive() {
    let mut rng = StdRng::seed_from_u64(7);
    for (len, ch, k) in [(1, 3, 4), (3, 5, 4), (20, 7, 2), (131, 16, 4)] {
        let stride = 2 * ch + 1;
        let x = random(&mut rng, len * stride, 1.0);
        let w = random(&mut rng, ch * k, 1.0);
        let b = random(&mut rng, ch, 1.0);
        let mut out = vec![0.0; len * ch];
        causal_conv1d_silu(&x, stride, len, &transpose_weight(&w, ch), &b, &mut out).unwrap();
        let mut want = vec![0.0; len * ch];
        for t in 0..len {
            for c in 0..ch {
                let mut acc = b[c];
                for j in 0..k {
                    let src = t as isize - (k as isize - 1) + j as isize;
                    if src >= 0 {
                        acc += w[c * k + j] * x[src as usize * stride + c];
                    }
                }
                want[t * ch + c] = silu(acc);
            }
        }
        TIGHT.check(&format!("conv1d L{len} C{ch} K{k}"), &out, &want);
    }
}

#[test]
fn linear_matches_naive() {
    let mut rng = StdRng::seed_from_u64(8);
    for (rows, inf, outf) in [(1, 1, 1), (1, 36, 17), (111, 512, 33), (5, 3, 2048)] {
        let x = random(&mut rng, rows * inf, 1.0);
        let w = random(&mut rng, outf * inf, 1.0);
        let b = random(&mut rng, outf, 1.0);
        let lw = LinearWeights::from_rows(&w, outf, inf, Some(b.clone()));
        let mut out = vec![0.0; rows * outf];
        linear(&x, rows, &lw, &mut out).unwrap();
        let want: Vec<f32> = (0..rows * outf)
            .map(|i| {
                let (r, o) = (i / outf, i % outf);
                b[o] + (0..inf)
                    .map(|j| x[r * inf + j] as f64 * w[o * inf + j] as f64)
                    .sum::<f64>() as f32
            })
            .collect();
        Tolerance { rel_to_max: 1e-5 }.check(&format!("linear {rows}x{inf}->{outf}"), &out, &want);
    }
}

/// Issue 7, class 3: frames whose stem output is smaller than a later
/// layer's output (1×1 ends with a 1×1×512 map) ran out of scratch. Every
/// frame size the GPU path runs must run on the CPU, with finite actions.
#[test]
fn cpu_decoder_runs_small_and_odd_frames() {
    use autograsp_engine::{CpuDecoder, Policy, PolicyInput};
    use autograsp_loaders::ModelConfig;
    use autograsp_loaders::init::random_weights;
    for (h, w) in [(1, 1), (3, 3), (2, 40), (4, 4), (7, 9), (40, 2), (33, 65)] {
        let cfg = ModelConfig {
            image_height: h,
            image_width: w,
            ..ModelConfig::tiny()
        };
        let weights = random_weights(&cfg, 7, DType::F32).expect("valid random model");
        let mut decoder = CpuDecoder::new(&weights).expect("decoder");
        let frame: Vec<u8> = (0..h * w * 3).map(|i| (i * 37 % 256) as u8).collect();
        let proprio = vec![0.5; cfg.history * cfg.proprio_width()];
        let latent = vec![0.1; cfg.latent_dim];
        let input = PolicyInput {
            frame: &frame,
            proprio: &proprio,
            latent: &latent,
        };
        let actions = decoder
            .infer(&input)
            .unwrap_or_else(|e| panic!("{h}x{w}: {e}"));
        assert_eq!(actions.values.len(), cfg.chunk * cfg.joints, "{h}x{w}");
        assert!(
            actions.values.iter().all(|v| v.is_finite()),
            "{h}x{w}: non-finite action"
        );
        let trace = decoder.infer_traced(&input).expect("traced step");
        let features = trace.get("features").expect("features traced");
        assert_eq!(
            features.shape,
            vec![h.div_ceil(32), w.div_ceil(32), 512],
            "{h}x{w}"
        );
    }
}

/// Bad calls into the CPU ops are errors, not panics.
#[test]
fn cpu_ops_report_bad_shapes_as_errors() {
    use autograsp_engine::EngineError;
    let conv = Conv2dWeights::from_oihw(&[0.5; 4 * 3 * 9], 4, 3, 3, 2, 1, vec![0.0; 4]);
    let x = vec![1.0; 5 * 5 * 3];
    let mut out = vec![0.0; 3 * 3 * 4];
    let mut scratch = Vec::new();
    let shape_err = |r: Result<(usize, usize), EngineError>| {
        assert!(
            matches!(r, Err(EngineError::Shape { .. })),
            "expected a Shape error, got {r:?}"
        )
    };
    // Input shorter than h×w×cin.
    shape_err(conv2d(
        &x[..10],
        5,
        5,
        &conv,
        None,
        false,
        &mut scratch,
        &mut out,
    ));
    // Residual of the wrong size.
    shape_err(conv2d(
        &x,
        5,
        5,
        &conv,
        Some(&[0.0; 3]),
        false,
        &mut scratch,
        &mut out,
    ));
    // Output buffer too small.
    shape_err(conv2d(
        &x,
        5,
        5,
        &conv,
        None,
        false,
        &mut scratch,
        &mut out[..5],
    ));
    // A kernel larger than the padded input.
    let big = Conv2dWeights::from_oihw(&[0.5; 49], 1, 1, 7, 1, 0, vec![0.0]);
    shape_err(conv2d(
        &[0.0; 4],
        2,
        2,
        &big,
        None,
        false,
        &mut scratch,
        &mut out,
    ));
    assert!(out.iter().all(|v| *v == 0.0), "nothing written on error");
    assert!(conv2d(&x, 5, 5, &conv, None, false, &mut scratch, &mut out).is_ok());
    shape_err(maxpool_3x3_s2(&x[..7], 5, 5, 3, &mut out));
    shape_err(maxpool_3x3_s2(&x, 5, 5, 3, &mut out[..2]));
    shape_err(maxpool_3x3_s2(&[], 0, 0, 3, &mut out));
}
