//! Arguments and helpers shared by several subcommands.

use std::path::PathBuf;

use anyhow::Context;
use autograsp_engine::gpu::context::{ADAPTER_ENV, FORCE_F32_ENV, GpuPlan, PLAN_ENV};
use autograsp_engine::ops::isa::Isa;
use autograsp_engine::{DeviceChoice, EngineOptions};
use autograsp_loaders::{DType, ModelConfig, ModelWeights};
use clap::ValueEnum;

/// `--device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceArg {
    /// The CPU reference path (all cores).
    Cpu,
    /// The best GPU adapter (AUTOGRASP_ADAPTER=<substring> picks one by name).
    Gpu,
    /// A hardware GPU when one is usable, otherwise the CPU (a software
    /// Vulkan adapter such as lavapipe only when AUTOGRASP_ADAPTER names it).
    Auto,
}

impl From<DeviceArg> for DeviceChoice {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::Cpu => DeviceChoice::Cpu,
            DeviceArg::Gpu => DeviceChoice::Gpu,
            DeviceArg::Auto => DeviceChoice::Auto,
        }
    }
}

/// The environment variable that picks the CPU path's instruction set
/// (`amx`, `avx512`, `avx2` or `portable`; unset: the fastest this CPU
/// has).
pub const CPU_ISA_ENV: &str = "AUTOGRASP_CPU_ISA";

/// The engine options for `--device`, with `AUTOGRASP_ADAPTER=<substring>`
/// (adapter by name), `AUTOGRASP_FORCE_F32=1` (F32 weights on the GPU),
/// `AUTOGRASP_GPU_PLAN=discrete|portable` (the GPU launch plan) and
/// `AUTOGRASP_CPU_ISA=<name>` (the CPU path's instruction set) from the
/// environment: the one place the CLI turns them into options. An
/// unknown instruction-set name is an error.
pub fn engine_options(device: DeviceArg) -> anyhow::Result<EngineOptions> {
    let cpu_isa = match std::env::var(CPU_ISA_ENV) {
        Ok(v) if !v.trim().is_empty() => Some(Isa::from_name(&v).ok_or_else(|| {
            anyhow::anyhow!(
                "{CPU_ISA_ENV}={v:?} is not an instruction set: expected amx, avx512, avx2 or portable"
            )
        })?),
        _ => None,
    };
    let plan = std::env::var(PLAN_ENV).unwrap_or_default();
    let gpu_plan = GpuPlan::from_name(&plan).ok_or_else(|| {
        anyhow::anyhow!(
            "{PLAN_ENV}={plan:?} is not a GPU plan: expected auto, portable or discrete"
        )
    })?;
    Ok(EngineOptions {
        device: device.into(),
        adapter: std::env::var(ADAPTER_ENV)
            .ok()
            .filter(|s| !s.trim().is_empty()),
        force_f32: std::env::var(FORCE_F32_ENV).is_ok_and(|v| v.trim() == "1"),
        gpu_plan,
        cpu_threads: 0,
        cpu_isa,
        ..EngineOptions::default()
    })
}

/// `--config`: a built-in model shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConfigArg {
    /// The paper's model: 240×320 frames, d = 512, 4 + 6 Mamba blocks, p = 30, k = 20.
    Paper,
    /// The `tiny` fixture's shape: 64×80 frames, d = 32, 2 + 2 blocks.
    Tiny,
}

impl ConfigArg {
    /// The configuration, with `d_model` overridden when given.
    pub fn config(self, d_model: Option<usize>) -> ModelConfig {
        let cfg = match self {
            ConfigArg::Paper => ModelConfig::paper(),
            ConfigArg::Tiny => ModelConfig::tiny(),
        };
        match d_model {
            Some(d) => cfg.with_d_model(d),
            None => cfg,
        }
    }
}

/// `--dtype` for written weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DTypeArg {
    /// 32-bit floats.
    F32,
    /// 16-bit IEEE halves (normalisation statistics stay F32).
    F16,
}

impl From<DTypeArg> for DType {
    fn from(d: DTypeArg) -> Self {
        match d {
            DTypeArg::F32 => DType::F32,
            DTypeArg::F16 => DType::F16,
        }
    }
}

/// Weights from `--checkpoint`, or a random-weight model of `--config`.
pub fn model_weights(
    checkpoint: Option<&PathBuf>,
    config: ConfigArg,
    seed: u64,
) -> anyhow::Result<ModelWeights> {
    match checkpoint {
        Some(path) => Ok(ModelWeights::load(path)?),
        None => {
            let cfg = config.config(None);
            tracing::info!(
                "building a random-weight {:?} model (d = {}, {}×{} frames)",
                config,
                cfg.d_model,
                cfg.image_width,
                cfg.image_height
            );
            autograsp_loaders::init::random_weights(&cfg, seed, DType::F32)
                .context("random-weight model")
        }
    }
}

/// `a b c` with two decimals, for printing action rows.
pub fn format_row(row: &[f32]) -> String {
    row.iter()
        .map(|v| format!("{v:8.2}"))
        .collect::<Vec<_>>()
        .join(" ")
}
