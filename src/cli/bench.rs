//! `autograsp bench`: step latency of the decoder.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::gpu::GpuDecoder;
use autograsp_engine::{Policy, PolicyInput, StepTiming, load_policy};
use clap::Args;

use super::common::{ConfigArg, DeviceArg, model_weights};
use super::demo::resting_proprio;
use autograsp_hand::scene::SyntheticScene;

/// Measure the decoder's step latency (median/min/max after warm-up) and the
/// per-stage split (backbone, encoder, decoder) on synthetic inputs.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Where to run.
    #[arg(long, value_enum, default_value = "cpu")]
    device: DeviceArg,
    /// Benchmark a random-weight model of this shape (ignored with --checkpoint).
    #[arg(
        long,
        value_enum,
        default_value = "paper",
        conflicts_with = "checkpoint"
    )]
    config: ConfigArg,
    /// Benchmark this checkpoint instead.
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Measured steps.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Warm-up steps (not measured).
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Also list GPU time per kernel from timestamp queries (needs --device gpu).
    #[arg(long)]
    per_kernel: bool,
}

/// Sorted-sample statistics in milliseconds.
struct Stats {
    median: f64,
    min: f64,
    max: f64,
}

fn stats(samples: &mut [f64]) -> Stats {
    samples.sort_by(f64::total_cmp);
    let n = samples.len();
    let median = if n % 2 == 1 {
        samples[n / 2]
    } else {
        (samples[n / 2 - 1] + samples[n / 2]) / 2.0
    };
    Stats {
        median: median * 1e3,
        min: samples[0] * 1e3,
        max: samples[n - 1] * 1e3,
    }
}

/// Run `bench`.
pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.steps > 0, "--steps must be at least 1");
    let weights = model_weights(a.checkpoint.as_ref(), a.config, 0)?;
    let cfg = weights.config.clone();
    anyhow::ensure!(
        !a.per_kernel || a.device == DeviceArg::Gpu,
        "--per-kernel needs --device gpu"
    );
    let mut gpu = if a.per_kernel {
        Some(GpuDecoder::with_context(
            autograsp_engine::gpu::GpuContext::with_options(
                &super::common::engine_options(a.device).gpu_options(),
            )?,
            &weights,
        )?)
    } else {
        None
    };
    let mut boxed = match gpu {
        Some(_) => None,
        None => Some(load_policy(
            &weights,
            &super::common::engine_options(a.device),
        )?),
    };
    let policy: &mut dyn Policy = match (gpu.as_mut(), boxed.as_mut()) {
        (Some(g), _) => g,
        (None, Some(b)) => b.as_mut(),
        (None, None) => unreachable!("one of the two is built above"),
    };
    drop(weights);
    // Mid-approach of the synthetic scene: an object near the camera centre.
    let frame = SyntheticScene::new(cfg.image_width, cfg.image_height, 30.0)
        .render(1.5)
        .data;
    let proprio = resting_proprio(&cfg);
    let latent = vec![0.0; cfg.latent_dim];
    let input = PolicyInput {
        frame: &frame,
        proprio: &proprio,
        latent: &latent,
    };
    eprintln!(
        "bench: {} | d = {}, {}×{} frames, L1 = {}, L2 = {} | {} warm-up + {} steps",
        policy.device(),
        cfg.d_model,
        cfg.image_width,
        cfg.image_height,
        cfg.l1(),
        cfg.l2(),
        a.warmup,
        a.steps
    );
    for _ in 0..a.warmup {
        policy.infer(&input)?;
    }
    let mut totals = Vec::with_capacity(a.steps);
    let mut parts: Vec<StepTiming> = Vec::with_capacity(a.steps);
    let mut last_report = Instant::now();
    for i in 0..a.steps {
        let t = Instant::now();
        policy.infer(&input)?;
        totals.push(t.elapsed().as_secs_f64());
        if let Some(p) = policy.last_timing() {
            parts.push(p);
        }
        if last_report.elapsed().as_secs_f64() > 2.0 {
            eprintln!("  {}/{} steps", i + 1, a.steps);
            last_report = Instant::now();
        }
    }
    report(policy, &mut totals, &parts);
    if let Some(g) = gpu.as_mut() {
        super::devices::print_per_kernel(g, &input, a.steps.min(10))?;
    }
    Ok(())
}

fn report(policy: &dyn Policy, totals: &mut [f64], parts: &[StepTiming]) {
    let s = stats(totals);
    println!("device:   {}", policy.device());
    println!(
        "step:     median {:.2} ms   min {:.2} ms   max {:.2} ms   ({} steps)",
        s.median,
        s.min,
        s.max,
        totals.len()
    );
    if !parts.is_empty() {
        let split = |f: fn(&StepTiming) -> f64| {
            let mut v: Vec<f64> = parts.iter().map(f).collect();
            stats(&mut v).median
        };
        let (b, e, d) = (
            split(|p| p.backbone),
            split(|p| p.encoder),
            split(|p| p.decoder),
        );
        println!(
            "stages:   backbone {b:.2} ms   encoder {e:.2} ms   decoder {d:.2} ms   (medians)"
        );
    }
}
