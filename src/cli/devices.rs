//! `autograsp devices`: the GPU adapters wgpu sees, with the features and
//! limits the engine cares about; and the per-kernel GPU time table that
//! `bench --per-kernel` prints.

use autograsp_engine::PolicyInput;
use autograsp_engine::gpu::context::{ADAPTER_ENV, FORCE_F32_ENV};
use autograsp_engine::gpu::{GpuDecoder, list_adapters, wgpu};
use clap::Args;

/// List the GPU adapters (name, backend, type, driver), whether each can run
/// the engine, the features it uses (SHADER_F16, TIMESTAMP_QUERY, SUBGROUP)
/// and the limits its kernels must respect. `--device gpu` takes the first
/// adapter marked `*`; `AUTOGRASP_ADAPTER=<substring>` picks one by name.
#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Print a JSON array instead of a table.
    #[arg(long)]
    json: bool,
}

/// Run `devices`.
pub fn run(a: DevicesArgs) -> anyhow::Result<()> {
    let adapters = list_adapters();
    let best = adapters
        .iter()
        .enumerate()
        .filter(|(_, s)| s.compute)
        .min_by_key(|(_, s)| s.rank())
        .map(|(i, _)| i);
    let feature_names = |f: wgpu::Features| -> Vec<&'static str> {
        [
            (wgpu::Features::SHADER_F16, "SHADER_F16"),
            (wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY"),
            (wgpu::Features::SUBGROUP, "SUBGROUP"),
        ]
        .into_iter()
        .filter(|(flag, _)| f.contains(*flag))
        .map(|(_, n)| n)
        .collect()
    };
    if a.json {
        let list: Vec<serde_json::Value> = adapters
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let l = &s.limits;
                serde_json::json!({
                    "name": s.name,
                    "backend": format!("{:?}", s.backend),
                    "type": format!("{:?}", s.device_type),
                    "driver": s.driver,
                    "compute": s.compute,
                    "default": Some(i) == best,
                    "features": feature_names(s.features),
                    "limits": {
                        "max_storage_buffers_per_shader_stage": l.max_storage_buffers_per_shader_stage,
                        "max_storage_buffer_binding_size": l.max_storage_buffer_binding_size,
                        "max_buffer_size": l.max_buffer_size,
                        "max_compute_workgroups_per_dimension": l.max_compute_workgroups_per_dimension,
                        "max_compute_invocations_per_workgroup": l.max_compute_invocations_per_workgroup,
                        "max_compute_workgroup_storage_size": l.max_compute_workgroup_storage_size,
                    },
                })
            })
            .collect();
        println!("{}", serde_json::Value::Array(list));
        return Ok(());
    }
    if adapters.is_empty() {
        println!(
            "no GPU adapters found (on Linux without a GPU, install mesa-vulkan-drivers for lavapipe)"
        );
        return Ok(());
    }
    for (i, s) in adapters.iter().enumerate() {
        let l = &s.limits;
        let mark = if Some(i) == best { "*" } else { " " };
        println!("{mark} [{i}] {}", s.describe());
        println!(
            "      driver     {}",
            if s.driver.is_empty() { "-" } else { &s.driver }
        );
        println!(
            "      compute    {}",
            if s.compute {
                "yes"
            } else {
                "no (cannot run the engine)"
            }
        );
        let feats = feature_names(s.features);
        println!(
            "      features   {}",
            if feats.is_empty() {
                "-".to_string()
            } else {
                feats.join(", ")
            }
        );
        println!(
            "      limits     {} storage buffers/stage, {} MiB per binding, {} MiB per buffer",
            l.max_storage_buffers_per_shader_stage,
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20
        );
        println!(
            "                 {} workgroups/dim, {} invocations/workgroup, {} KiB workgroup memory",
            l.max_compute_workgroups_per_dimension,
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroup_storage_size >> 10
        );
    }
    println!(
        "* = used by --device gpu; {ADAPTER_ENV}=<substring> selects by name, {FORCE_F32_ENV}=1 keeps weights F32"
    );
    Ok(())
}

/// `bench --per-kernel`: profile `steps` steps with a timestamp pair around
/// every launch and print the median GPU time per kernel and per launch.
pub fn print_per_kernel(
    gpu: &mut GpuDecoder,
    input: &PolicyInput<'_>,
    steps: usize,
) -> anyhow::Result<()> {
    if !gpu.can_profile() {
        println!(
            "per-kernel: unavailable ({} has no TIMESTAMP_QUERY)",
            gpu.context().adapter().describe()
        );
        return Ok(());
    }
    let profiles = (0..steps.max(1))
        .map(|_| gpu.profile(input))
        .collect::<Result<Vec<_>, _>>()?;
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let total = median(profiles.iter().map(|p| p.total_nanos()).collect());
    println!(
        "per-kernel GPU time (timestamp queries, median of {} steps; software adapters report meaningless times):",
        profiles.len()
    );
    let kinds = profiles[0].by_kernel();
    for k in &kinds {
        let ns = median(
            profiles
                .iter()
                .map(|p| {
                    p.by_kernel()
                        .iter()
                        .find(|s| s.kernel == k.kernel)
                        .map_or(0.0, |s| s.nanos)
                })
                .collect(),
        );
        println!(
            "  {:<16} {:>4} launches {:>10.1} us  {:>5.1} %",
            k.kernel,
            k.launches,
            ns / 1e3,
            100.0 * ns / total.max(1.0)
        );
    }
    println!(
        "  {:<16} {:>4} launches {:>10.1} us",
        "total",
        gpu.dispatch_count(),
        total / 1e3
    );
    // The same split as the CPU bench: backbone; tokens + encoder; decoder + head.
    let stage_of = |label: &str| match label.split('.').next().unwrap_or("") {
        "backbone" | "image_norm" => 0,
        "decoder" | "head" | "head_norm" | "action_head" => 2,
        _ => 1,
    };
    let stages: Vec<f64> = (0..3)
        .map(|st| {
            median(
                profiles
                    .iter()
                    .map(|p| {
                        p.kernels
                            .iter()
                            .filter(|k| stage_of(&k.label) == st)
                            .map(|k| k.nanos)
                            .sum()
                    })
                    .collect(),
            )
        })
        .collect();
    println!(
        "stages:   backbone {:.2} ms   encoder {:.2} ms   decoder {:.2} ms   (GPU time, medians)",
        stages[0] / 1e6,
        stages[1] / 1e6,
        stages[2] / 1e6
    );
    let mut slowest: Vec<(String, f64)> = (0..profiles[0].kernels.len())
        .map(|i| {
            (
                profiles[0].kernels[i].label.clone(),
                median(profiles.iter().map(|p| p.kernels[i].nanos).collect()),
            )
        })
        .collect();
    slowest.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("slowest launches:");
    for (label, ns) in slowest.iter().take(8) {
        println!("  {label:<32} {:>10.1} us", ns / 1e3);
    }
    Ok(())
}
