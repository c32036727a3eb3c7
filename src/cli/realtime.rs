//! The scheduling options shared by `run`, `demo` and `collect`: the
//! command tick's real-time priority, inference's nice level, locked
//! memory, and the CPU path's pool (size, spinning). See the README's
//! "Real time on a shared host".

use std::sync::Arc;

use autograsp_engine::EngineOptions;
use autograsp_hand::control::priority::lock_memory;
use autograsp_hand::control::{
    ControlConfig, DEFAULT_INFERENCE_NICE, DEFAULT_RT_PRIORITY, Watchdog,
};
use clap::Args;

/// Scheduling of the control loop's threads.
#[derive(Debug, Clone, Args)]
pub struct RealtimeArgs {
    /// SCHED_FIFO priority of the command tick, 1 to 98 (0: normal
    /// scheduling). The watchdog process runs one above it. Where the host
    /// refuses it (no CAP_SYS_NICE, `ulimit -r` too low) the run warns once
    /// and goes on at normal priority.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_RT_PRIORITY,
          allow_negative_numbers = true,
          value_parser = clap::value_parser!(i32).range(0..=98))]
    pub rt_priority: i32,
    /// Nice level of inference (its thread and the CPU path's workers),
    /// -20 to 19; negative is above normal priority (needs CAP_SYS_NICE or
    /// an RLIMIT_NICE allowance; a refusal is one warning). 0 leaves it.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_INFERENCE_NICE,
          allow_negative_numbers = true,
          value_parser = clap::value_parser!(i32).range(-20..=19))]
    pub inference_nice: i32,
    /// Lock the process's memory (mlockall), so that a page fault cannot
    /// stall a tick; a refusal (RLIMIT_MEMLOCK) is one warning.
    #[arg(long)]
    pub mlock: bool,
    /// Worker threads of the CPU path, 1 to 1024 (default: every core).
    #[arg(long, value_name = "N",
          value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub cpu_threads: Option<u32>,
    /// The CPU path's workers sleep between the step's parallel regions
    /// instead of spinning for the step's length: slower steps, cores left
    /// to other work sooner.
    #[arg(long)]
    pub cpu_yield: bool,
}

impl RealtimeArgs {
    /// The loop's settings with these options.
    pub fn apply(&self, config: ControlConfig) -> ControlConfig {
        ControlConfig {
            rt_priority: self.rt_priority,
            inference_nice: self.inference_nice,
            ..config
        }
    }

    /// The engine's options with these options.
    pub fn engine(&self, options: EngineOptions) -> EngineOptions {
        EngineOptions {
            cpu_threads: self.cpu_threads.map_or(0, |n| n as usize),
            cpu_yield: self.cpu_yield,
            cpu_nice: self.inference_nice,
            ..options
        }
    }

    /// Starts the dead-man watchdog and locks memory if asked: call it
    /// before the model is loaded.
    pub fn start(&self) -> anyhow::Result<Arc<Watchdog>> {
        let watchdog = crate::exit::start_watchdog(self.rt_priority)?;
        if self.mlock
            && let Err(e) = lock_memory()
        {
            tracing::warn!(
                "--mlock refused ({e}); memory is not locked (raise `ulimit -l` or LimitMEMLOCK=infinity in the systemd unit)"
            );
        }
        Ok(watchdog)
    }
}
