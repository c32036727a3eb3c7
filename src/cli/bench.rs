//! `autograsp bench`: step latency of the decoder.

use std::path::PathBuf;
use std::time::Instant;

use autograsp_engine::gpu::GpuDecoder;
use autograsp_engine::{Policy, PolicyInput, StepTiming, load_policy};
use clap::Args;

use super::common::{ConfigArg, DeviceArg, model_weights};
use super::demo::resting_proprio;
use autograsp_hand::control::DEFAULT_HZ;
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
    /// Print one JSON object (device, steps, median/min/max ms, per-stage
    /// medians, achieved GFLOP/s) on stdout instead of the text report.
    #[arg(long, conflicts_with = "per_kernel")]
    json: bool,
}

/// Floating-point work of one step per stage, in FLOP: two per
/// multiply-add of the convolutions, linear layers and causal conv1d, and
/// of the scan's state update and read-out (element-wise work such as
/// LayerNorm and activations is not counted).
#[derive(Debug, Clone, Copy)]
struct Work {
    backbone: f64,
    encoder: f64,
    decoder: f64,
}

impl Work {
    fn of(weights: &autograsp_loaders::ModelWeights) -> Self {
        let cfg = &weights.config;
        let conv = |c: &autograsp_loaders::ConvBn, h: usize, w: usize| {
            let size = |n: usize| (n + 2 * c.pad).saturating_sub(c.kernel) / c.stride.max(1) + 1;
            let (oh, ow) = (size(h), size(w));
            let macs = oh * ow * c.cout * c.kernel * c.kernel * c.cin;
            (macs as f64, oh, ow)
        };
        let bb = &weights.backbone;
        let (mut macs, sh, sw) = conv(&bb.conv1, cfg.image_height, cfg.image_width);
        let (mut h, mut w) = (sh.div_ceil(2), sw.div_ceil(2));
        for blk in &bb.blocks {
            let (m1, oh, ow) = conv(&blk.conv1, h, w);
            let (m2, _, _) = conv(&blk.conv2, oh, ow);
            let m3 = blk.downsample.as_ref().map_or(0.0, |d| conv(d, h, w).0);
            macs += m1 + m2 + m3;
            (h, w) = (oh, ow);
        }
        let (d, di, n, r) = (cfg.d_model, cfg.d_inner(), cfg.d_state, cfg.dt_rank);
        let mamba = |len: usize| {
            let per_token = d * 2 * di + di * (r + 2 * n) + r * di + di * d + di * cfg.d_conv;
            (len * (per_token + 2 * di * n)) as f64
        };
        let tokens = cfg.latent_dim * d
            + cfg.history * cfg.proprio_width() * d
            + cfg.image_tokens() * autograsp_loaders::layout::FEATURE_CHANNELS * d;
        let encoder = tokens as f64 + cfg.n_encoder_layers as f64 * mamba(cfg.l1());
        let decoder =
            cfg.n_decoder_layers as f64 * mamba(cfg.l2()) + (cfg.chunk * d * cfg.joints) as f64;
        Self {
            backbone: 2.0 * macs,
            encoder: 2.0 * encoder,
            decoder: 2.0 * decoder,
        }
    }

    fn total(&self) -> f64 {
        self.backbone + self.encoder + self.decoder
    }
}

/// GFLOP/s for `flop` of work done in `ms` milliseconds.
fn gflops(flop: f64, ms: f64) -> f64 {
    if ms > 0.0 { flop / ms / 1e6 } else { 0.0 }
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
    let work = Work::of(&weights);
    drop(weights);
    // Mid-approach of the synthetic scene: an object near the camera centre.
    let frame = SyntheticScene::new(cfg.image_width, cfg.image_height, DEFAULT_HZ)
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
    // `--per-kernel` runs the GPU decoder itself, so every step's actions
    // are checked here too: a non-finite result is an error, not a timing.
    for _ in 0..a.warmup {
        policy.infer(&input)?.ensure_finite()?;
    }
    let mut totals = Vec::with_capacity(a.steps);
    let mut parts: Vec<StepTiming> = Vec::with_capacity(a.steps);
    let mut last_report = Instant::now();
    for i in 0..a.steps {
        let t = Instant::now();
        let actions = policy.infer(&input)?;
        totals.push(t.elapsed().as_secs_f64());
        actions.ensure_finite()?;
        if let Some(p) = policy.last_timing() {
            parts.push(p);
        }
        if last_report.elapsed().as_secs_f64() > 2.0 {
            eprintln!("  {}/{} steps", i + 1, a.steps);
            last_report = Instant::now();
        }
    }
    if a.json {
        println!("{}", report_json(policy, &mut totals, &parts, &work));
    } else {
        report(policy, &mut totals, &parts, &work);
    }
    if let Some(g) = gpu.as_mut() {
        super::devices::print_per_kernel(g, &input, a.steps.min(10))?;
    }
    Ok(())
}

/// Median per-stage milliseconds `(backbone, encoder, decoder)`.
fn stage_medians(parts: &[StepTiming]) -> Option<(f64, f64, f64)> {
    if parts.is_empty() {
        return None;
    }
    let split = |f: fn(&StepTiming) -> f64| {
        let mut v: Vec<f64> = parts.iter().map(f).collect();
        stats(&mut v).median
    };
    Some((
        split(|p| p.backbone),
        split(|p| p.encoder),
        split(|p| p.decoder),
    ))
}

/// The `--json` object. Its keys are the stable part of the format; later
/// fields (for example GPU dispatch counts) are added beside them.
fn report_json(
    policy: &dyn Policy,
    totals: &mut [f64],
    parts: &[StepTiming],
    work: &Work,
) -> serde_json::Value {
    let s = stats(totals);
    let mut out = serde_json::json!({
        "device": policy.device(),
        "steps": totals.len(),
        "median_ms": s.median,
        "min_ms": s.min,
        "max_ms": s.max,
        "stages": serde_json::Value::Null,
        "gflops": {
            "step": gflops(work.total(), s.median),
        },
        "work_gflop": {
            "step": work.total() / 1e9,
            "backbone": work.backbone / 1e9,
            "encoder": work.encoder / 1e9,
            "decoder": work.decoder / 1e9,
        },
    });
    if let Some(l) = policy.last_launches() {
        out["dispatches"] = l.dispatches.into();
        out["submissions"] = l.submissions.into();
    }
    if let Some((b, e, d)) = stage_medians(parts) {
        out["stages"] = serde_json::json!({ "backbone": b, "encoder": e, "decoder": d });
        out["gflops"]["backbone"] = gflops(work.backbone, b).into();
        out["gflops"]["encoder"] = gflops(work.encoder, e).into();
        out["gflops"]["decoder"] = gflops(work.decoder, d).into();
    }
    out
}

fn report(policy: &dyn Policy, totals: &mut [f64], parts: &[StepTiming], work: &Work) {
    let s = stats(totals);
    println!("device:   {}", policy.device());
    println!(
        "step:     median {:.2} ms   min {:.2} ms   max {:.2} ms   ({} steps)",
        s.median,
        s.min,
        s.max,
        totals.len()
    );
    if let Some(l) = policy.last_launches() {
        println!(
            "launches: {} dispatches in {} submission(s) a step",
            l.dispatches, l.submissions
        );
    }
    if let Some((b, e, d)) = stage_medians(parts) {
        println!(
            "stages:   backbone {b:.2} ms   encoder {e:.2} ms   decoder {d:.2} ms   (medians)"
        );
        println!(
            "GFLOP/s:  step {:.1}   backbone {:.1}   encoder {:.1}   decoder {:.1}   ({:.2} GFLOP a step)",
            gflops(work.total(), s.median),
            gflops(work.backbone, b),
            gflops(work.encoder, e),
            gflops(work.decoder, d),
            work.total() / 1e9
        );
    }
}
