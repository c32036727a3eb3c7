//! `autograsp bench --device gpu --explain[=h100]`: the plan this adapter
//! gets, launch by launch, through the per-dispatch cost model
//! (`autograsp_engine::gpu::cost_model`): grid, workgroups per compute
//! unit, FLOPs and bytes, modelled time, what bounds it and the ops fused
//! into it. Nothing is timed; on a real GPU `bench --per-kernel` sets the
//! measurement beside it.

use std::fmt::Write as _;

use autograsp_engine::gpu::context::GpuPlan;
use autograsp_engine::gpu::cost_model::{
    Bound, DeviceProfile, Scenario, StepEstimate, estimate_step,
};
use autograsp_engine::gpu::{GpuContext, GpuDecoder};
use autograsp_loaders::ModelWeights;
use clap::ValueEnum;

use super::common::{DeviceArg, engine_options};

/// An H100's workgroup memory (Vulkan's maxComputeSharedMemorySize).
const H100_WORKGROUP_BYTES: u32 = 48 * 1024;

/// Whose figures `--explain` models the plan with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExplainProfile {
    /// The adapter in use (rough figures; on lavapipe only the ranking
    /// means anything).
    Adapter,
    /// An H100 SXM (132 SMs, subgroups of 32, 48 KiB of workgroup
    /// memory), with the plan a discrete GPU gets (AUTOGRASP_GPU_PLAN
    /// still picks one): low, mid and high scenarios.
    H100,
}

/// Plan the decoder for `weights` on the GPU and print the model's view of
/// every launch.
pub fn run(weights: &ModelWeights, profile: ExplainProfile) -> anyhow::Result<()> {
    let options = engine_options(DeviceArg::Gpu)?;
    let mut ctx = GpuContext::with_options(&options.gpu_options())?;
    let mut note = String::new();
    if profile == ExplainProfile::H100 {
        // The plan a discrete GPU gets, tiles within an H100's 48 KiB
        // (or this device's limit where lower).
        let plan = match options.gpu_plan {
            GpuPlan::Auto => GpuPlan::Discrete,
            p => p,
        };
        ctx.set_plan(plan);
        if plan == GpuPlan::Portable {
            ctx.set_split_k_target(256);
        } else {
            let got = ctx.set_tile_memory(H100_WORKGROUP_BYTES);
            if got < H100_WORKGROUP_BYTES {
                note = format!(
                    "; tiles planned within this device's {} KiB of workgroup memory, not the H100's 48",
                    got / 1024
                );
            }
        }
    }
    let plan = ctx.plan();
    let adapter = ctx.adapter().clone();
    let decoder = GpuDecoder::with_context(ctx, weights)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get() as u32);
    let profiles: Vec<DeviceProfile> = match profile {
        ExplainProfile::Adapter => vec![DeviceProfile::of_adapter(&adapter, cores)],
        ExplainProfile::H100 => Scenario::ALL.into_iter().map(DeviceProfile::h100).collect(),
    };
    let steps: Vec<StepEstimate> = profiles
        .iter()
        .map(|p| estimate_step(p, decoder.dispatches()))
        .collect();
    // The table under the middle profile (the only one for an adapter).
    let shown = steps.len() / 2;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} plan for {} ({} launches, planned on {}{note}); model: {}",
        plan.name(),
        match profile {
            ExplainProfile::Adapter => "this adapter",
            ExplainProfile::H100 => "a discrete GPU",
        },
        decoder.dispatch_count(),
        adapter.describe(),
        profiles[shown].name
    );
    print_table(&mut out, &steps[shown], &profiles[shown]);
    let _ = writeln!(
        out,
        "step (kernels + {} dispatch gaps + host), modelled, not measured:",
        steps[shown].launches.len()
    );
    for (p, s) in profiles.iter().zip(&steps) {
        let _ = writeln!(
            out,
            "  {:<48} kernels {:7.0} us  gaps {:4.0} us  host {:4.0} us  total {:7.0} us",
            p.name,
            s.kernels_us,
            s.gaps_us,
            s.host_us,
            s.total_us()
        );
    }
    print!("{out}");
    Ok(())
}

/// One line: how many launches run fused ops, and which ops, how often.
fn fusion_summary(s: &StepEstimate) -> String {
    let mut ops: Vec<(&str, usize)> = Vec::new();
    for op in s.launches.iter().flat_map(|l| &l.fused) {
        match ops.iter_mut().find(|(o, _)| o == op) {
            Some((_, n)) => *n += 1,
            None => ops.push((op, 1)),
        }
    }
    let hosts = s.launches.iter().filter(|l| !l.fused.is_empty()).count();
    let list: Vec<String> = ops.iter().map(|(o, n)| format!("{o} x{n}")).collect();
    format!(
        "fused: {hosts} launches run ops of their neighbours ({})",
        if list.is_empty() {
            "none".to_string()
        } else {
            list.join(", ")
        }
    )
}

fn print_table(out: &mut String, s: &StepEstimate, p: &DeviceProfile) {
    let _ = writeln!(
        out,
        "{:>2} {:<34} {:<30} {:>10} {:>19} {:>5} {:>4} {:>8} {:>7} {:>7}  {:<19} fused",
        "#",
        "label",
        "kernel:entry",
        "grid",
        "tile/SK/BK",
        "WG/CU",
        "rnd",
        "MFLOP",
        "MB",
        "us",
        "bound"
    );
    for (i, l) in s.launches.iter().enumerate() {
        let bound = format!(
            "{}{}",
            l.bound.name(),
            if l.grid_below_cus { ", grid<CUs" } else { "" }
        );
        let fused = if l.fused.is_empty() {
            "-".to_string()
        } else {
            l.fused.join("+")
        };
        let _ = writeln!(
            out,
            "{:>2} {:<34} {:<30} {:>10} {:>19} {:>5} {:>4} {:>8.1} {:>7.2} {:>7.1}  {:<19} {}",
            i + 1,
            l.label,
            l.kernel,
            format!("{}x{}", l.workgroups, l.invocations),
            l.tile,
            l.per_cu,
            l.rounds.map_or("-".to_string(), |r| r.to_string()),
            l.flops / 1e6,
            l.bytes / 1e6,
            l.us,
            bound,
            fused
        );
    }
    let count = |b: Bound| s.launches.iter().filter(|l| l.bound == b).count();
    let below = s.launches.iter().filter(|l| l.grid_below_cus).count();
    let flops: f64 = s.launches.iter().map(|l| l.flops).sum();
    let _ = writeln!(
        out,
        "(grid = workgroups x invocations; tile = BMxBN/k-groups/K depth, xS = K split over S workgroups, pf = K tiles prefetched; WG/CU on the busiest of {} compute units; rnd = K rounds per workgroup, tokens for a scan; fused = ops run inside the launch that would otherwise take launches of their own)",
        p.compute_units
    );
    let _ = writeln!(out, "{}", fusion_summary(s));
    let _ = writeln!(
        out,
        "{} launches, {:.2} GFLOP; bound by latency {}, issue {}, DRAM {}, L2 {}, FP32 peak {}; grids below {} workgroups: {}",
        s.launches.len(),
        flops / 1e9,
        count(Bound::Latency),
        count(Bound::Issue),
        count(Bound::Dram),
        count(Bound::L2),
        count(Bound::Fp32),
        p.compute_units,
        below
    );
}
