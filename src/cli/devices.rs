//! `autograsp devices`: the GPU adapters wgpu sees, with the features and
//! limits the engine cares about.

use autograsp_engine::gpu::context::{ADAPTER_ENV, FORCE_F32_ENV};
use autograsp_engine::gpu::{AdapterSummary, list_adapters, wgpu};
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

/// The features the engine uses that `f` holds, by name.
fn feature_names(f: wgpu::Features) -> Vec<&'static str> {
    [
        (wgpu::Features::SHADER_F16, "SHADER_F16"),
        (wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY"),
        (wgpu::Features::SUBGROUP, "SUBGROUP"),
    ]
    .into_iter()
    .filter(|(flag, _)| f.contains(*flag))
    .map(|(_, n)| n)
    .collect()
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
    if a.json {
        let list: Vec<serde_json::Value> = adapters
            .iter()
            .enumerate()
            .map(|(i, s)| adapter_json(s, Some(i) == best))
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
        print_adapter(i, s, Some(i) == best);
    }
    println!(
        "* = used by --device gpu; {ADAPTER_ENV}=<substring> selects by name, {FORCE_F32_ENV}=1 keeps weights F32"
    );
    Ok(())
}

/// One adapter of `devices --json`; `default` marks the one `--device
/// gpu` takes.
fn adapter_json(s: &AdapterSummary, default: bool) -> serde_json::Value {
    let l = &s.limits;
    serde_json::json!({
        "name": s.name,
        "backend": format!("{:?}", s.backend),
        "type": format!("{:?}", s.device_type),
        "driver": s.driver,
        "compute": s.compute,
        "default": default,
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
}

/// Adapter `i` of the table; `best` marks the one `--device gpu` takes.
fn print_adapter(i: usize, s: &AdapterSummary, best: bool) {
    let l = &s.limits;
    let mark = if best { "*" } else { " " };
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
