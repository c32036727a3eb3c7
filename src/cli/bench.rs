//! `autograsp bench`: step latency of the decoder.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use autograsp_engine::gpu::GpuDecoder;
use autograsp_engine::plan::{ModelPlan, StepCost};
use autograsp_engine::{Policy, PolicyInput, StepLaunches, StepTiming, load_policy};
use clap::{Args, ValueEnum};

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
    /// Measured steps, 1 to 1000000.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Warm-up steps (not measured), at most 10000.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Also list GPU time, GFLOP/s and GB/s per kernel from timestamp
    /// queries (needs --device gpu).
    #[arg(long)]
    per_kernel: bool,
    /// Print one JSON object (device, steps, median/min/max ms, per-stage
    /// medians, achieved GFLOP/s) on stdout instead of the text report;
    /// with --per-kernel it holds a `kernels` array too, with --compare
    /// the object is `{"compare": [one such object per executor]}`.
    #[arg(long)]
    json: bool,
    /// Benchmark these executors on the same model and inputs, one after
    /// the other, and print them side by side with the ratio of their
    /// medians (e.g. `cpu,gpu`). Needs a usable GPU adapter (exit 2
    /// without one).
    #[arg(
        long,
        value_enum,
        value_name = "cpu,gpu",
        value_delimiter = ',',
        conflicts_with_all = ["device", "per_kernel"]
    )]
    compare: Vec<CompareArg>,
    /// Print the per-dispatch cost model of the plan the GPU adapter gets
    /// (grid, workgroups per compute unit, FLOPs, bytes, modelled time and
    /// what bounds it) instead of timing anything; `--explain=h100` models
    /// the plan a discrete GPU gets on an H100's figures. Needs --device gpu.
    #[arg(
        long,
        value_enum,
        value_name = "PROFILE",
        num_args = 0..=1,
        require_equals = true,
        default_missing_value = "adapter",
        conflicts_with_all = ["per_kernel", "json", "compare"]
    )]
    explain: Option<super::explain::ExplainProfile>,
}

/// An executor of `--compare`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CompareArg {
    /// The CPU reference path.
    Cpu,
    /// The best GPU adapter (AUTOGRASP_ADAPTER=<substring> picks one).
    Gpu,
}

impl From<CompareArg> for DeviceArg {
    fn from(c: CompareArg) -> Self {
        match c {
            CompareArg::Cpu => DeviceArg::Cpu,
            CompareArg::Gpu => DeviceArg::Gpu,
        }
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

/// The most warm-up steps `bench` runs (a few suffice; an unbounded
/// count would run for ever).
const MAX_WARMUP: usize = 10_000;
/// The most measured steps (their timings are held in memory).
const MAX_STEPS: usize = 1_000_000;

/// Run `bench`.
pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.steps > 0, "--steps must be at least 1");
    anyhow::ensure!(
        a.warmup <= MAX_WARMUP,
        "--warmup {} is out of range: expected 0..={MAX_WARMUP}",
        a.warmup
    );
    anyhow::ensure!(
        a.steps <= MAX_STEPS,
        "--steps {} is out of range: expected 1..={MAX_STEPS}",
        a.steps
    );
    check_compare(&a.compare)?;
    let weights = model_weights(a.checkpoint.as_ref(), a.config, 0)?;
    anyhow::ensure!(
        !a.per_kernel || a.device == DeviceArg::Gpu,
        "--per-kernel needs --device gpu"
    );
    if !a.compare.is_empty() {
        return compare(&a, &weights);
    }
    if let Some(profile) = a.explain {
        anyhow::ensure!(a.device == DeviceArg::Gpu, "--explain needs --device gpu");
        return super::explain::run(&weights, profile);
    }
    let mut exec = Executor::open(&weights, a.device, a.per_kernel)?;
    let work = ModelPlan::new(&weights.config)?.cost();
    let inputs = Inputs::synthetic(&weights.config);
    drop(weights);
    let input = inputs.input();
    let m = measure(exec.policy(), &input, &a)?;
    let profiled = match &mut exec {
        Executor::Profiled(g) => Some(g.as_mut()),
        Executor::Policy(_) => None,
    };
    let profile_steps = a.steps.min(10);
    if a.json {
        let mut out = report_json(&m, &work);
        if let Some(g) = profiled {
            out["kernels"] = super::per_kernel::kernels_json(g, &input, profile_steps)?;
        }
        println!("{out}");
    } else {
        report(&m, &work);
        if let Some(g) = profiled {
            super::per_kernel::print_per_kernel(g, &input, profile_steps)?;
        }
    }
    Ok(())
}

/// `--compare`: every executor on the same model and inputs, one after the
/// other; all are built before the first is timed, so a missing GPU fails
/// at once.
fn compare(a: &BenchArgs, weights: &autograsp_loaders::ModelWeights) -> anyhow::Result<()> {
    let mut policies = Vec::with_capacity(a.compare.len());
    for &d in &a.compare {
        let p = load_policy(weights, &super::common::engine_options(d.into())?);
        policies.push(match d {
            CompareArg::Gpu => p.context("bench --compare needs a usable GPU adapter")?,
            CompareArg::Cpu => p?,
        });
    }
    let work = ModelPlan::new(&weights.config)?.cost();
    let inputs = Inputs::synthetic(&weights.config);
    let input = inputs.input();
    let measured = policies
        .iter_mut()
        .map(|p| measure(p.as_mut(), &input, a))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if a.json {
        let list: Vec<serde_json::Value> = measured.iter().map(|m| report_json(m, &work)).collect();
        println!("{}", serde_json::json!({ "compare": list }));
    } else {
        report_side_by_side(&measured, &work, a);
    }
    Ok(())
}

/// `--compare`, when given, names at least two different executors.
fn check_compare(list: &[CompareArg]) -> anyhow::Result<()> {
    let mut seen = list.to_vec();
    seen.sort_by_key(|d| *d as u8);
    seen.dedup();
    anyhow::ensure!(
        list.is_empty() || (list.len() >= 2 && seen.len() == list.len()),
        "--compare takes two different executors, e.g. --compare cpu,gpu"
    );
    Ok(())
}

/// The executor `bench` times: the GPU decoder itself for `--per-kernel`
/// (which profiles it afterwards), else whatever `load_policy` gives.
enum Executor {
    /// The GPU decoder, for `--per-kernel`.
    Profiled(Box<GpuDecoder>),
    /// A policy of `--device`.
    Policy(Box<dyn Policy>),
}

impl Executor {
    fn open(
        weights: &autograsp_loaders::ModelWeights,
        device: DeviceArg,
        per_kernel: bool,
    ) -> anyhow::Result<Self> {
        let options = super::common::engine_options(device)?;
        Ok(if per_kernel {
            Executor::Profiled(Box::new(GpuDecoder::with_context(
                autograsp_engine::gpu::GpuContext::with_options(&options.gpu_options())?,
                weights,
            )?))
        } else {
            Executor::Policy(load_policy(weights, &options)?)
        })
    }

    fn policy(&mut self) -> &mut dyn Policy {
        match self {
            Executor::Profiled(g) => g.as_mut(),
            Executor::Policy(p) => p.as_mut(),
        }
    }
}

/// The synthetic inputs every step gets.
struct Inputs {
    frame: Vec<u8>,
    proprio: Vec<f32>,
    latent: Vec<f32>,
}

impl Inputs {
    /// Mid-approach of the synthetic scene (an object near the camera
    /// centre), an open hand at rest, a zero latent.
    fn synthetic(cfg: &autograsp_loaders::ModelConfig) -> Self {
        Inputs {
            frame: SyntheticScene::new(cfg.image_width, cfg.image_height, DEFAULT_HZ)
                .render(1.5)
                .data,
            proprio: resting_proprio(cfg),
            latent: vec![0.0; cfg.latent_dim],
        }
    }

    fn input(&self) -> PolicyInput<'_> {
        PolicyInput {
            frame: &self.frame,
            proprio: &self.proprio,
            latent: &self.latent,
        }
    }
}

/// What the timed steps of one executor gave.
struct Measured {
    /// The executor's device.
    device: String,
    /// Wall time of each step, seconds.
    totals: Vec<f64>,
    /// The per-stage split of each step, where the executor reports one.
    parts: Vec<StepTiming>,
    /// The device work of the last step, where known.
    launches: Option<StepLaunches>,
}

/// Warms `policy` up and times `a.steps` steps. Every step's actions are
/// checked: a non-finite result is an error, not a timing.
fn measure(
    policy: &mut dyn Policy,
    input: &PolicyInput<'_>,
    a: &BenchArgs,
) -> anyhow::Result<Measured> {
    let cfg = policy.config().clone();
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
        policy.infer(input)?.ensure_finite()?;
    }
    let mut totals = Vec::with_capacity(a.steps);
    let mut parts: Vec<StepTiming> = Vec::with_capacity(a.steps);
    let mut last_report = Instant::now();
    for i in 0..a.steps {
        let t = Instant::now();
        let actions = policy.infer(input)?;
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
    Ok(Measured {
        device: policy.device(),
        totals,
        parts,
        launches: policy.last_launches(),
    })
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

/// The `--json` object of one executor (also each entry of `--compare
/// --json`). Its keys are the stable part of the format; later fields (for
/// example GPU dispatch counts) are added beside them.
fn report_json(m: &Measured, work: &StepCost) -> serde_json::Value {
    let s = stats(&mut m.totals.clone());
    let mut out = serde_json::json!({
        "device": m.device,
        "steps": m.totals.len(),
        "median_ms": s.median,
        "min_ms": s.min,
        "max_ms": s.max,
        "stages": serde_json::Value::Null,
        "gflops": {
            "step": gflops(work.total().flops, s.median),
        },
        "work_gflop": {
            "step": work.total().flops / 1e9,
            "backbone": work.backbone.flops / 1e9,
            "encoder": work.encoder.flops / 1e9,
            "decoder": work.decoder.flops / 1e9,
        },
    });
    if m.device.starts_with("cpu") {
        out["host"] = serde_json::json!({
            "cpu_model": autograsp_engine::ops::kernels::cpu_model(),
            "cores": std::thread::available_parallelism().map_or(0, |n| n.get()),
        });
        // The CPU decoder's device string ends with its kernel table's
        // names: `kernels: tile …, winograd …, scan …, elementwise …`.
        if let Some((_, names)) = m.device.split_once(" kernels: ") {
            let entries: serde_json::Map<String, serde_json::Value> = names
                .split(", ")
                .filter_map(|e| e.split_once(' '))
                .map(|(k, v)| (k.to_string(), v.into()))
                .collect();
            out["cpu_kernels"] = entries.into();
        }
    }
    if let Some(l) = m.launches {
        out["dispatches"] = l.dispatches.into();
        out["submissions"] = l.submissions.into();
    }
    if let Some((b, e, d)) = stage_medians(&m.parts) {
        out["stages"] = serde_json::json!({ "backbone": b, "encoder": e, "decoder": d });
        out["gflops"]["backbone"] = gflops(work.backbone.flops, b).into();
        out["gflops"]["encoder"] = gflops(work.encoder.flops, e).into();
        out["gflops"]["decoder"] = gflops(work.decoder.flops, d).into();
    }
    out
}

fn report(m: &Measured, work: &StepCost) {
    let s = stats(&mut m.totals.clone());
    println!("device:   {}", m.device);
    println!(
        "step:     median {:.2} ms   min {:.2} ms   max {:.2} ms   ({} steps)",
        s.median,
        s.min,
        s.max,
        m.totals.len()
    );
    if let Some(l) = m.launches {
        println!(
            "launches: {} dispatches in {} submission(s) a step",
            l.dispatches, l.submissions
        );
    }
    if let Some((b, e, d)) = stage_medians(&m.parts) {
        println!(
            "stages:   backbone {b:.2} ms   encoder {e:.2} ms   decoder {d:.2} ms   (medians)"
        );
        println!(
            "GFLOP/s:  step {:.1}   backbone {:.1}   encoder {:.1}   decoder {:.1}   ({:.2} GFLOP a step)",
            gflops(work.total().flops, s.median),
            gflops(work.backbone.flops, b),
            gflops(work.encoder.flops, e),
            gflops(work.decoder.flops, d),
            work.total().flops / 1e9
        );
    }
}

/// `--compare`'s table: one column per executor, then the ratio of each
/// median to the first's.
fn report_side_by_side(measured: &[Measured], work: &StepCost, a: &BenchArgs) {
    let width = measured
        .iter()
        .map(|m| m.device.chars().count())
        .max()
        .unwrap_or(0)
        .max(12)
        + 2;
    let row = |label: &str, cells: Vec<String>| {
        let cells: String = cells.iter().map(|c| format!("{c:>width$}")).collect();
        println!("{label:<20}{cells}");
    };
    let fmt2 = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    let all_stats: Vec<Stats> = measured
        .iter()
        .map(|m| stats(&mut m.totals.clone()))
        .collect();
    let stages: Vec<_> = measured.iter().map(|m| stage_medians(&m.parts)).collect();
    println!(
        "bench --compare: the same model and inputs, {} warm-up + {} steps each ({:.2} GFLOP a step)",
        a.warmup,
        a.steps,
        work.total().flops / 1e9
    );
    row("", measured.iter().map(|m| m.device.clone()).collect());
    row(
        "median ms",
        all_stats.iter().map(|s| fmt2(Some(s.median))).collect(),
    );
    row(
        "min ms",
        all_stats.iter().map(|s| fmt2(Some(s.min))).collect(),
    );
    row(
        "max ms",
        all_stats.iter().map(|s| fmt2(Some(s.max))).collect(),
    );
    let step_gflops = all_stats
        .iter()
        .map(|s| gflops(work.total().flops, s.median));
    row("GFLOP/s", step_gflops.map(|g| format!("{g:.1}")).collect());
    let dispatches = measured.iter().map(|m| m.launches.map(|l| l.dispatches));
    row(
        "dispatches",
        dispatches
            .map(|d| d.map_or("-".into(), |d| d.to_string()))
            .collect(),
    );
    for (i, name) in ["backbone ms", "encoder ms", "decoder ms"]
        .iter()
        .enumerate()
    {
        let pick = |s: &Option<(f64, f64, f64)>| s.map(|(b, e, d)| [b, e, d][i]);
        row(name, stages.iter().map(|s| fmt2(pick(s))).collect());
    }
    let base = all_stats[0].median;
    row(
        "median / first",
        all_stats
            .iter()
            .map(|s| format!("{:.3}", s.median / base))
            .collect(),
    );
    for (m, s) in measured.iter().zip(&all_stats).skip(1) {
        let (fast, slow, x) = if s.median <= base {
            (&m.device, &measured[0].device, base / s.median)
        } else {
            (&measured[0].device, &m.device, s.median / base)
        };
        println!("ratio:    {fast} is {x:.2}× faster than {slow} (median step)");
    }
}
