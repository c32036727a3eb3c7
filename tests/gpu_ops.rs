//! Every WGSL kernel against its CPU reference in `autograsp_engine::ops`,
//! on random data and awkward shapes (not multiples of the tile, length 1,
//! the model's largest shapes), with F32 and F16 weights.
//!
//! Run one at a time: `cargo test --test gpu_ops -- --test-threads=1`.
//! Without an adapter every test prints why it is skipped; with
//! `AUTOGRASP_REQUIRE_GPU=1` it fails instead.

mod gpu_support;

use autograsp_engine::gpu::GpuContext;
use autograsp_engine::gpu::conv1d::conv1d_silu;
use autograsp_engine::gpu::conv2d::{
    ConvRead, FusedDownsample, GpuConv, PooledMap, block_scale_bias, conv2d, conv2d_downsampled,
    conv2d_pooled, conv2d_rgb8, downsample_fits, pooled_reads_fit,
};
use autograsp_engine::gpu::flip::IndexMap;
use autograsp_engine::gpu::gemm::{
    GemmShape, Prologue, conv_weights_tap_major, linear, linear_fused, variant,
};
use autograsp_engine::gpu::head;
use autograsp_engine::gpu::image_norm::{image_norm, pack_bytes};
use autograsp_engine::gpu::layer_norm::{self, two_norm};
use autograsp_engine::gpu::maxpool::maxpool3x3s2;
use autograsp_engine::gpu::selective_scan::{
    Reduction, ScanBuffers, ScanPlan, ScanShape, selective_scan, selective_scan_planned,
};
use autograsp_engine::gpu::tokens::{GpuTokenParams, ImageProj, image_tokens, tokens};
use autograsp_engine::ops;
use autograsp_engine::ops::layer_norm::NormParams;
use autograsp_engine::ops::linear::LinearWeights;
use autograsp_loaders::weights::fold_batch_norm;
use autograsp_loaders::{DType, LayerNormParams, ModelConfig, ModelWeights, Param};
use gpu_support::{PLANNINGS, check, context, plan_as, random, to_f16_exact};

/// F32 kernels agree with the CPU to rounding; this bounds every op test.
const TOL: f32 = 1e-4;

fn param(shape: Vec<usize>, data: Vec<f32>, dtype: DType) -> Param {
    Param { shape, data, dtype }
}

#[allow(clippy::too_many_arguments)]
fn gemm_case(
    ctx: &mut GpuContext,
    seed: u64,
    (m, n, k): (usize, usize, usize),
    lda: usize,
    a_off: usize,
    f16: bool,
    with_bias: bool,
    accumulate: bool,
) {
    let a = random(seed, a_off + m * lda, 1.0);
    let mut w = random(seed + 1, n * k, 1.0 / (k as f32).sqrt());
    if f16 {
        w = to_f16_exact(&w);
    }
    let bias = random(seed + 2, n, 0.5);
    let c0 = random(seed + 3, m * n, 1.0);

    let a_buf = ctx.upload_f32("a", &a);
    let w_buf = ctx.upload_weight("w", &w, f16);
    assert_eq!(
        w_buf.dtype == autograsp_engine::gpu::DeviceDType::F16,
        f16 && ctx.f16_weights()
    );
    let b_buf = ctx.upload_f32("bias", &bias);
    let c_buf = ctx.upload_f32("c", if accumulate { &c0 } else { &[] });
    let c_buf = if accumulate {
        c_buf
    } else {
        ctx.storage_f32("c", m * n)
    };
    let shape = GemmShape {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        lda: lda as u32,
        ldc: n as u32,
        a_off: a_off as u32,
        c_off: 0,
        pad: 0,
    };
    let v = variant(&shape, &ctx.tile_plan());
    let d = linear(
        ctx,
        "gemm",
        shape,
        &a_buf,
        &w_buf,
        with_bias.then_some(&b_buf),
        &c_buf,
        accumulate,
    )
    .unwrap();
    assert_eq!(d.constant("SK").unwrap_or(1.0), v.k_groups as f64);
    assert_eq!(d.constant("SPLITS").unwrap_or(1.0), v.splits as f64);
    let split = if v.k_groups > 1 {
        format!(" split-K x{}", v.k_groups)
    } else if v.splits > 1 {
        format!(" split-K across x{} workgroups", v.splits)
    } else {
        String::new()
    };
    let got = ctx.run(&[d], &[(&c_buf, m * n)]).unwrap().remove(0);

    let wt = LinearWeights::from_rows(&w, n, k, None).weight_t;
    let mut want: Vec<f32> = (0..m * n)
        .map(|i| (if accumulate { c0[i] } else { 0.0 }) + if with_bias { bias[i % n] } else { 0.0 })
        .collect();
    ops::gemm::matmul_lda(m, n, k, &a[a_off..], lda, &wt, &mut want, true).unwrap();
    check(
        &format!(
            "gemm {m}x{n}x{k} lda {lda} off {a_off} {} {}{}{} [{} {}x{}{}]",
            if f16 { "f16" } else { "f32" },
            if with_bias { "bias" } else { "" },
            if accumulate { " acc" } else { "" },
            split,
            v.entry,
            v.tile_m,
            v.tile_n,
            if v.check_bounds { "" } else { " nobounds" }
        ),
        &got,
        &want,
        TOL,
    );
}

#[test]
fn gemm_matches_cpu_on_awkward_and_model_shapes() {
    let Some(mut ctx) = context("gemm_matches_cpu_on_awkward_and_model_shapes") else {
        return;
    };
    let mut seed = 10;
    for f16 in [false, true] {
        for &(shape, lda, off, bias, acc) in &[
            ((1, 1, 1), 1, 0, true, false),
            ((1, 7, 5), 5, 0, true, true),            // matvec, tiny
            ((1, 512, 512), 512, 0, true, false),     // matvec, latent-like
            ((3, 5, 7), 7, 0, false, false),          // scalar, all ragged
            ((65, 33, 17), 17, 0, true, true),        // scalar, one past the tile
            ((64, 64, 64), 64, 0, true, false),       // vec4, no bounds checks
            ((1280, 64, 32), 32, 0, false, false),    // 64-row tiles, no bounds
            ((131, 48, 512), 512, 0, false, false),   // x_proj (d 256)
            ((131, 512, 32), 64, 0, true, false),     // dt_proj: strided A
            ((131, 512, 16), 48, 4, true, false),     // strided, offset A
            ((111, 6, 2), 48, 0, true, false),        // tiny dt_rank, scalar
            ((131, 512, 1024), 1024, 0, false, true), // out_proj (d 512)
            ((80, 512, 512), 512, 0, true, false),    // image_proj (paper)
        ] {
            gemm_case(&mut ctx, seed, shape, lda, off, f16, bias, acc);
            seed += 10;
        }
    }
    // The largest GEMM of the paper model, once: in_proj at d = 512.
    gemm_case(&mut ctx, 999, (131, 2048, 512), 512, 0, true, false, false);
}

#[allow(clippy::too_many_arguments)]
fn conv_case(
    ctx: &mut GpuContext,
    seed: u64,
    (h, w, cin, cout): (usize, usize, usize, usize),
    (k, stride, pad): (usize, usize, usize),
    residual: bool,
    relu: bool,
    f16: bool,
) {
    let fan_in = cin * k * k;
    let mut weight = random(seed, cout * fan_in, (6.0 / fan_in as f32).sqrt());
    if f16 {
        weight = to_f16_exact(&weight);
    }
    let gamma: Vec<f32> = random(seed + 1, cout, 0.5)
        .iter()
        .map(|v| v + 1.0)
        .collect();
    let beta = random(seed + 2, cout, 0.2);
    let mean = random(seed + 3, cout, 0.2);
    let var: Vec<f32> = random(seed + 4, cout, 0.5)
        .iter()
        .map(|v| v + 1.0)
        .collect();
    let dtype = if f16 { DType::F16 } else { DType::F32 };
    let cb = fold_batch_norm(
        param(vec![cout, cin, k, k], weight, dtype),
        &gamma,
        &beta,
        &mean,
        &var,
        1e-5,
        stride,
        pad,
    );
    let x = random(seed + 5, h * w * cin, 1.0);
    let gc = GpuConv::upload(ctx, "conv", &cb);
    let shape = gc.shape(h, w);
    let (ho, wo) = (shape.ho(), shape.wo());
    let res = random(seed + 6, ho * wo * cout, 1.0);
    let x_buf = ctx.upload_f32("x", &x);
    let r_buf = ctx.upload_f32("res", &res);
    let o_buf = ctx.storage_f32("out", ho * wo * cout);
    let d = conv2d(
        ctx,
        "conv",
        &gc,
        h,
        w,
        &x_buf,
        residual.then_some(&r_buf),
        relu,
        &o_buf,
    )
    .unwrap();
    let entry = match (d.constant("SK"), d.constant("SPLITS")) {
        (Some(sk), _) if sk > 1.0 => format!("{} split-K x{sk}", d.entry),
        (_, Some(s)) if s > 1.0 => format!("{} split-K across x{s} workgroups", d.entry),
        _ => d.entry.to_string(),
    };
    let got = ctx
        .run(&[d], &[(&o_buf, ho * wo * cout)])
        .unwrap()
        .remove(0);

    let cw = ops::conv2d::Conv2dWeights::from_conv_bn(&cb);
    let mut want = vec![0.0; ho * wo * cout];
    let mut scratch = Vec::new();
    ops::conv2d::conv2d(
        &x,
        h,
        w,
        &cw,
        residual.then_some(res.as_slice()),
        relu,
        &mut scratch,
        &mut want,
    )
    .unwrap();
    check(
        &format!(
            "conv {h}x{w}x{cin}->{cout} k{k}/{stride} p{pad}{}{} {} [{entry}]",
            if residual { " +res" } else { "" },
            if relu { " relu" } else { "" },
            if f16 { "f16" } else { "f32" }
        ),
        &got,
        &want,
        TOL,
    );
}

#[test]
fn conv2d_matches_cpu_with_fused_epilogues() {
    let Some(mut ctx) = context("conv2d_matches_cpu_with_fused_epilogues") else {
        return;
    };
    let mut seed = 100;
    for f16 in [false, true] {
        for &(dims, geom, res, relu) in &[
            ((1, 1, 3, 1), (7, 2, 3), false, true), // a 1×1 input, one channel out
            ((37, 45, 3, 64), (7, 2, 3), false, true), // the stem on an odd frame
            ((15, 20, 64, 64), (3, 1, 1), true, true), // basic block conv2 + residual
            ((15, 20, 64, 128), (3, 2, 1), false, true), // stride-2 conv1
            ((15, 20, 64, 128), (1, 2, 0), false, false), // downsample shortcut
            ((9, 7, 5, 10), (3, 1, 1), true, false), // scalar path, ragged
            ((8, 8, 16, 64), (3, 1, 1), false, true), // 64 rows × 64: no bounds
            ((4, 5, 512, 512), (3, 1, 1), true, true), // layer4 (K = 4608)
        ] {
            conv_case(&mut ctx, seed, dims, geom, res, relu, f16);
            seed += 10;
        }
    }
    // The model's largest convolution: the stem on a 240×320 frame.
    conv_case(
        &mut ctx,
        900,
        (240, 320, 3, 64),
        (7, 2, 3),
        false,
        true,
        true,
    );
}

#[test]
fn stem_on_rgb8_matches_cpu_image_norm_then_conv() {
    let Some(mut ctx) = context("stem_on_rgb8_matches_cpu_image_norm_then_conv") else {
        return;
    };
    let mut seed = 4000;
    for planning in PLANNINGS {
        plan_as(&mut ctx, planning);
        for f16 in [false, true] {
            for &(h, w, cout, (k, stride, pad)) in &[
                (1, 1, 1, (7, 2, 3)),      // one pixel: all padding but the centre
                (5, 7, 10, (3, 1, 1)),     // H*W*3 not a multiple of 4, ragged N
                (37, 45, 64, (7, 2, 3)),   // ragged M
                (240, 320, 64, (7, 2, 3)), // the paper stem
            ] {
                let fan_in = 3 * k * k;
                let mut weight = random(seed, cout * fan_in, (6.0 / fan_in as f32).sqrt());
                if f16 {
                    weight = to_f16_exact(&weight);
                }
                let gamma: Vec<f32> = random(seed + 1, cout, 0.5)
                    .iter()
                    .map(|v| v + 1.0)
                    .collect();
                let beta = random(seed + 2, cout, 0.2);
                let mean = random(seed + 3, cout, 0.2);
                let var: Vec<f32> = random(seed + 4, cout, 0.5)
                    .iter()
                    .map(|v| v + 1.0)
                    .collect();
                let dtype = if f16 { DType::F16 } else { DType::F32 };
                let cb = fold_batch_norm(
                    param(vec![cout, 3, k, k], weight, dtype),
                    &gamma,
                    &beta,
                    &mean,
                    &var,
                    1e-5,
                    stride,
                    pad,
                );
                let frame: Vec<u8> = (0..h * w * 3)
                    .map(|i| ((i as u64 * 2654435761 + seed) >> 5) as u8)
                    .collect();
                seed += 10;
                let gc = GpuConv::upload(&mut ctx, "stem", &cb);
                let shape = gc.shape(h, w);
                let (ho, wo) = (shape.ho(), shape.wo());
                let fb = ctx.upload_u32("frame", &pack_bytes(&frame));
                let ob = ctx.storage_f32("out", ho * wo * cout);
                let d = conv2d_rgb8(&mut ctx, "stem", &gc, h, w, &fb, true, &ob).unwrap();
                assert_eq!(d.entry, "conv_rgb8");
                let sk = d.constant("SK").unwrap_or(1.0);
                let got = ctx.run(&[d], &[(&ob, ho * wo * cout)]).unwrap().remove(0);
                let mut img = vec![0.0; h * w * 3];
                ops::image_norm::normalize_imagenet(&frame, &mut img).unwrap();
                let cw = ops::conv2d::Conv2dWeights::from_conv_bn(&cb);
                let mut want = vec![0.0; ho * wo * cout];
                let mut scratch = Vec::new();
                ops::conv2d::conv2d(&img, h, w, &cw, None, true, &mut scratch, &mut want).unwrap();
                check(
                    &format!(
                        "image_norm+conv {h}x{w}x3->{cout} k{k}/{stride} p{pad} relu {} [SK {sk}]",
                        if f16 { "f16" } else { "f32" }
                    ),
                    &got,
                    &want,
                    TOL,
                );
            }
        }
    }
    // Any other channel count is an error, not a misread frame.
    let cb = fold_batch_norm(
        param(vec![4, 2, 3, 3], vec![0.1; 72], DType::F32),
        &[1.0; 4],
        &[0.0; 4],
        &[0.0; 4],
        &[1.0; 4],
        1e-5,
        1,
        1,
    );
    let gc = GpuConv::upload(&mut ctx, "two-channel", &cb);
    let fb = ctx.upload_u32("frame", &[0; 4]);
    let ob = ctx.storage_f32("out", 4 * 4);
    let e = conv2d_rgb8(&mut ctx, "two-channel", &gc, 2, 2, &fb, true, &ob).unwrap_err();
    assert!(e.to_string().contains("3 channels"), "{e}");
    // A caller's shape mistake is typed, as on the CPU path.
    assert!(
        matches!(
            e,
            autograsp_engine::EngineError::Shape {
                expected: 3,
                actual: 2,
                ..
            }
        ),
        "{e:?}"
    );
}

/// A random conv + folded BN.
fn random_conv_bn(
    seed: u64,
    (cout, cin): (usize, usize),
    (k, stride, pad): (usize, usize, usize),
    f16: bool,
) -> autograsp_loaders::ConvBn {
    let fan_in = cin * k * k;
    let mut weight = random(seed, cout * fan_in, (6.0 / fan_in as f32).sqrt());
    if f16 {
        weight = to_f16_exact(&weight);
    }
    let gamma: Vec<f32> = random(seed + 1, cout, 0.5)
        .iter()
        .map(|v| v + 1.0)
        .collect();
    let var: Vec<f32> = random(seed + 4, cout, 0.5)
        .iter()
        .map(|v| v + 1.0)
        .collect();
    let dtype = if f16 { DType::F16 } else { DType::F32 };
    fold_batch_norm(
        param(vec![cout, cin, k, k], weight, dtype),
        &gamma,
        &random(seed + 2, cout, 0.2),
        &random(seed + 3, cout, 0.2),
        &var,
        1e-5,
        stride,
        pad,
    )
}

#[test]
fn conv2_with_fused_downsample_matches_cpu_downsample_then_conv2() {
    let Some(mut ctx) = context("conv2_with_fused_downsample_matches_cpu_downsample_then_conv2")
    else {
        return;
    };
    let mut seed = 5000;
    for planning in PLANNINGS {
        plan_as(&mut ctx, planning);
        for f16 in [false, true] {
            // (block input h, w, cin), block width cout
            let cases: [((usize, usize, usize), usize); 4] = [
                ((7, 9, 16), 48),     // odd input, N not a multiple of the tile
                ((2, 2, 16), 32),     // one output pixel
                ((60, 80, 64), 128),  // layer2.0 (paper)
                ((15, 20, 256), 512), // layer4.0 (paper)
            ];
            for ((bh, bw, cin), cout) in cases {
                let ds = random_conv_bn(seed, (cout, cin), (1, 2, 0), f16);
                let c2 = random_conv_bn(seed + 10, (cout, cout), (3, 1, 1), f16);
                let (h, w) = (bh.div_ceil(2), bw.div_ceil(2));
                let xb = random(seed + 20, bh * bw * cin, 1.0);
                let t = random(seed + 21, h * w * cout, 1.0);
                seed += 30;
                let dsg = GpuConv::upload(&mut ctx, "ds", &ds);
                let c2g = GpuConv::upload(&mut ctx, "conv2", &c2);
                assert!(downsample_fits(&c2g, (h, w), &dsg, (bh, bw)));
                let sb = block_scale_bias(&mut ctx, "sb", &c2, &ds);
                let xbb = ctx.upload_f32("block_x", &xb);
                let tb = ctx.upload_f32("t", &t);
                let ob = ctx.storage_f32("out", h * w * cout);
                let d = conv2d_downsampled(
                    &mut ctx,
                    "conv2+downsample",
                    &c2g,
                    h,
                    w,
                    &tb,
                    FusedDownsample {
                        conv: &dsg,
                        scale_bias: &sb,
                        x: &xbb,
                        h: bh,
                        w: bw,
                    },
                    true,
                    &ob,
                )
                .unwrap();
                let sk = d.constant("SK").unwrap_or(1.0);
                let got = ctx.run(&[d], &[(&ob, h * w * cout)]).unwrap().remove(0);
                let mut scratch = Vec::new();
                let mut short = vec![0.0; h * w * cout];
                let dsw = ops::conv2d::Conv2dWeights::from_conv_bn(&ds);
                ops::conv2d::conv2d(&xb, bh, bw, &dsw, None, false, &mut scratch, &mut short)
                    .unwrap();
                let c2w = ops::conv2d::Conv2dWeights::from_conv_bn(&c2);
                let mut want = vec![0.0; h * w * cout];
                ops::conv2d::conv2d(&t, h, w, &c2w, Some(&short), true, &mut scratch, &mut want)
                    .unwrap();
                check(
                    &format!(
                        "conv2+downsample {bh}x{bw}x{cin}->{h}x{w}x{cout} {} [SK {sk}]",
                        if f16 { "f16" } else { "f32" }
                    ),
                    &got,
                    &want,
                    TOL,
                );
            }
        }
    }
    // A downsample that is not 1x1, or whose channels break the vec4 path,
    // stays a launch of its own.
    let c2 = GpuConv::upload(
        &mut ctx,
        "c2",
        &random_conv_bn(1, (32, 32), (3, 1, 1), false),
    );
    let ds3 = GpuConv::upload(
        &mut ctx,
        "ds3",
        &random_conv_bn(2, (32, 16), (3, 2, 1), false),
    );
    let ds_odd = GpuConv::upload(
        &mut ctx,
        "ds5",
        &random_conv_bn(3, (32, 5), (1, 2, 0), false),
    );
    assert!(!downsample_fits(&c2, (4, 4), &ds3, (8, 8)));
    assert!(!downsample_fits(&c2, (4, 4), &ds_odd, (8, 8)));
    assert!(!downsample_fits(&c2, (3, 4), &ds_odd, (8, 8)));
}

/// The max pool folded into a convolution's reads (the discrete plan's
/// layer1.0): conv1 loading the pooled map of the stem's output, conv2
/// adding the pooled map as its residual, and both at once, against
/// `ops::maxpool` then `ops::conv2d`, under every planning. Odd sides put
/// the pool's padding on the last row and column, a 1×1 map is all
/// padding but one cell, and the pooled maps' rows (M) are not multiples
/// of the tile.
#[test]
fn maxpool_folded_into_conv_reads_matches_cpu_maxpool_then_conv() {
    let Some(mut ctx) = context("maxpool_folded_into_conv_reads_matches_cpu_maxpool_then_conv")
    else {
        return;
    };
    let mut seed = 5500;
    let mut scratch = Vec::new();
    for planning in PLANNINGS {
        plan_as(&mut ctx, planning);
        for f16 in [false, true] {
            // (h, w, c) before the pool, conv1's output channels
            let mut cases = vec![
                ((1, 1, 16), 16),   // one cell: the pooled map is 1x1
                ((15, 21, 16), 32), // odd sides: 8x11 = 88 pooled rows
                ((2, 3, 32), 48),   // even and odd, N not a multiple of the tile
                ((25, 36, 64), 64), // an odd stem output (a 50x71 frame)
            ];
            if planning == PLANNINGS[2] && !f16 {
                cases.push(((120, 160, 64), 64)); // the paper's stem output
            }
            for ((h, w, c), mid_c) in cases {
                let (ph, pw) = autograsp_engine::plan::POOL_WINDOW.out_hw(h, w).unwrap();
                let x = random(seed, h * w * c, 2.0);
                let c1 = random_conv_bn(seed + 1, (mid_c, c), (3, 1, 1), f16);
                let c2 = random_conv_bn(seed + 11, (c, mid_c), (3, 1, 1), f16);
                seed += 30;
                let mut pooled = vec![0.0; ph * pw * c];
                ops::maxpool::maxpool_3x3_s2(&x, h, w, c, &mut pooled).unwrap();
                let g1 = GpuConv::upload(&mut ctx, "conv1", &c1);
                let g2 = GpuConv::upload(&mut ctx, "conv2", &c2);
                let xb = ctx.upload_f32("stem_out", &x);
                let pm = PooledMap { map: &xb, h, w };
                assert!(pooled_reads_fit(&g1, (ph, pw), Some((h, w)), None));
                assert!(pooled_reads_fit(&g2, (ph, pw), None, Some((h, w))));
                let what = format!(
                    "{h}x{w}x{c} pooled {ph}x{pw}, {} plan target {} {}",
                    planning.0.name(),
                    planning.1,
                    if f16 { "f16" } else { "f32" }
                );
                // conv1 on the pooled map
                let tb = ctx.storage_f32("t", ph * pw * mid_c);
                let d = conv2d_pooled(
                    &mut ctx,
                    "maxpool+conv1",
                    &g1,
                    ph,
                    pw,
                    ConvRead::Pooled(pm),
                    None,
                    true,
                    &tb,
                )
                .unwrap();
                assert_eq!((d.entry, d.constant("POOL_A")), ("conv_vec4", Some(1.0)));
                let t = ctx.run(&[d], &[(&tb, ph * pw * mid_c)]).unwrap().remove(0);
                let w1 = ops::conv2d::Conv2dWeights::from_conv_bn(&c1);
                let mut want_t = vec![0.0; ph * pw * mid_c];
                ops::conv2d::conv2d(&pooled, ph, pw, &w1, None, true, &mut scratch, &mut want_t)
                    .unwrap();
                check(&format!("maxpool+conv1 {what}"), &t, &want_t, TOL);
                // conv2 on conv1's output with the pooled map as residual
                let ob = ctx.storage_f32("out", ph * pw * c);
                let d = conv2d_pooled(
                    &mut ctx,
                    "conv2+maxpool",
                    &g2,
                    ph,
                    pw,
                    ConvRead::Map(&tb),
                    Some(ConvRead::Pooled(pm)),
                    true,
                    &ob,
                )
                .unwrap();
                assert_eq!(d.constant("POOL_RES"), Some(1.0));
                let got = ctx.run(&[d], &[(&ob, ph * pw * c)]).unwrap().remove(0);
                let w2 = ops::conv2d::Conv2dWeights::from_conv_bn(&c2);
                let mut want = vec![0.0; ph * pw * c];
                ops::conv2d::conv2d(
                    &want_t,
                    ph,
                    pw,
                    &w2,
                    Some(&pooled),
                    true,
                    &mut scratch,
                    &mut want,
                )
                .unwrap();
                check(&format!("conv2+maxpool {what}"), &got, &want, TOL);
                // both reads pooled: a same-width conv on the pooled map
                // plus the pooled map, no ReLU (negative sums stay)
                if mid_c == c {
                    let d = conv2d_pooled(
                        &mut ctx,
                        "maxpool+conv+maxpool",
                        &g1,
                        ph,
                        pw,
                        ConvRead::Pooled(pm),
                        Some(ConvRead::Pooled(pm)),
                        false,
                        &ob,
                    )
                    .unwrap();
                    let got = ctx.run(&[d], &[(&ob, ph * pw * c)]).unwrap().remove(0);
                    let mut want = vec![0.0; ph * pw * c];
                    ops::conv2d::conv2d(
                        &pooled,
                        ph,
                        pw,
                        &w1,
                        Some(&pooled),
                        false,
                        &mut scratch,
                        &mut want,
                    )
                    .unwrap();
                    check(&format!("maxpool+conv+maxpool {what}"), &got, &want, TOL);
                }
            }
        }
    }
    // What the pooled reads cannot take is refused, not misread: channels
    // off the vec4 path, a pooled map of the wrong size, input and residual
    // pooled from maps of different sizes.
    let odd = GpuConv::upload(
        &mut ctx,
        "odd",
        &random_conv_bn(1, (16, 5), (3, 1, 1), false),
    );
    let even = GpuConv::upload(
        &mut ctx,
        "even",
        &random_conv_bn(2, (16, 16), (3, 1, 1), false),
    );
    assert!(!pooled_reads_fit(&odd, (4, 4), Some((8, 8)), None));
    assert!(!pooled_reads_fit(&even, (4, 5), Some((8, 8)), None));
    assert!(!pooled_reads_fit(&even, (4, 4), None, Some((9, 9))));
    assert!(!pooled_reads_fit(&even, (4, 4), Some((8, 8)), Some((7, 7))));
    assert!(pooled_reads_fit(&even, (4, 4), Some((8, 8)), Some((8, 8))));
    assert!(pooled_reads_fit(&even, (4, 4), Some((7, 8)), None));
    let xb = ctx.storage_f32("x", 8 * 8 * 16);
    let ob = ctx.storage_f32("o", 4 * 5 * 16);
    let pm = PooledMap {
        map: &xb,
        h: 8,
        w: 8,
    };
    let e = conv2d_pooled(
        &mut ctx,
        "bad",
        &even,
        4,
        5,
        ConvRead::Pooled(pm),
        None,
        true,
        &ob,
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            autograsp_engine::EngineError::Shape {
                expected: 5,
                actual: 4,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn split_k_gemm_and_conv_match_cpu() {
    let Some(mut ctx) = context("split_k_gemm_and_conv_match_cpu") else {
        return;
    };
    // Plan as for a discrete GPU: small grids split K, inside workgroups
    // (the portable plan at target 256), then across them (the discrete
    // plan).
    let mut seed = 1000;
    for (planning, f16) in [
        (PLANNINGS[1], false),
        (PLANNINGS[1], true),
        (PLANNINGS[2], false),
        (PLANNINGS[2], true),
    ] {
        plan_as(&mut ctx, planning);
        for &(shape, lda, off, bias, acc) in &[
            ((131, 48, 1024), 1024, 0, false, false), // x_proj at d = 512
            ((131, 512, 1024), 1024, 0, false, true), // out_proj, residual
            ((65, 33, 300), 300, 0, true, true),      // scalar, ragged splits
            ((20, 70, 517), 517, 3, true, false),     // odd K and offset
        ] {
            gemm_case(&mut ctx, seed, shape, lda, off, f16, bias, acc);
            seed += 10;
        }
        for &(dims, geom, res, relu) in &[
            ((4, 5, 512, 512), (3, 1, 1), true, true),   // layer4 conv2
            ((8, 10, 256, 512), (3, 2, 1), false, true), // layer4 conv1, stride 2
            ((8, 10, 256, 512), (1, 2, 0), false, false), // layer4 shortcut
            ((9, 7, 40, 10), (3, 1, 1), true, false),    // scalar path split
        ] {
            conv_case(&mut ctx, seed, dims, geom, res, relu, f16);
            seed += 10;
        }
    }
}

/// The discrete plan's split across workgroups leaves its counters at 0:
/// the same launches, run again on new inputs, give the new products (a
/// counter left behind would leave the output of the first run), and the
/// same inputs give the same bits (the partials are added in split order,
/// whichever workgroup arrives last).
#[test]
fn split_k_across_workgroups_resets_its_counters_and_is_deterministic() {
    let Some(mut ctx) =
        context("split_k_across_workgroups_resets_its_counters_and_is_deterministic")
    else {
        return;
    };
    plan_as(&mut ctx, PLANNINGS[2]);
    let (m, n, k) = (131, 64, 1024); // x_proj at d = 512
    let w = random(7100, n * k, 1.0 / (k as f32).sqrt());
    let wb = ctx.upload_weight("w", &w, false);
    let ab = ctx.storage_f32("a", m * k);
    let cb = ctx.storage_f32("c", m * n);
    let shape = GemmShape::dense(m, n, k);
    let d = linear(&mut ctx, "x_proj", shape, &ab, &wb, None, &cb, false).unwrap();
    let splits = d.constant("SPLITS").unwrap_or(1.0);
    assert!(splits > 1.0, "x_proj splits across workgroups");
    let wt = LinearWeights::from_rows(&w, n, k, None).weight_t;
    let mut first = Vec::new();
    for (round, seed) in [7101, 7102, 7101].into_iter().enumerate() {
        let a = random(seed, m * k, 1.0);
        let bytes: Vec<u8> = a.iter().flat_map(|v| v.to_le_bytes()).collect();
        ctx.write(&ab, 0, &bytes);
        let got = ctx
            .run(std::slice::from_ref(&d), &[(&cb, m * n)])
            .unwrap()
            .remove(0);
        let mut want = vec![0.0; m * n];
        ops::gemm::matmul_lda(m, n, k, &a, k, &wt, &mut want, true).unwrap();
        check(
            &format!("x_proj split x{splits}, run {round}"),
            &got,
            &want,
            TOL,
        );
        if round == 0 {
            first = got;
        } else if round == 2 {
            assert!(first == got, "the same inputs give the same bits");
        }
    }
}

/// Shapes one short of and one past the 8x4-per-invocation tiles (16, 48
/// or 64 rows, 32 or 64 columns, 32-deep K, 8 and 16 under split-K), in
/// each dimension, under both plannings.
#[test]
fn gemm_and_conv_straddle_the_tile_sizes() {
    let Some(mut ctx) = context("gemm_and_conv_straddle_the_tile_sizes") else {
        return;
    };
    let mut seed = 6000;
    for planning in PLANNINGS {
        plan_as(&mut ctx, planning);
        for &((m, n, k), f16) in &[
            ((2, 1, 1), false),       // one column, K of 1
            ((15, 31, 31), false),    // one short of 16 x 32 x 32
            ((17, 33, 33), true),     // one past
            ((47, 63, 36), false),    // 48-row tile one short, K past a quad
            ((49, 65, 64), true),     // one past, two whole K tiles
            ((63, 64, 260), false),   // split-K rounds, K past a round
            ((1025, 65, 33), false),  // 64-row tiles, one past
            ((80, 512, 512), false),  // image_proj tokens: 16-row tiles
            ((111, 2048, 512), true), // encoder in_proj: 16-row tiles
            ((131, 2048, 512), true), // decoder in_proj: 48-row tiles
        ] {
            gemm_case(&mut ctx, seed, (m, n, k), k, 0, f16, true, false);
            gemm_case(&mut ctx, seed + 5, (m, n, k), k + 1, 1, f16, false, true);
            seed += 10;
        }
        for &(dims, geom, res) in &[
            ((4, 4, 32, 31), (3, 1, 1), true), // 16 rows, one short of 32 columns
            ((7, 7, 32, 33), (3, 1, 1), false), // 49 rows, one past 48 / 32
            ((4, 8, 48, 65), (3, 2, 1), true), // Cin 48: vec4 at 16-deep K
            ((33, 32, 32, 64), (1, 1, 0), false), // 1056 rows: 64-row tiles
        ] {
            conv_case(&mut ctx, seed, dims, geom, res, true, false);
            seed += 10;
        }
    }
}

#[test]
fn maxpool_and_image_norm_match_cpu() {
    let Some(mut ctx) = context("maxpool_and_image_norm_match_cpu") else {
        return;
    };
    for (i, &(h, w, c)) in [(1, 1, 3), (15, 21, 7), (120, 160, 64)].iter().enumerate() {
        let x = random(200 + i as u64, h * w * c, 2.0);
        let (ho, wo) = (
            autograsp_engine::plan::POOL_WINDOW.out(h).unwrap(),
            autograsp_engine::plan::POOL_WINDOW.out(w).unwrap(),
        );
        let xb = ctx.upload_f32("x", &x);
        let ob = ctx.storage_f32("o", ho * wo * c);
        let d = maxpool3x3s2(&mut ctx, "pool", (h, w, c), &xb, &ob).unwrap();
        let got = ctx.run(&[d], &[(&ob, ho * wo * c)]).unwrap().remove(0);
        let mut want = vec![0.0; ho * wo * c];
        ops::maxpool::maxpool_3x3_s2(&x, h, w, c, &mut want).unwrap();
        check(&format!("maxpool {h}x{w}x{c}"), &got, &want, 0.0);
    }
    for &(h, w) in &[(1, 1), (17, 23), (240, 320)] {
        let frame: Vec<u8> = (0..h * w * 3)
            .map(|i| ((i * 7919 + 13) % 256) as u8)
            .collect();
        let fb = ctx.upload_u32("frame", &pack_bytes(&frame));
        let ob = ctx.storage_f32("o", h * w * 3);
        let d = image_norm(&mut ctx, "norm", h * w * 3, &fb, &ob).unwrap();
        let got = ctx.run(&[d], &[(&ob, h * w * 3)]).unwrap().remove(0);
        let mut want = vec![0.0; h * w * 3];
        ops::image_norm::normalize_imagenet(&frame, &mut want).unwrap();
        check(&format!("image_norm {h}x{w}"), &got, &want, 1e-6);
    }
}

#[test]
fn dispatches_beyond_65535_workgroups_fold_onto_2d() {
    let Some(mut ctx) = context("dispatches_beyond_65535_workgroups_fold_onto_2d") else {
        return;
    };
    // 2400×2400 RGB: 17.28 M values, 67 500 workgroups of 256.
    let len = 2400 * 2400 * 3;
    let frame: Vec<u8> = (0..len)
        .map(|i| ((i * 2_654_435_761usize) >> 11) as u8)
        .collect();
    let fb = ctx.upload_u32("frame", &pack_bytes(&frame));
    let ob = ctx.storage_f32("o", len);
    let d = image_norm(&mut ctx, "norm", len, &fb, &ob).unwrap();
    let [x, y, z] = d.grid();
    let max = ctx.limits().max_compute_workgroups_per_dimension;
    eprintln!(
        "  grid {x}×{y}×{z} for {} workgroups (limit {max})",
        len.div_ceil(256)
    );
    assert!(y > 1 && x <= max && y <= max && z == 1);
    let got = ctx.run(&[d], &[(&ob, len)]).unwrap().remove(0);
    let mut want = vec![0.0; len];
    ops::image_norm::normalize_imagenet(&frame, &mut want).unwrap();
    check("image_norm 2400x2400 (folded grid)", &got, &want, 1e-6);
}

fn ln_params(seed: u64, d: usize) -> LayerNormParams {
    LayerNormParams {
        weight: param(
            vec![d],
            random(seed, d, 0.3).iter().map(|v| v + 1.0).collect(),
            DType::F32,
        ),
        bias: param(vec![d], random(seed + 1, d, 0.3), DType::F32),
    }
}

#[test]
fn layer_norm_and_two_norm_match_cpu() {
    let Some(mut ctx) = context("layer_norm_and_two_norm_match_cpu") else {
        return;
    };
    for &(rows, d, split, offset) in &[
        (1, 1, 1, 0.0),
        (1, 7, 0, 0.0),
        (7, 37, 4, 3.0),
        (11, 32, 11, 0.0),
        (131, 512, 111, 50.0), // large mean: Welford keeps precision
        (131, 256, 111, 0.0),
    ] {
        let x: Vec<f32> = random(300 + d as u64, rows * d, 2.0)
            .iter()
            .map(|v| v + offset)
            .collect();
        let (p0, p1) = (ln_params(400, d), ln_params(500, d));
        let xb = ctx.upload_f32("x", &x);
        let pb = layer_norm::upload_params(&mut ctx, "ln", &p0, &p1);
        let ob = ctx.storage_f32("o", rows * d);
        let dsp = two_norm(&mut ctx, "ln", rows, d, split, 1e-5, &xb, &pb, &ob).unwrap();
        let got = ctx.run(&[dsp], &[(&ob, rows * d)]).unwrap().remove(0);
        let mut want = vec![0.0; rows * d];
        fn np(p: &LayerNormParams) -> NormParams<'_> {
            NormParams {
                gamma: &p.weight.data,
                beta: &p.bias.data,
            }
        }
        ops::layer_norm::two_norm(&x, rows, split, np(&p0), np(&p1), 1e-5, &mut want).unwrap();
        check(
            &format!("two_norm {rows}x{d} split {split} (mean {offset})"),
            &got,
            &want,
            TOL,
        );
    }
}

/// Rows of `phys` (width `w`) in the logical order of `map`; a flip map is
/// its own inverse, so this also maps logical rows back to physical.
fn reorder(map: IndexMap, rows: &[f32], w: usize) -> Vec<f32> {
    map.to_logical(rows, w)
}

#[test]
fn conv1d_matches_cpu_in_both_orders() {
    let Some(mut ctx) = context("conv1d_matches_cpu_in_both_orders") else {
        return;
    };
    for &(len, di, k, l_rev, rev) in &[
        (1, 3, 4, 1, false),
        (3, 5, 4, 3, true), // shorter than the kernel
        (11, 64, 4, 11, true),
        (16, 64, 4, 11, true), // conditional flip: prefix only
        (131, 1024, 4, 111, true),
        (131, 1024, 4, 111, false),
    ] {
        let map = IndexMap {
            l_rev,
            reversed: rev,
        };
        let xz = random(600 + len as u64, len * 2 * di, 1.5);
        let wgt = random(601, di * k, 0.5);
        let bias = random(602, di, 0.2);
        let wb: Vec<f32> = wgt.iter().chain(&bias).copied().collect();
        let xb = ctx.upload_f32("xz", &xz);
        let wbb = ctx.upload_f32("wb", &wb);
        let ub = ctx.storage_f32("u", len * di);
        let d = conv1d_silu(&mut ctx, "conv1d", len, di, k, 2 * di, map, &xb, &wbb, &ub).unwrap();
        let got = ctx.run(&[d], &[(&ub, len * di)]).unwrap().remove(0);
        let logical = reorder(map, &xz, 2 * di);
        let mut want = vec![0.0; len * di];
        ops::conv1d::causal_conv1d_silu(
            &logical,
            2 * di,
            len,
            &ops::conv1d::transpose_weight(&wgt, di),
            &bias,
            &mut want,
        )
        .unwrap();
        let want = reorder(map, &want, di);
        check(
            &format!("conv1d L{len} di{di} K{k} rev {rev} (prefix {l_rev})"),
            &got,
            &want,
            TOL,
        );
    }
}

/// `ops::gemm` of `a` (`m×k`, rows `lda` apart) by the `n×k` weight `w`.
fn cpu_matmul(a: &[f32], lda: usize, w: &[f32], (m, n, k): (usize, usize, usize)) -> Vec<f32> {
    let wt = LinearWeights::from_rows(w, n, k, None).weight_t;
    let mut c = vec![0.0; m * n];
    ops::gemm::matmul_lda(m, n, k, a, lda, &wt, &mut c, false).unwrap();
    c
}

#[test]
fn fused_norm_gemm_matches_cpu_two_norm_then_gemm() {
    let Some(mut ctx) = context("fused_norm_gemm_matches_cpu_two_norm_then_gemm") else {
        return;
    };
    let mut seed = 2000;
    for planning in PLANNINGS {
        // lavapipe planning, then discrete planning: split-K k-groups (as
        // before), split-K across workgroups (the discrete plan).
        plan_as(&mut ctx, planning);
        for f16 in [false, true] {
            for &(rows, d, n, split, offset) in &[
                (2, 4, 8, 1, 0.0),           // smallest tiled shape
                (3, 36, 72, 2, 0.0),         // ragged everything
                (65, 20, 40, 65, 3.0),       // plain LN, one past the tile
                (111, 512, 2048, 111, 0.0),  // encoder in_proj
                (131, 512, 2048, 111, 50.0), // decoder in_proj, large mean
            ] {
                let x: Vec<f32> = random(seed, rows * d, 2.0)
                    .iter()
                    .map(|v| v + offset)
                    .collect();
                let (p0, p1) = (ln_params(seed + 1, d), ln_params(seed + 2, d));
                let mut w = random(seed + 3, n * d, 1.0 / (d as f32).sqrt());
                if f16 {
                    w = to_f16_exact(&w);
                }
                seed += 10;
                let xb = ctx.upload_f32("x", &x);
                let pb = layer_norm::upload_params(&mut ctx, "ln", &p0, &p1);
                let wb = ctx.upload_weight("w", &w, f16);
                let cb = ctx.storage_f32("c", rows * n);
                let shape = GemmShape::dense(rows, n, d);
                let v = variant(&shape, &ctx.tile_plan());
                let dsp = linear_fused(
                    &mut ctx,
                    "norm+gemm",
                    shape,
                    &xb,
                    &wb,
                    None,
                    &cb,
                    false,
                    Prologue::Norm {
                        params: &pb,
                        split: split as u32,
                        eps: 1e-5,
                    },
                )
                .unwrap();
                let got = ctx.run(&[dsp], &[(&cb, rows * n)]).unwrap().remove(0);
                fn np(p: &LayerNormParams) -> NormParams<'_> {
                    NormParams {
                        gamma: &p.weight.data,
                        beta: &p.bias.data,
                    }
                }
                let mut normed = vec![0.0; rows * d];
                ops::layer_norm::two_norm(&x, rows, split, np(&p0), np(&p1), 1e-5, &mut normed)
                    .unwrap();
                let want = cpu_matmul(&normed, d, &w, (rows, n, d));
                check(
                    &format!(
                        "two_norm+gemm {rows}x{n}x{d} split {split} mean {offset} {} [{}x{} SK {}]",
                        if f16 { "f16" } else { "f32" },
                        v.tile_m,
                        v.tile_n,
                        v.k_groups
                    ),
                    &got,
                    &want,
                    TOL,
                );
            }
        }
    }
}

#[test]
fn fused_conv1d_gemm_matches_cpu_conv1d_then_gemm() {
    let Some(mut ctx) = context("fused_conv1d_gemm_matches_cpu_conv1d_then_gemm") else {
        return;
    };
    let mut seed = 3000;
    for planning in PLANNINGS {
        plan_as(&mut ctx, planning);
        for f16 in [false, true] {
            for &(len, di, n, k, l_rev, rev) in &[
                (2, 4, 6, 4, 2, true),          // shorter than the kernel
                (7, 12, 10, 3, 7, false),       // ragged N, 3 taps
                (16, 40, 48, 4, 11, true),      // conditional flip: prefix only
                (111, 1024, 64, 4, 111, true),  // encoder x_proj (paper)
                (131, 1024, 64, 4, 111, false), // decoder x_proj (paper)
            ] {
                let map = IndexMap {
                    l_rev,
                    reversed: rev,
                };
                let xz = random(seed, len * 2 * di, 1.5);
                let wgt = random(seed + 1, di * k, 0.5);
                let bias = random(seed + 2, di, 0.2);
                let mut w = random(seed + 3, n * di, 1.0 / (di as f32).sqrt());
                if f16 {
                    w = to_f16_exact(&w);
                }
                seed += 10;
                let xb = ctx.upload_f32("xz", &xz);
                let wbb = ctx.upload_f32("wb", &conv_weights_tap_major(&wgt, &bias));
                let wb = ctx.upload_weight("w", &w, f16);
                let ub = ctx.storage_f32("u", len * di);
                let cb = ctx.storage_f32("c", len * n);
                let shape = GemmShape {
                    lda: (2 * di) as u32,
                    ..GemmShape::dense(len, n, di)
                };
                let v = variant(&shape, &ctx.tile_plan());
                let dsp = linear_fused(
                    &mut ctx,
                    "conv1d+gemm",
                    shape,
                    &xb,
                    &wb,
                    None,
                    &cb,
                    false,
                    Prologue::Conv {
                        wb: &wbb,
                        taps: k as u32,
                        map,
                        u: &ub,
                    },
                )
                .unwrap();
                let mut got = ctx.run(&[dsp], &[(&cb, len * n), (&ub, len * di)]).unwrap();
                let got_u = got.pop().unwrap();
                let got_c = got.pop().unwrap();
                let logical = reorder(map, &xz, 2 * di);
                let mut u = vec![0.0; len * di];
                ops::conv1d::causal_conv1d_silu(
                    &logical,
                    2 * di,
                    len,
                    &ops::conv1d::transpose_weight(&wgt, di),
                    &bias,
                    &mut u,
                )
                .unwrap();
                let u = reorder(map, &u, di);
                let want = cpu_matmul(&u, di, &w, (len, n, di));
                let what = format!(
                    "L{len} di{di} N{n} K{k} rev {rev} (prefix {l_rev}) {} [{}x{} SK {}]",
                    if f16 { "f16" } else { "f32" },
                    v.tile_m,
                    v.tile_n,
                    v.k_groups
                );
                check(&format!("conv1d+gemm {what}"), &got_c, &want, TOL);
                check(&format!("conv1d+gemm u {what}"), &got_u, &u, TOL);
            }
        }
    }
}

#[test]
fn fused_prologue_needs_the_vec4_tiled_kernel() {
    let Some(mut ctx) = context("fused_prologue_needs_the_vec4_tiled_kernel") else {
        return;
    };
    let xb = ctx.upload_f32("x", &[0.0; 8]);
    let pb = ctx.upload_f32("ln", &[1.0; 4 * 7]);
    let wb = ctx.upload_weight("w", &[0.0; 7 * 3], false);
    let cb = ctx.storage_f32("c", 8);
    for shape in [GemmShape::dense(1, 3, 7), GemmShape::dense(2, 3, 7)] {
        let e = linear_fused(
            &mut ctx,
            "norm+gemm",
            shape,
            &xb,
            &wb,
            None,
            &cb,
            false,
            Prologue::Norm {
                params: &pb,
                split: 1,
                eps: 1e-5,
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("multiples of 4"), "{e}");
        assert!(
            matches!(e, autograsp_engine::EngineError::Shape { op: "gemm", .. }),
            "{e:?}"
        );
    }
}

#[test]
fn fused_selective_scan_matches_cpu_dt_proj_scan_and_gate() {
    let Some(mut ctx) = context("fused_selective_scan_matches_cpu_dt_proj_scan_and_gate") else {
        return;
    };
    let mut seed = 700;
    for f16 in [false, true] {
        for &(len, di, n, r, l_rev, rev) in &[
            (1, 5, 3, 1, 1, false),
            (17, 70, 8, 2, 17, true), // channels not a multiple of the workgroup
            (16, 64, 16, 16, 11, true),
            (40, 9, 100, 3, 40, true), // large state: shorter chunks to fit
            (131, 512, 16, 16, 111, true), // paper256 decoder
            (131, 1024, 16, 32, 111, false), // paper decoder at d = 512
        ] {
            scan_case(
                &mut ctx,
                seed,
                (len, di, n, r),
                IndexMap {
                    l_rev,
                    reversed: rev,
                },
                f16,
                None,
            );
            seed += 10;
        }
    }
}

/// Powers of two from 1 to `max`.
fn pow2_upto(max: u32) -> impl Iterator<Item = u32> {
    (0..=max.max(1).ilog2()).map(|e| 1u32 << e)
}

/// The plans to test for `shape`: the subgroup reduction at every
/// invocations-per-channel count the context's subgroups allow (the
/// kernel's butterfly width, up to the smallest subgroup size and 32, so
/// from a fraction of a subgroup to a whole one), and the workgroup tree at
/// 1, 16 and N rounded up (where they hold at most 32 entries each).
fn scan_plans(ctx: &GpuContext, shape: ScanShape) -> Vec<ScanPlan> {
    let p = (shape.n_state as u32).next_power_of_two();
    let mut plans = Vec::new();
    if let Some((min_sg, _)) = ctx.subgroup_sizes() {
        for lanes in pow2_upto(p.min(min_sg).min(32)) {
            if let Ok(plan) = ScanPlan::new(ctx, shape, Reduction::Subgroup, lanes) {
                plans.push(plan);
            }
        }
    }
    let mut tree = vec![1, p.min(16), p];
    tree.dedup();
    for lanes in tree {
        if let Ok(plan) = ScanPlan::new(ctx, shape, Reduction::Workgroup, lanes) {
            plans.push(plan);
        }
    }
    plans
}

#[test]
fn scan_reductions_match_cpu_at_every_subgroup_width_and_in_the_tree() {
    let test = "scan_reductions_match_cpu_at_every_subgroup_width_and_in_the_tree";
    let Some(mut ctx) = context(test) else {
        return;
    };
    let has_subgroups = ctx
        .adapter()
        .features
        .contains(autograsp_engine::gpu::wgpu::Features::SUBGROUP);
    let sizes = ctx.subgroup_sizes();
    assert_eq!(
        sizes.is_some(),
        has_subgroups,
        "subgroups requested where offered"
    );
    match sizes {
        Some((lo, hi)) if lo == hi => eprintln!(
            "  subgroup size {lo} only (the adapter reports one size; wgpu cannot pick another)"
        ),
        Some((lo, hi)) => eprintln!(
            "  subgroup sizes {lo}..={hi} (the driver picks; the plans keep channels within {lo} lanes)"
        ),
        None => eprintln!("  no subgroups on this adapter: the tree reduction only"),
    }
    let mut seed = 900;
    let mut subgroup_widths = std::collections::BTreeSet::new();
    // Tokens 1, 17, 131; d_state 1, 16, 17, 256; channels that are not a
    // multiple of any workgroup's channel count; both orders; both dtypes.
    for &(len, di, n, r, l_rev, rev, f16) in &[
        (1, 5, 1, 1, 1, false, false),
        (17, 70, 16, 2, 17, true, false),
        (131, 37, 17, 3, 111, true, true),
        (131, 70, 16, 32, 111, false, false),
        (17, 19, 256, 4, 11, true, false),
        (131, 3, 256, 2, 131, true, true),
    ] {
        let shape = ScanShape {
            len,
            d_inner: di,
            n_state: n,
            dt_rank: r,
        };
        let plans = scan_plans(&ctx, shape);
        assert!(
            plans.iter().any(|p| p.reduction == Reduction::Workgroup),
            "{shape:?}: no tree plan"
        );
        // At 8 lanes or more a channel of 256 holds at most 32 entries each.
        if sizes.is_some_and(|(lo, _)| lo >= 8) {
            assert!(
                plans.iter().any(|p| p.reduction == Reduction::Subgroup),
                "{shape:?}: no subgroup plan"
            );
        }
        for plan in plans {
            if plan.reduction == Reduction::Subgroup {
                subgroup_widths.insert(plan.lanes);
            }
            scan_case(
                &mut ctx,
                seed,
                (len, di, n, r),
                IndexMap {
                    l_rev,
                    reversed: rev,
                },
                f16,
                Some(plan),
            );
            seed += 10;
        }
    }
    if let Some((lo, _)) = sizes {
        // Every width from 1 to the smallest subgroup size (at most 32;
        // N = 17 rounds up to 32).
        let want: std::collections::BTreeSet<u32> = pow2_upto(lo.min(32)).collect();
        assert_eq!(subgroup_widths, want, "subgroup widths tested");
    }
}

/// The subgroup kernel's butterfly at the widths a 32-lane GPU gets (16
/// lanes at N = 16, as NVIDIA runs the paper model; 32 at N = 32), and 1
/// to 8, run where the device's subgroups are narrower: the same
/// reduction (`common/scan_lanes.wgsl`) with its shuffles through
/// workgroup memory (`selective_scan_emulated.wgsl`), against the CPU.
#[test]
fn scan_butterfly_at_16_and_32_lanes_matches_cpu_emulated() {
    let Some(mut ctx) = context("scan_butterfly_at_16_and_32_lanes_matches_cpu_emulated") else {
        return;
    };
    let mut seed = 1500;
    for &(len, di, n, r, l_rev, rev, f16, lanes) in &[
        (131, 1024, 16, 32, 111, true, false, 16), // paper decoder, NVIDIA's width
        (111, 70, 16, 32, 111, false, true, 16),   // channels not a multiple of 4
        (17, 70, 32, 4, 17, true, false, 32),      // 32 lanes, fewer tokens than lanes
        (40, 9, 20, 3, 40, true, false, 32),       // N not a power of two
        (33, 19, 20, 3, 20, false, true, 16),      // 2 entries per lane
        (5, 7, 16, 2, 5, true, false, 8),
        (1, 5, 3, 1, 1, false, false, 4),
    ] {
        let shape = ScanShape {
            len,
            d_inner: di,
            n_state: n,
            dt_rank: r,
        };
        let plan = ScanPlan::new(&ctx, shape, Reduction::EmulatedSubgroup, lanes).unwrap();
        assert_eq!(
            (plan.lanes, plan.reduction),
            (lanes, Reduction::EmulatedSubgroup)
        );
        scan_case(
            &mut ctx,
            seed,
            (len, di, n, r),
            IndexMap {
                l_rev,
                reversed: rev,
            },
            f16,
            Some(plan),
        );
        seed += 10;
    }
    // 64 lanes is past the butterfly's width.
    let wide = ScanShape {
        len: 4,
        d_inner: 4,
        n_state: 64,
        dt_rank: 2,
    };
    assert!(ScanPlan::new(&ctx, wide, Reduction::EmulatedSubgroup, 64).is_err());
}

#[test]
fn scan_falls_back_to_the_tree_when_subgroups_are_off() {
    let test = "scan_falls_back_to_the_tree_when_subgroups_are_off";
    let Some(mut ctx) = context(test) else {
        return;
    };
    let shape = ScanShape {
        len: 131,
        d_inner: 70,
        n_state: 16,
        dt_rank: 3,
    };
    let auto = ScanPlan::choose(&ctx, shape).unwrap();
    if ctx.subgroup_sizes().is_some() {
        assert_eq!(auto.reduction, Reduction::Subgroup, "{auto:?}");
    }
    ctx.set_subgroups(false);
    assert_eq!(ctx.subgroup_sizes(), None);
    let forced = ScanPlan::choose(&ctx, shape).unwrap();
    assert_eq!(forced.reduction, Reduction::Workgroup, "{forced:?}");
    let e = ScanPlan::new(&ctx, shape, Reduction::Subgroup, 1).unwrap_err();
    assert!(e.to_string().contains("subgroups"), "{e}");
    // The automatic plan of the model shapes, forced onto the tree.
    let mut seed = 1300;
    for &(len, di, n, r, l_rev, rev) in &[
        (17, 70, 8, 2, 17, true),
        (131, 512, 16, 16, 111, true),
        (131, 1024, 16, 32, 111, false),
    ] {
        scan_case(
            &mut ctx,
            seed,
            (len, di, n, r),
            IndexMap {
                l_rev,
                reversed: rev,
            },
            false,
            None,
        );
        seed += 10;
    }
    // And the GPU's tree of 16 lanes on the paper decoder's shape.
    let shape = ScanShape {
        len: 131,
        d_inner: 1024,
        n_state: 16,
        dt_rank: 32,
    };
    let plan = ScanPlan::new(&ctx, shape, Reduction::Workgroup, 16).unwrap();
    scan_case(
        &mut ctx,
        seed,
        (131, 1024, 16, 32),
        IndexMap {
            l_rev: 111,
            reversed: true,
        },
        true,
        Some(plan),
    );
    ctx.set_subgroups(true);
    assert_eq!(
        ctx.subgroup_sizes().is_some(),
        ctx.adapter()
            .features
            .contains(autograsp_engine::gpu::wgpu::Features::SUBGROUP)
    );
}

#[test]
fn scan_plans_reject_what_the_kernels_cannot_run() {
    let Some(ctx) = context("scan_plans_reject_what_the_kernels_cannot_run") else {
        return;
    };
    let shape = |n_state| ScanShape {
        len: 17,
        d_inner: 8,
        n_state,
        dt_rank: 2,
    };
    for n in [0, 257] {
        let e = ScanPlan::choose(&ctx, shape(n)).unwrap_err();
        assert!(e.to_string().contains("outside 1..=256"), "{e}");
    }
    // Not a power of two, above N's power of two, over 32 entries each.
    for (n, lanes, what) in [
        (16, 3, "power of two"),
        (16, 32, "power of two"),
        (256, 4, "at most 32"),
    ] {
        let e = ScanPlan::new(&ctx, shape(n), Reduction::Workgroup, lanes).unwrap_err();
        assert!(e.to_string().contains(what), "N {n} lanes {lanes}: {e}");
    }
    if let Some((min_sg, _)) = ctx.subgroup_sizes() {
        let e =
            ScanPlan::new(&ctx, shape(256), Reduction::Subgroup, 2 * min_sg.min(32)).unwrap_err();
        assert!(e.to_string().contains("smallest subgroup size"), "{e}");
    }
}

fn scan_case(
    ctx: &mut GpuContext,
    seed: u64,
    (len, di, n, r): (usize, usize, usize, usize),
    map: IndexMap,
    f16: bool,
    plan: Option<ScanPlan>,
) {
    let ld = r + 2 * n;
    let xz = random(seed, len * 2 * di, 2.0);
    let u = random(seed + 1, len * di, 1.0);
    let dbc = random(seed + 2, len * ld, 1.0);
    let mut dt_w = random(seed + 3, di * r, 1.0 / (r as f32).sqrt());
    if f16 {
        dt_w = to_f16_exact(&dt_w);
    }
    // Δ before softplus around softplus⁻¹(0.01..0.1); one channel above 20
    // (softplus's linear branch).
    let mut dt_b: Vec<f32> = random(seed + 4, di, 1.0).iter().map(|v| v - 3.0).collect();
    if di > 3 {
        dt_b[3] = 20.5;
    }
    let a_log: Vec<f32> = (0..di * n).map(|i| ((i % n) as f32 + 1.0).ln()).collect();
    let dskip = random(seed + 5, di, 1.0);
    let ad: Vec<f32> = a_log.iter().chain(&dskip).chain(&dt_b).copied().collect();
    let bufs = [
        ctx.upload_f32("xz", &xz),
        ctx.upload_f32("u", &u),
        ctx.upload_f32("dbc", &dbc),
        ctx.upload_f32("ad", &ad),
        ctx.storage_f32("y", len * di),
    ];
    let w = ctx.upload_weight("dt_w", &dt_w, f16);
    let shape = ScanShape {
        len,
        d_inner: di,
        n_state: n,
        dt_rank: r,
    };
    let buffers = ScanBuffers {
        xz: &bufs[0],
        u: &bufs[1],
        dt_w: &w,
        dbc: &bufs[2],
        a_log_d: &bufs[3],
        out: &bufs[4],
    };
    let dsp = match plan {
        None => selective_scan(ctx, "scan", shape, map, buffers),
        Some(plan) => selective_scan_planned(ctx, "scan", shape, map, buffers, plan),
    }
    .unwrap();
    let plan = plan.unwrap_or_else(|| ScanPlan::choose(ctx, shape).unwrap());
    let got = ctx.run(&[dsp], &[(&bufs[4], len * di)]).unwrap().remove(0);

    // CPU: dt_proj on the rank-R slice, softplus, scan, gate — in logical order.
    let (xz_l, u_l) = (reorder(map, &xz, 2 * di), reorder(map, &u, di));
    let dbc_l = reorder(map, &dbc, ld);
    let dtp = LinearWeights::from_rows(&dt_w, di, r, None);
    let mut dt: Vec<f32> = (0..len * di).map(|i| dt_b[i % di]).collect();
    ops::gemm::matmul_lda(len, di, r, &dbc_l, ld, &dtp.weight_t, &mut dt, true).unwrap();
    let delta: Vec<f32> = dt.iter().map(|&v| ops::activation::softplus(v)).collect();
    let a: Vec<f32> = a_log.iter().map(|v| -v.exp()).collect();
    let inputs = ops::selective_scan::ScanInputs {
        len,
        channels: di,
        n,
        u: &u_l,
        delta: &delta,
        a: &a,
        b: &dbc_l[r..],
        c: &dbc_l[r + n..],
        bc_stride: ld,
        d: &dskip,
    };
    let mut want = vec![0.0; len * di];
    ops::selective_scan::selective_scan(&inputs, &mut Vec::new(), &mut want).unwrap();
    ops::gate::gate_silu(&mut want, di, &xz_l[di..], 2 * di).unwrap();
    let want = reorder(map, &want, di);
    check(
        &format!(
            "dt_proj+scan+gate L{len} di{di} N{n} R{r} rev {} (prefix {}) {} {:?}x{} wg{} tch{}",
            map.reversed,
            map.l_rev,
            if f16 { "f16" } else { "f32" },
            plan.reduction,
            plan.lanes,
            plan.workgroup,
            plan.chunk
        ),
        &got,
        &want,
        TOL,
    );
    if di > 3 {
        // The large-Δ channel dominates the scale: check the others alone.
        let keep = |v: &[f32]| -> Vec<f32> {
            v.iter()
                .enumerate()
                .filter(|(i, _)| i % di != 3)
                .map(|(_, x)| *x)
                .collect()
        };
        check(
            "  ... channels with Δ < 20 only",
            &keep(&got),
            &keep(&want),
            TOL,
        );
    }
}

fn random_model(cfg: &ModelConfig, seed: u64, dtype: DType) -> ModelWeights {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    autograsp_loaders::init::write_random_checkpoint(&path, cfg, seed, dtype).unwrap();
    ModelWeights::load(&path).unwrap()
}

/// The CPU's token sequence for `w` on features `feats` and inputs
/// `z`, `h` (`ops::tokens`: normalise, gather in scan order, project, add
/// pos_embed).
fn cpu_tokens(w: &ModelWeights, feats: &[f32], z: &[f32], h: &[f32]) -> Vec<f32> {
    let cfg = &w.config;
    let (cells, feat) = (cfg.image_tokens(), w.image_proj.weight.shape[1]);
    let scan = ops::scan_order::central_aware_scan(cfg.feat_h(), cfg.feat_w());
    let lat = LinearWeights::from_params(&w.latent_proj);
    let pro = LinearWeights::from_params(&w.proprio_proj);
    let imw = LinearWeights::from_params(&w.image_proj);
    let mut hn = vec![0.0; h.len()];
    ops::tokens::normalize_proprio(h, &w.norm.proprio_mean, &w.norm.proprio_std, &mut hn).unwrap();
    let mut gathered = vec![0.0; cells * feat];
    ops::tokens::gather_scan(feats, cfg.feat_w(), feat, &scan, &mut gathered).unwrap();
    let mut want = vec![0.0; cfg.l1() * cfg.d_model];
    let tw = ops::tokens::TokenWeights {
        latent_proj: &lat,
        proprio_proj: &pro,
        image_proj: &imw,
        pos_embed: &w.pos_embed.data,
    };
    ops::tokens::assemble_tokens(&tw, z, &hn, cfg.history, &gathered, &mut want).unwrap();
    want
}

/// Token assembly both ways against the CPU: the image_proj GEMM then the
/// tokens launch (the portable plan), and image_proj with the tokens in its
/// epilogue as one launch (the discrete plan's `image_tokens`) under every
/// planning, writing only the L1 token rows of a longer residual stream;
/// then the head. Grids of 2×3, 1×1 (one cell: still the tiled kernel) and
/// 7×9 cells (not a multiple of any tile; split K in the discrete plan),
/// widths 20, 32, 48 and 64 (not multiples of the 64-column tile), token
/// rows 0..=p over one and several workgroups.
#[test]
fn tokens_and_head_match_cpu() {
    let Some(mut ctx) = context("tokens_and_head_match_cpu") else {
        return;
    };
    for (cfg, dtype) in [
        (ModelConfig::tiny(), DType::F32),
        (ModelConfig::tiny(), DType::F16),
        (
            ModelConfig {
                image_height: 40,
                image_width: 70, // a 2×3 grid
                latent_dim: 3,
                history: 1,
                chunk: 1,
                ..ModelConfig::tiny().with_d_model(20)
            },
            DType::F32,
        ),
        (
            ModelConfig {
                image_height: 32,
                image_width: 30, // a 1×1 grid
                history: 6,
                ..ModelConfig::tiny().with_d_model(64)
            },
            DType::F16,
        ),
        (
            ModelConfig {
                image_height: 224,
                image_width: 288, // a 7×9 grid
                latent_dim: 5,
                history: 5,
                ..ModelConfig::tiny().with_d_model(48)
            },
            DType::F32,
        ),
    ] {
        plan_as(&mut ctx, PLANNINGS[0]);
        let w = random_model(&cfg, 42, dtype);
        let (d, l1, cells) = (cfg.d_model, cfg.l1(), cfg.image_tokens());
        let feats = random(800, cells * 512, 1.0);
        let z = random(801, cfg.latent_dim, 1.0);
        let h: Vec<f32> = random(802, cfg.history * cfg.proprio_width(), 100.0)
            .iter()
            .map(|v| v + 50.0)
            .collect();
        let scan = ops::scan_order::central_aware_scan(cfg.feat_h(), cfg.feat_w());
        let want = cpu_tokens(&w, &feats, &z, &h);
        let what = format!(
            "tokens {}x{} cells L1 {l1} d {d} {dtype}",
            cfg.feat_h(),
            cfg.feat_w()
        );

        // GPU: image_proj GEMM over every cell, then assembly.
        let fb = ctx.upload_f32("features", &feats);
        let inputs: Vec<f32> = z.iter().chain(&h).copied().collect();
        let ib = ctx.upload_f32("inputs", &inputs);
        let ip = &w.image_proj;
        let ipw = ctx.upload_weight("ip", &ip.weight.data, ip.weight.dtype == DType::F16);
        let ipb = ctx.upload_f32("ipb", &ip.bias.as_ref().unwrap().data);
        let img = ctx.storage_f32("img", cells * d);
        let tp = GpuTokenParams::upload(&mut ctx, &w, &scan).unwrap();
        let out = ctx.storage_f32("tokens", l1 * d);
        let d1 = linear(
            &mut ctx,
            "image_proj",
            GemmShape::dense(cells, d, 512),
            &fb,
            &ipw,
            Some(&ipb),
            &img,
            false,
        )
        .unwrap();
        let d2 = tokens(&mut ctx, "tokens", &cfg, &tp, &ib, &img, &out).unwrap();
        let got = ctx.run(&[d1, d2], &[(&out, l1 * d)]).unwrap().remove(0);
        check(&format!("{what}, image_proj then tokens"), &got, &want, TOL);

        // GPU: one launch, the tokens in image_proj's epilogue, into the
        // first L1 rows of a stream of L1 + 3 rows whose last 3 stay.
        let rest = random(804, 3 * d, 1.0);
        let x0: Vec<f32> = vec![f32::NAN; l1 * d]
            .into_iter()
            .chain(rest.clone())
            .collect();
        let proj = ImageProj {
            weight: &ipw,
            bias: &ipb,
        };
        for planning in PLANNINGS {
            plan_as(&mut ctx, planning);
            let xb = ctx.upload_f32("x", &x0);
            let dt = image_tokens(
                &mut ctx,
                "image_proj+tokens",
                &cfg,
                &tp,
                proj,
                (&fb, 512),
                &ib,
                &xb,
            )
            .unwrap();
            assert_eq!(dt.constant("TOKENS"), Some(1.0));
            assert_ne!(dt.entry, "matvec");
            let splits = dt.constant("SPLITS").unwrap_or(1.0);
            let got = ctx.run(&[dt], &[(&xb, (l1 + 3) * d)]).unwrap().remove(0);
            let label = format!(
                "{what}, fused ({} plan target {}, split x{splits})",
                planning.0.name(),
                planning.1
            );
            check(&label, &got[..l1 * d], &want, TOL);
            assert!(got[l1 * d..] == rest[..], "{label}: rows past L1 written");
        }
        plan_as(&mut ctx, PLANNINGS[0]);

        // Head on rows L1.. of a random residual stream.
        let (k, j) = (cfg.chunk, cfg.joints);
        let x = random(803, (l1 + k) * d, 3.0);
        let xb = ctx.upload_f32("x", &x);
        let hp = head::upload_params(&mut ctx, &w);
        let hb = ctx.storage_f32("head", 2 * k * j);
        let dh = head::head(&mut ctx, "head", &cfg, l1, &xb, &hp, &hb).unwrap();
        let got = ctx.run(&[dh], &[(&hb, 2 * k * j)]).unwrap().remove(0);
        let hw = LinearWeights::from_params(&w.action_head);
        let mut normed = vec![0.0; k * d];
        let mut a_norm = vec![0.0; k * j];
        ops::head::action_head(
            &x[l1 * d..],
            k,
            NormParams {
                gamma: &w.head_norm.weight.data,
                beta: &w.head_norm.bias.data,
            },
            cfg.layer_norm_eps,
            &hw,
            &mut normed,
            &mut a_norm,
        )
        .unwrap();
        let mut a = vec![0.0; k * j];
        ops::head::unnormalize_actions(&a_norm, &w.norm.action_mean, &w.norm.action_std, &mut a)
            .unwrap();
        check(
            &format!("actions_norm k {k} d {d}"),
            &got[..k * j],
            &a_norm,
            TOL,
        );
        check(&format!("actions k {k} d {d}"), &got[k * j..], &a, TOL);
    }
}
