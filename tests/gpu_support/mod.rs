//! Shared helpers of the GPU tests: opening a context (skip loudly, or fail
//! under `AUTOGRASP_REQUIRE_GPU=1`), random data, and error reporting.

#![allow(dead_code)]

use autograsp_engine::gpu::GpuContext;
use autograsp_engine::gpu::context::{DISCRETE_TARGET, GpuOptions, GpuPlan, PLAN_ENV};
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

/// The launch plan `AUTOGRASP_GPU_PLAN` forces (`discrete`, `portable`),
/// or the adapter's own; an unknown name fails the test.
pub fn gpu_plan() -> GpuPlan {
    let name = std::env::var(PLAN_ENV).unwrap_or_default();
    GpuPlan::from_name(&name)
        .unwrap_or_else(|| panic!("{PLAN_ENV}={name:?}: expected auto, portable or discrete"))
}

/// The options of a context on `AUTOGRASP_ADAPTER` with the plan of
/// `AUTOGRASP_GPU_PLAN`.
pub fn options(allow_f16: bool) -> GpuOptions {
    GpuOptions {
        adapter: std::env::var("AUTOGRASP_ADAPTER").ok(),
        allow_f16,
        plan: gpu_plan(),
    }
}

/// A context that keeps F16 weights as F16 where the adapter can.
pub fn context(test: &str) -> Option<GpuContext> {
    context_with(test, &options(true))
}

/// The plannings the kernel tests run under, with the split-K target:
/// the portable plan as lavapipe gets it (no split-K) and as a discrete GPU
/// got it before (k-groups inside workgroups), and the discrete plan
/// (tiles sized from the device's workgroup memory, K split across
/// workgroups).
pub const PLANNINGS: [(GpuPlan, u32); 3] = [
    (GpuPlan::Portable, 1),
    (GpuPlan::Portable, 256),
    (GpuPlan::Discrete, DISCRETE_TARGET),
];

/// Plan the launches made from now on as `planning` says.
pub fn plan_as(ctx: &mut GpuContext, (plan, target): (GpuPlan, u32)) {
    ctx.set_plan(plan);
    ctx.set_split_k_target(target);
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
