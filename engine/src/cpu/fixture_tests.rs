//! The CPU decoder on every kernel table this CPU runs against the
//! independent PyTorch fixtures (`../shared/fixtures/{tiny,paper256}`, or
//! `$AUTOGRASP_FIXTURES`), at every traced stage: inside the engine's
//! own tests, so a cross-built engine (aarch64 under qemu in CI) checks
//! its kernels against PyTorch without the CLI's dependencies.

use std::path::PathBuf;

use autograsp_loaders::{Checkpoint, ModelWeights};

use super::CpuDecoder;
use crate::ops::isa::Isa;
use crate::policy::{Policy, PolicyInput};
use crate::trace::Trace;

/// The fixtures' F32 target: `max|got - want| / max|want|`.
const FIXTURE: f32 = 1e-4;

fn fixtures_dir() -> PathBuf {
    std::env::var_os("AUTOGRASP_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures"))
}

fn check_case(name: &str) {
    let dir = fixtures_dir().join(name);
    assert!(
        dir.is_dir(),
        "fixture directory {} is missing",
        dir.display()
    );
    let case = Checkpoint::open(dir.join("case.safetensors")).expect("case.safetensors opens");
    let f = |k: &str| {
        case.read_f32(k)
            .expect("readable")
            .unwrap_or_else(|| panic!("case has `{k}`"))
            .0
    };
    let image = case.raw("image").expect("case has `image`").bytes.to_vec();
    let (proprio, latent) = (f("proprio"), f("latent"));
    let weights = ModelWeights::load(dir.join("checkpoint.safetensors")).expect("checkpoint loads");
    let input = PolicyInput {
        frame: &image,
        proprio: &proprio,
        latent: &latent,
    };
    for isa in Isa::available() {
        let mut decoder = CpuDecoder::with_isa(&weights, isa).expect("decoder");
        let trace = decoder.infer_traced(&input).expect("forward pass");
        for stage in Trace::NAMES {
            let raw = case
                .raw(stage)
                .unwrap_or_else(|| panic!("case has `{stage}`"));
            let want = f(stage);
            let got = trace.get(stage).unwrap_or_else(|| panic!("stage {stage}"));
            assert_eq!(got.shape, raw.shape.to_vec(), "{name}/{stage}: shape");
            assert_eq!(got.data.len(), want.len(), "{name}/{stage}: length");
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = got
                .data
                .iter()
                .zip(&want)
                .map(|(g, w)| {
                    assert!(g.is_finite(), "{isa:?} {name}/{stage}: non-finite {g}");
                    (g - w).abs()
                })
                .fold(0f32, f32::max);
            let err = if scale > 0.0 { worst / scale } else { worst };
            println!("{isa:?} {name}/{stage}: error {err:.3e}");
            assert!(err <= FIXTURE, "{isa:?} {name}/{stage}: error {err:.3e}");
        }
    }
}

#[test]
fn tiny_matches_pytorch_on_every_kernel_table() {
    check_case("tiny");
}

#[test]
fn paper256_matches_pytorch_on_every_kernel_table() {
    check_case("paper256");
}
