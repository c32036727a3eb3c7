//! Timings of the CPU path's heaviest ops at the paper model's shapes, and
//! of whole decoder steps. Run with `cargo bench --bench cpu_ops [SECTION]`
//! (SECTION: matmul, conv, linear, cold, mamba, scan or decoder; all by
//! default).
//! (A plain harness: median of repeated runs after warm-up, GFLOP/s where
//! the op's work is well defined.)

use std::hint::black_box;
use std::time::Instant;

use autograsp_engine::ops::activation::softplus;
use autograsp_engine::ops::conv2d::{Conv2dWeights, conv2d};
use autograsp_engine::ops::conv2d_fast::{PackedConv, conv2d_fast, linear_fast};
use autograsp_engine::ops::gate::gate_silu;
use autograsp_engine::ops::gemm::matmul;
use autograsp_engine::ops::image_norm::normalize_imagenet;
use autograsp_engine::ops::image_norm_fast::normalize_imagenet_fast;
use autograsp_engine::ops::isa::Isa;
use autograsp_engine::ops::linear::{LinearWeights, linear};
use autograsp_engine::ops::mamba::{MambaScratch, MambaWeights, mamba_residual};
use autograsp_engine::ops::mamba_fast::{MambaFast, mamba_residual_fast};
use autograsp_engine::ops::selective_scan::{ScanInputs, selective_scan};
use autograsp_engine::ops::selective_scan_fast::{
    Delta, ScanFast, pack_a, pack_dt_weight, selective_scan_fast,
};
use autograsp_engine::ops::winograd::{WinogradConv, conv2d_winograd};
use autograsp_engine::{CpuDecoder, Policy, PolicyInput};
use autograsp_loaders::{DType, ModelConfig, ModelPlan};

/// Median seconds of `runs` calls after two warm-up calls, or the fastest
/// call with `AUTOGRASP_BENCH_STAT=min` (steadier on a shared machine,
/// where other work stretches some calls).
fn time(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    if std::env::var("AUTOGRASP_BENCH_STAT").is_ok_and(|v| v == "min") {
        t[0]
    } else {
        t[runs / 2]
    }
}

fn report(name: &str, secs: f64, flops: f64) {
    if flops > 0.0 {
        println!(
            "{name:<44} {:>9.3} ms  {:>7.1} GFLOP/s",
            secs * 1e3,
            flops / secs / 1e9
        );
    } else {
        println!("{name:<44} {:>9.3} ms", secs * 1e3);
    }
}

/// The AMX and AVX-512 paths where this CPU has them, else the fastest
/// one (the cold sections compare the tile unit with the vector one).
fn vector_paths() -> Vec<Isa> {
    let fast: Vec<Isa> = Isa::available()
        .into_iter()
        .filter(|i| matches!(i, Isa::Amx | Isa::Avx512))
        .collect();
    if fast.is_empty() {
        vec![Isa::detect()]
    } else {
        fast
    }
}

/// Whether to run a section: every one, or those whose name contains the
/// first argument that is not an option (`cargo bench --bench cpu_ops conv`).
fn wanted(section: &str) -> bool {
    std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .is_none_or(|f| section.contains(f.as_str()))
}

fn main() {
    println!(
        "threads: {}, fast paths: {:?}",
        rayon::current_num_threads(),
        Isa::available()
    );
    if wanted("matmul") {
        for (m, n, k) in [
            (111, 2048, 512),
            (131, 512, 1024),
            (131, 64, 1024),
            (4800, 64, 576),
            (300, 512, 4608),
        ] {
            let a = vec![0.5f32; m * k];
            let b = vec![0.25f32; k * n];
            let mut c = vec![0.0f32; m * n];
            let s = time(30, || {
                matmul(m, n, k, black_box(&a), black_box(&b), &mut c, false).unwrap()
            });
            report(
                &format!("matmul {m}x{k} · {k}x{n}"),
                s,
                2.0 * (m * n * k) as f64,
            );
        }
    }
    if wanted("conv") {
        // (h, w, cin, cout, kernel, stride, pad): the stem, one conv per
        // stage, and the strided 3×3 and 1×1 (shortcut) convolutions that
        // open layers 2–4.
        for (h, w, cin, cout, k, st, p) in [
            (240, 320, 3, 64, 7, 2, 3),
            (60, 80, 64, 64, 3, 1, 1),
            (30, 40, 128, 128, 3, 1, 1),
            (15, 20, 256, 256, 3, 1, 1),
            (8, 10, 512, 512, 3, 1, 1),
            (60, 80, 64, 128, 3, 2, 1),
            (60, 80, 64, 128, 1, 2, 0),
            (15, 20, 256, 512, 1, 2, 0),
        ] {
            let conv = Conv2dWeights::from_oihw(
                &vec![0.01; cout * cin * k * k],
                cout,
                cin,
                k,
                st,
                p,
                vec![0.0; cout],
            );
            let x = vec![0.5f32; h * w * cin];
            let (oh, ow) = (conv.out_size(h), conv.out_size(w));
            let mut out = vec![0.0; oh * ow * cout];
            let mut scratch = Vec::new();
            let s = time(20, || {
                conv2d(
                    black_box(&x),
                    h,
                    w,
                    &conv,
                    None,
                    true,
                    &mut scratch,
                    &mut out,
                )
                .expect("bench shapes fit");
            });
            let flops = 2.0 * (oh * ow * cout * cin * k * k) as f64;
            report(&format!("conv2d {h}x{w}x{cin}->{cout} k{k}/{st}"), s, flops);
            let packed = PackedConv::from_oihw(
                &vec![0.01; cout * cin * k * k],
                cout,
                cin,
                k,
                st,
                p,
                &vec![0.0; cout],
            );
            let mut padded = Vec::new();
            for isa in Isa::available() {
                let f = time(20, || {
                    conv2d_fast(
                        isa,
                        black_box(&x),
                        h,
                        w,
                        &packed,
                        None,
                        true,
                        &mut padded,
                        &mut out,
                    )
                    .expect("bench shapes fit");
                });
                report(&format!("  fast {:?} ({:.2}x)", isa, s / f), f, flops);
            }
            // Winograd F(2,3) where the decoder uses it (layers 1–3); GFLOP/s
            // counted as the direct convolution's work.
            let Some(wino) = WinogradConv::from_oihw(
                &vec![0.01; cout * cin * k * k],
                cout,
                cin,
                k,
                st,
                p,
                &vec![0.0; cout],
            ) else {
                continue;
            };
            for isa in Isa::available() {
                let f = time(20, || {
                    conv2d_winograd(
                        isa,
                        black_box(&x),
                        h,
                        w,
                        &wino,
                        None,
                        true,
                        &mut padded,
                        &mut out,
                    )
                    .expect("bench shapes fit");
                });
                report(&format!("  winograd {:?} ({:.2}x)", isa, s / f), f, flops);
            }
        }
    }
    if wanted("linear") {
        // The Mamba projections at L1 = 111 / L2 = 131 (paper): reference
        // (gemm crate, packs per call) against the packed kernel.
        for (rows, inf, outf) in [(111, 512, 2048), (131, 1024, 64), (131, 1024, 512)] {
            let wt = vec![0.01f32; outf * inf];
            let x = vec![0.5f32; rows * inf];
            let mut out = vec![0.0f32; rows * outf];
            let reference = LinearWeights::from_rows(&wt, outf, inf, None);
            let packed = PackedConv::from_linear_rows(&wt, outf, inf, None);
            let flops = 2.0 * (rows * inf * outf) as f64;
            let s = time(30, || {
                linear(black_box(&x), rows, &reference, &mut out).unwrap()
            });
            report(&format!("linear {rows}x{inf}->{outf}"), s, flops);
            for isa in Isa::available() {
                let f = time(30, || {
                    linear_fast(
                        isa,
                        black_box(&x),
                        rows,
                        inf,
                        &packed,
                        &mut out,
                        outf,
                        false,
                    )
                    .expect("bench shapes fit");
                });
                report(&format!("  fast {:?} ({:.2}x)", isa, s / f), f, flops);
            }
        }
    }
    if wanted("cold") {
        // The packed kernels as the decoder runs them: each call on other
        // weights than the last (rotating over more than L2 and most of L3
        // holds), so weights stream from memory; best of 8 rounds.
        let best = |calls: usize, mut f: Box<dyn FnMut(usize) + '_>| {
            (0..8)
                .map(|_| {
                    let s = Instant::now();
                    (0..calls).for_each(&mut f);
                    s.elapsed().as_secs_f64() / calls as f64
                })
                .fold(f64::MAX, f64::min)
        };
        for (rows, inf, outf) in [(131, 512, 2048), (131, 1024, 512)] {
            let wt = vec![0.01f32; outf * inf];
            let sets: Vec<PackedConv> = (0..24)
                .map(|_| PackedConv::from_linear_rows(&wt, outf, inf, None))
                .collect();
            let x = vec![0.5f32; rows * inf];
            let mut out = vec![0.0f32; rows * outf];
            for isa in vector_paths() {
                let s = best(
                    48,
                    Box::new(|i| {
                        linear_fast(isa, &x, rows, inf, &sets[i % 24], &mut out, outf, false)
                            .expect("bench shapes fit")
                    }),
                );
                let flops = 2.0 * (rows * inf * outf) as f64;
                report(
                    &format!("cold linear {rows}x{inf}->{outf} ({isa:?})"),
                    s,
                    flops,
                );
            }
        }
        for (h, w, cin, cout, st) in [(8, 10, 512, 512, 1), (60, 80, 64, 128, 2)] {
            let wt = vec![0.01f32; cout * cin * 9];
            let sets: Vec<PackedConv> = (0..8)
                .map(|_| PackedConv::from_oihw(&wt, cout, cin, 3, st, 1, &vec![0.0; cout]))
                .collect();
            let x = vec![0.5f32; h * w * cin];
            let (oh, ow) = (sets[0].out_size(h), sets[0].out_size(w));
            let mut out = vec![0.0; oh * ow * cout];
            let mut padded = Vec::new();
            for isa in vector_paths() {
                let s = best(
                    16,
                    Box::new(|i| {
                        conv2d_fast(
                            isa,
                            &x,
                            h,
                            w,
                            &sets[i % 8],
                            None,
                            true,
                            &mut padded,
                            &mut out,
                        )
                        .expect("bench shapes fit");
                    }),
                );
                let flops = 2.0 * (oh * ow * cout * cin * 9) as f64;
                report(
                    &format!("cold conv2d {h}x{w}x{cin}->{cout} k3/{st} ({isa:?})"),
                    s,
                    flops,
                );
            }
        }
        // Winograd as the decoder runs layers 3 and 4 (16 MiB of
        // transformed weights a layer-4 convolution); GFLOP/s of the direct
        // convolution's work.
        for (h, w, c, sets) in [(15, 20, 256, 24), (8, 10, 512, 8)] {
            let wt = vec![0.01f32; c * c * 9];
            let wsets: Vec<WinogradConv> = (0..sets)
                .map(|_| {
                    WinogradConv::from_oihw(&wt, c, c, 3, 1, 1, &vec![0.0; c]).expect("eligible")
                })
                .collect();
            let x = vec![0.5f32; h * w * c];
            let mut out = vec![0.0; h * w * c];
            let mut scratch = Vec::new();
            let isa = Isa::detect();
            let s = best(
                2 * sets,
                Box::new(|i| {
                    conv2d_winograd(
                        isa,
                        &x,
                        h,
                        w,
                        &wsets[i % sets],
                        None,
                        true,
                        &mut scratch,
                        &mut out,
                    )
                    .expect("bench shapes fit");
                }),
            );
            let flops = 2.0 * (h * w * c * c * 9) as f64;
            report(
                &format!("cold winograd {h}x{w}x{c}->{c} ({isa:?})"),
                s,
                flops,
            );
        }
    }
    if wanted("mamba") {
        // One whole Mamba layer of the paper decoder (L2 tokens).
        {
            let cfg = ModelConfig {
                n_encoder_layers: 1,
                n_decoder_layers: 1,
                ..ModelConfig::paper()
            };
            let weights =
                autograsp_loaders::init::random_weights(&cfg, 0, DType::F32).expect("random model");
            let mixer = &weights.encoder[0].mixer;
            let (reference, fast) = (
                MambaWeights::from_params(mixer),
                MambaFast::from_params(mixer),
            );
            let len = cfg.l2();
            let x = vec![0.1f32; len * cfg.d_model];
            let mut res = vec![0.0f32; len * cfg.d_model];
            let mut scratch = MambaScratch::new(&reference, len);
            let s = time(20, || {
                mamba_residual(&reference, black_box(&x), len, &mut scratch, &mut res)
                    .expect("fits")
            });
            // The layer's own cost declaration (the decoder's layer runs over L2).
            let plan = ModelPlan::new(&cfg).expect("valid config");
            let flops = 2.0 * plan.decoder[0].mixer.projection_macs() as f64;
            report(
                &format!("mamba layer L{len} (projections' GFLOP/s)"),
                s,
                flops,
            );
            for isa in Isa::available() {
                let f = time(20, || {
                    mamba_residual_fast(isa, &fast, black_box(&x), len, &mut scratch, &mut res)
                        .expect("fits")
                });
                report(&format!("  fast {:?} ({:.2}x)", isa, s / f), f, flops);
            }
        }
    }
    if wanted("scan") {
        let (len, ch, n) = (131, 1024, 16);
        let u = vec![0.1f32; len * ch];
        let delta = vec![0.01f32; len * ch];
        let a = vec![-1.0f32; ch * n];
        let bc = vec![0.2f32; len * (32 + 2 * n)];
        let d = vec![1.0f32; ch];
        let mut y = vec![0.0; len * ch];
        let mut scratch = Vec::new();
        let x = ScanInputs {
            len,
            channels: ch,
            n,
            u: &u,
            delta: &delta,
            a: &a,
            b: &bc[32..],
            c: &bc[32 + n..],
            bc_stride: 32 + 2 * n,
            d: &d,
        };
        let s = time(30, || {
            selective_scan(black_box(&x), &mut scratch, &mut y).unwrap()
        });
        report(&format!("selective_scan L{len} C{ch} N{n}"), s, 0.0);
        let a2 = pack_a(&a, ch, n);
        let fast = ScanFast {
            len,
            channels: ch,
            n,
            u: &u,
            delta: Delta::Given(&delta),
            a2: &a2,
            b: &bc[32..],
            c: &bc[32 + n..],
            bc_stride: 32 + 2 * n,
            d: &d,
            gate: None,
        };
        for isa in Isa::available() {
            let f = time(30, || {
                selective_scan_fast(isa, black_box(&fast), &mut y).expect("bench shapes fit")
            });
            report(&format!("  fast {:?} ({:.2}x)", isa, s / f), f, 0.0);
        }
        // The whole Δ → scan → gate stage of a Mamba layer: dt_proj on the
        // packed kernel, softplus, the reference scan and the gate as four
        // passes, against the fused fast scan.
        let (r, dbl) = (32, 32 + 2 * n);
        let x_dbl: Vec<f32> = (0..len * dbl)
            .map(|i| (i % 7) as f32 * 0.05 - 0.15)
            .collect();
        let dt_w: Vec<f32> = (0..ch * r).map(|i| (i % 5) as f32 * 0.02 - 0.04).collect();
        let dt_b = vec![-2.0f32; ch];
        let g = vec![0.3f32; len * 2 * ch];
        let dt_packed = PackedConv::from_linear_rows(&dt_w, ch, r, Some(&dt_b));
        let wt = pack_dt_weight(&dt_w, ch, r);
        let mut delta_buf = vec![0.0f32; len * ch];
        let isa = Isa::detect();
        let s = time(30, || {
            linear_fast(isa, &x_dbl, len, dbl, &dt_packed, &mut delta_buf, ch, false)
                .expect("bench shapes fit");
            delta_buf.iter_mut().for_each(|v| *v = softplus(*v));
            let x = ScanInputs {
                delta: &delta_buf,
                b: &x_dbl[r..],
                c: &x_dbl[r + n..],
                bc_stride: dbl,
                ..x
            };
            selective_scan(black_box(&x), &mut scratch, &mut y).unwrap();
            gate_silu(&mut y, ch, &g[ch..], 2 * ch).unwrap();
        });
        report(
            &format!("dt_proj+softplus+scan+gate L{len} ({isa:?})"),
            s,
            0.0,
        );
        let fused = ScanFast {
            delta: Delta::Projected {
                x: &x_dbl,
                stride: dbl,
                rank: r,
                weight_t: &wt,
                bias: &dt_b,
            },
            b: &x_dbl[r..],
            c: &x_dbl[r + n..],
            bc_stride: dbl,
            gate: Some((&g[ch..], 2 * ch)),
            ..fast
        };
        let f = time(30, || {
            selective_scan_fast(isa, black_box(&fused), &mut y).expect("bench shapes fit")
        });
        report(&format!("  fused fast scan ({:.2}x)", s / f), f, 0.0);
    }
    if wanted("image") {
        // Step 1 on the paper frame (240 × 320 RGB8).
        let frame: Vec<u8> = (0..240 * 320 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let mut out = vec![0.0f32; frame.len()];
        let s = time(30, || {
            normalize_imagenet(black_box(&frame), &mut out).unwrap()
        });
        report("normalize_imagenet 240x320", s, 0.0);
        for isa in Isa::available() {
            let f = time(30, || {
                normalize_imagenet_fast(isa, black_box(&frame), &mut out).unwrap()
            });
            report(&format!("  fast {:?} ({:.2}x)", isa, s / f), f, 0.0);
        }
    }
    if wanted("decoder") {
        for (name, cfg) in [
            ("tiny", ModelConfig::tiny()),
            ("paper", ModelConfig::paper()),
        ] {
            let weights =
                autograsp_loaders::init::random_weights(&cfg, 0, DType::F32).expect("random model");
            let mut dec = CpuDecoder::new(&weights).expect("decoder");
            println!("decoder device: {}", dec.device());
            let frame = vec![128u8; cfg.image_height * cfg.image_width * 3];
            let proprio = vec![1.0f32; cfg.history * cfg.proprio_width()];
            let latent = vec![0.0f32; cfg.latent_dim];
            let input = PolicyInput {
                frame: &frame,
                proprio: &proprio,
                latent: &latent,
            };
            let s = time(if name == "tiny" { 50 } else { 10 }, || {
                dec.infer(black_box(&input)).expect("step");
            });
            report(&format!("decoder step ({name})"), s, 0.0);
        }
    }
}
