//! The kernel suite: every entry of every kernel table this CPU runs
//! ([`Isa::available`]: each registered plug that detects its features,
//! then the generic table), through the op that calls it, against the
//! reference op, on paper-sized and awkward shapes (not multiples of the
//! tile or the lanes, length 1). A new ISA's plug inherits all of it.
//! `tests/cpu_fast.rs` runs the same ops on the full paper shapes and the
//! whole decoder.

use super::{PLUGS, kernels};
use crate::ops::conv1d::{causal_conv1d_silu, transpose_weight};
use crate::ops::conv2d::{Conv2dWeights, conv2d};
use crate::ops::conv2d_fast::{PackedConv, conv2d_fast, linear_fast};
use crate::ops::image_norm::normalize_imagenet;
use crate::ops::image_norm_fast::normalize_imagenet_fast;
use crate::ops::isa::Isa;
use crate::ops::layer_norm::layer_norm;
use crate::ops::layer_norm_fast::layer_norm_fast;
use crate::ops::mamba_fast::conv1d_silu_for_tests;
use crate::ops::maxpool::maxpool_3x3_s2;
use crate::ops::maxpool_fast::maxpool_3x3_s2_fast;
use crate::ops::selective_scan::{ScanInputs, selective_scan_naive};
use crate::ops::selective_scan_fast::{Delta, ScanFast, pack_a, selective_scan_fast};
use crate::ops::winograd::{WinogradConv, conv2d_winograd};

/// Deterministic values in `[-scale, scale)`.
fn values(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// `got` within `tol` of the largest `want` value, elementwise (the
/// workspace's one comparison, [`autograsp_loaders::compare`]).
fn close(label: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{label}: length");
    let c = autograsp_loaders::compare(got, want);
    assert!(
        c.within(tol),
        "{label}: element {:?}: relative error {:e} above {tol:e} (scale {})",
        c.worst,
        c.relative,
        c.scale
    );
}

/// `#[test] fn $name()` running `$check` on the table of every ISA this
/// CPU has.
macro_rules! kernel_suite {
    ($($name:ident => $check:expr;)+) => {$(
        #[test]
        fn $name() {
            let isas = Isa::available();
            assert_eq!(isas.last(), Some(&Isa::Portable), "the generic table always runs");
            for isa in isas {
                assert_eq!(kernels(isa).isa, isa, "{isa:?} gets its own table");
                let check: fn(Isa) = $check;
                check(isa);
            }
        }
    )+};
}

fn conv_case(isa: Isa, (h, w, cin, cout, k, s): (usize, usize, usize, usize, usize, usize)) {
    let p = k / 2;
    let seed = (h * 31 + w * 7 + cin * 3 + cout + k * 11 + s) as u64;
    let x = values(seed, h * w * cin, 1.0);
    let wt = values(
        seed + 1,
        cout * cin * k * k,
        (2.0 / (cin * k * k) as f32).sqrt(),
    );
    let b = values(seed + 2, cout, 0.5);
    let reference = Conv2dWeights::from_oihw(&wt, cout, cin, k, s, p, b.clone());
    let packed = PackedConv::from_oihw(&wt, cout, cin, k, s, p, &b);
    let (oh, ow) = (reference.out_size(h), reference.out_size(w));
    let res = values(seed + 3, oh * ow * cout, 1.0);
    let mut scratch = Vec::new();
    for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
        let mut want = vec![0.0; oh * ow * cout];
        conv2d(
            &x,
            h,
            w,
            &reference,
            residual,
            relu,
            &mut scratch,
            &mut want,
        )
        .unwrap();
        let mut got = vec![f32::NAN; oh * ow * cout];
        conv2d_fast(
            isa,
            &x,
            h,
            w,
            &packed,
            residual,
            relu,
            &mut scratch,
            &mut got,
        )
        .unwrap();
        close(
            &format!("{isa:?} tile conv {h}x{w}x{cin}->{cout} k{k}s{s}"),
            &got,
            &want,
            1e-5,
        );
        if k == 3 && s == 1 {
            let wino = WinogradConv::from_oihw(&wt, cout, cin, 3, 1, 1, &b).unwrap();
            let mut got = vec![f32::NAN; oh * ow * cout];
            conv2d_winograd(isa, &x, h, w, &wino, residual, relu, &mut scratch, &mut got).unwrap();
            close(
                &format!("{isa:?} winograd {h}x{w}x{cin}->{cout}"),
                &got,
                &want,
                1e-5,
            );
        }
    }
}

fn linear_case(isa: Isa, rows: usize, inf: usize, outf: usize) {
    let seed = (rows * 13 + inf * 5 + outf) as u64;
    let x = values(seed, rows * inf, 1.0);
    let wt = values(seed + 1, outf * inf, (1.0 / inf as f32).sqrt());
    let b = values(seed + 2, outf, 0.5);
    let reference = Conv2dWeights::from_oihw(&wt, outf, inf, 1, 1, 0, b.clone());
    let packed = PackedConv::from_linear_rows(&wt, outf, inf, Some(&b));
    let mut want = vec![0.0; rows * outf];
    conv2d(
        &x,
        1,
        rows,
        &reference,
        None,
        false,
        &mut Vec::new(),
        &mut want,
    )
    .unwrap();
    let mut got = values(seed + 3, rows * outf, 1.0);
    let before = got.clone();
    linear_fast(isa, &x, rows, inf, &packed, &mut got, outf, true).unwrap();
    let want_acc: Vec<f32> = want.iter().zip(&before).map(|(w, b)| w + b).collect();
    close(
        &format!("{isa:?} tile linear {rows}x{inf}->{outf} (accumulate)"),
        &got,
        &want_acc,
        1e-5,
    );
}

fn scan_case(isa: Isa, len: usize, ch: usize, n: usize) {
    let seed = (len * 17 + ch * 3 + n) as u64;
    let u = values(seed, len * ch, 1.0);
    let delta: Vec<f32> = values(seed + 1, len * ch, 1.0)
        .iter()
        .map(|v| 0.01 + v.abs() * 0.2)
        .collect();
    let a: Vec<f32> = values(seed + 2, ch * n, 1.0)
        .iter()
        .map(|v| -(0.1 + 4.0 * v.abs()))
        .collect();
    let bc = values(seed + 3, len * 2 * n, 1.0);
    let d = values(seed + 4, ch, 1.0);
    let reference = ScanInputs {
        len,
        channels: ch,
        n,
        u: &u,
        delta: &delta,
        a: &a,
        b: &bc,
        c: &bc[n..],
        bc_stride: 2 * n,
        d: &d,
    };
    let want = selective_scan_naive(&reference);
    let a2 = pack_a(&a, ch, n);
    let fast = ScanFast {
        len,
        channels: ch,
        n,
        u: &u,
        delta: Delta::Given(&delta),
        a2: &a2,
        b: &bc,
        c: &bc[n..],
        bc_stride: 2 * n,
        d: &d,
        gate: None,
    };
    let mut got = vec![f32::NAN; len * ch];
    selective_scan_fast(isa, &fast, &mut got).unwrap();
    close(
        &format!("{isa:?} scan L{len} C{ch} N{n}"),
        &got,
        &want,
        2e-5,
    );
}

kernel_suite! {
    tile_and_winograd_match_reference_on_awkward_shapes => |isa| {
        for shape in [
            (1, 1, 1, 1, 1, 1),
            (1, 1, 3, 33, 3, 1),
            (5, 7, 3, 33, 3, 1),
            (7, 9, 19, 65, 3, 2),
            (3, 13, 35, 31, 1, 1),
            (9, 11, 3, 17, 7, 2),
            (6, 23, 16, 40, 3, 1),
        ] {
            conv_case(isa, shape);
        }
    };
    tile_and_winograd_match_reference_on_paper_shapes => |isa| {
        // Layer 1 and layer 3 at a quarter of the paper frame's area, the
        // stem's 7×7/2 and layer 4's 3×3 at full size.
        for shape in [
            (14, 16, 64, 64, 3, 1),
            (5, 8, 256, 256, 3, 1),
            (16, 20, 3, 64, 7, 2),
            (8, 10, 512, 512, 3, 1),
        ] {
            conv_case(isa, shape);
        }
    };
    tile_matches_reference_on_linear_shapes => |isa| {
        for (rows, inf, outf) in [(1, 1, 1), (1, 7, 33), (131, 256, 1024), (17, 512, 64), (133, 37, 130)] {
            linear_case(isa, rows, inf, outf);
        }
    };
    scan_matches_reference => |isa| {
        for (len, ch, n) in [(1, 1, 1), (131, 512, 16), (7, 33, 17), (40, 17, 5)] {
            scan_case(isa, len, ch, n);
        }
    };
    elementwise_match_reference => |isa| {
        for (rows, d) in [(1, 1), (131, 256), (3, 17)] {
            let x = values(d as u64, rows * d, 2.0);
            let (g, b) = (values(1, d, 1.0), values(2, d, 1.0));
            let mut want = vec![0.0; rows * d];
            layer_norm(&x, rows, &g, &b, 1e-5, &mut want).unwrap();
            let mut got = vec![f32::NAN; rows * d];
            layer_norm_fast(isa, &x, rows, &g, &b, 1e-5, &mut got).unwrap();
            close(&format!("{isa:?} layer_norm {rows}x{d}"), &got, &want, 1e-5);
        }
        for (h, w, c) in [(1, 1, 1), (3, 5, 17), (80, 128, 64)] {
            let x = values(c as u64, h * w * c, 1.0);
            let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
            let mut want = vec![0.0; oh * ow * c];
            maxpool_3x3_s2(&x, h, w, c, &mut want).unwrap();
            let mut got = vec![f32::NAN; oh * ow * c];
            maxpool_3x3_s2_fast(isa, &x, h, w, c, &mut got).unwrap();
            assert_eq!(got, want, "{isa:?} maxpool {h}x{w}x{c}");
        }
        for px in [1, 17, 160 * 256] {
            let frame: Vec<u8> = (0..3 * px).map(|i| (i * 37 % 256) as u8).collect();
            let mut want = vec![0.0; 3 * px];
            normalize_imagenet(&frame, &mut want).unwrap();
            let mut got = vec![f32::NAN; 3 * px];
            normalize_imagenet_fast(isa, &frame, &mut got).unwrap();
            close(&format!("{isa:?} image_norm {px}"), &got, &want, 1e-6);
        }
        for (len, ch, k) in [(1, 1, 1), (131, 512, 4), (9, 19, 3)] {
            let x = values(ch as u64, len * 2 * ch, 1.0);
            let wt = transpose_weight(&values(3, ch * k, 0.5), ch);
            let bias = values(4, ch, 0.5);
            let mut want = vec![0.0; len * ch];
            causal_conv1d_silu(&x, 2 * ch, len, &wt, &bias, &mut want).unwrap();
            let mut got = vec![f32::NAN; len * ch];
            conv1d_silu_for_tests(isa, &x, 2 * ch, len, &wt, &bias, &mut got);
            close(&format!("{isa:?} conv1d {len}x{ch} k{k}"), &got, &want, 1e-5);
        }
    };
}

#[test]
fn every_plug_names_its_isa_and_kernels() {
    for plug in PLUGS {
        if (plug.detect)() {
            let k = (plug.table)();
            assert_eq!(k.isa, plug.isa);
            assert!(!k.names.tile.is_empty() && k.tile_pixels >= 1);
            assert!(kernels(plug.isa).describe().contains(k.names.tile));
        }
    }
    assert_eq!(kernels(Isa::Portable).names, super::generic().names);
}

#[test]
fn an_isa_this_cpu_lacks_gets_the_generic_table() {
    for isa in [Isa::Amx, Isa::Avx512, Isa::Avx2Fma, Isa::Neon] {
        if !isa.is_available() {
            assert_eq!(kernels(isa).isa, Isa::Portable, "{isa:?}");
        }
    }
}

#[cfg(target_arch = "aarch64")]
#[test]
fn aarch64_runs_the_neon_table() {
    assert_eq!(Isa::detect(), Isa::Neon);
    assert!(kernels(Isa::Neon).describe().contains("neon"));
}
