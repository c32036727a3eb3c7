//! Shared helpers of the GPU tests: opening a context (skip loudly, or fail
//! under `AUTOGRASP_REQUIRE_GPU=1`), random data, and error reporting.

#![allow(dead_code)]

use autograsp_engine::gpu::GpuContext;
use autograsp_engine::gpu::context::GpuOptions;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// `AUTOGRASP_REQUIRE_GPU=1` turns a missing adapter into a failure.
pub fn gpu_required() -> bool {
    std::env::var("AUTOGRASP_REQUIRE_GPU").is_ok_and(|v| v.trim() == "1")
}

/// Open a context with `opts`, or print why the test is skipped (and panic
/// when a GPU is required).
pub fn context_with(test: &str, opts: &GpuOptions) -> Option<GpuContext> {
    match GpuContext::with_options(opts) {
        Ok(ctx) => {
            eprintln!("{test}: on {}", ctx.adapter().describe());
            Some(ctx)
        }
        Err(e) => {
            if gpu_required() {
                panic!("{test}: AUTOGRASP_REQUIRE_GPU=1 but no GPU context: {e}");
            }
            eprintln!(
                "SKIPPED {test}: no GPU adapter ({e}); set AUTOGRASP_REQUIRE_GPU=1 to fail instead"
            );
            None
        }
    }
}

/// A context that keeps F16 weights as F16 where the adapter can.
pub fn context(test: &str) -> Option<GpuContext> {
    context_with(
        test,
        &GpuOptions {
            adapter: std::env::var("AUTOGRASP_ADAPTER").ok(),
            allow_f16: true,
        },
    )
}

/// Deterministic uniform values in `[-scale, scale]`.
pub fn random(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-scale..=scale)).collect()
}

/// Round every value to the nearest F16 (so F16 storage is exact).
pub fn to_f16_exact(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

/// `max |got - want| / max |want|` (absolute when `want` is all zeros;
/// infinite for a non-finite value), by the workspace's one comparison
/// ([`autograsp_loaders::compare`]).
pub fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    autograsp_loaders::compare(got, want).relative
}

/// Print and check the relative error of one comparison.
pub fn check(what: &str, got: &[f32], want: &[f32], tol: f32) -> f32 {
    let c = autograsp_loaders::compare(got, want);
    let (e, scale) = (c.relative, c.scale);
    eprintln!("  {what:<58} max|err|/max|want| = {e:.2e}  (max|want| {scale:.3e})");
    assert!(e <= tol, "{what}: relative error {e:.3e} above {tol:.1e}");
    e
}
