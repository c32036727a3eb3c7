//! `bench --per-kernel`: GPU time per kernel and per launch from timestamp
//! queries, with each kernel's achieved GFLOP/s and GB/s (from the work and
//! minimum traffic the engine estimates for each launch), as a table or as
//! the `kernels` array of `bench --json`.

use autograsp_engine::PolicyInput;
use autograsp_engine::gpu::GpuDecoder;
use autograsp_engine::gpu::Profile;

/// The upper median of `v` (the element at `len / 2` once sorted).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One kernel's figures over the profiled steps.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelRow {
    /// Kernel file stem.
    pub kernel: &'static str,
    /// Launches a step.
    pub launches: usize,
    /// Median GPU time a step over all its launches, ns.
    pub nanos: f64,
    /// Floating-point operations a step over all its launches.
    pub flops: f64,
    /// Minimum memory traffic a step over all its launches, bytes.
    pub bytes: f64,
}

/// `x` per nanosecond (= G`x`/s), 0 for no time.
fn per_ns(x: f64, ns: f64) -> f64 {
    if ns > 0.0 { x / ns } else { 0.0 }
}

impl KernelRow {
    /// Achieved GFLOP/s.
    pub fn gflops(&self) -> f64 {
        per_ns(self.flops, self.nanos)
    }

    /// Achieved GB/s of the minimum traffic.
    pub fn gbps(&self) -> f64 {
        per_ns(self.bytes, self.nanos)
    }

    /// One entry of `bench --per-kernel --json`'s `kernels` array.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.kernel,
            "launches": self.launches,
            "gpu_ms": self.nanos / 1e6,
            "flops": self.flops,
            "bytes": self.bytes,
            "gflops": self.gflops(),
            "gbps": self.gbps(),
        })
    }
}

/// Timestamp profiles of several steps of one decoder.
#[derive(Debug, Clone)]
pub struct PerKernel {
    /// One profile per step (at least one).
    profiles: Vec<Profile>,
}

impl PerKernel {
    /// Profiles `steps` steps (at least one); None when the adapter has no
    /// timestamp queries.
    pub fn measure(
        gpu: &mut GpuDecoder,
        input: &PolicyInput<'_>,
        steps: usize,
    ) -> anyhow::Result<Option<Self>> {
        if !gpu.can_profile() {
            return Ok(None);
        }
        let profiles = (0..steps.max(1))
            .map(|_| gpu.profile(input))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Some(PerKernel { profiles }))
    }

    /// Steps profiled.
    pub fn steps(&self) -> usize {
        self.profiles.len()
    }

    /// Median GPU time of a whole step, ns.
    pub fn total_nanos(&self) -> f64 {
        median(self.profiles.iter().map(|p| p.total_nanos()).collect())
    }

    /// Every kernel, most expensive (in the first step) first.
    pub fn kernels(&self) -> Vec<KernelRow> {
        self.profiles[0]
            .by_kernel()
            .iter()
            .map(|k| KernelRow {
                kernel: k.kernel,
                launches: k.launches,
                flops: k.flops,
                bytes: k.bytes,
                nanos: median(
                    self.profiles
                        .iter()
                        .map(|p| {
                            p.by_kernel()
                                .iter()
                                .find(|s| s.kernel == k.kernel)
                                .map_or(0.0, |s| s.nanos)
                        })
                        .collect(),
                ),
            })
            .collect()
    }

    /// Median GPU time per stage `[backbone, encoder, decoder]`, ns: the
    /// same split as the CPU bench (backbone; tokens + encoder; decoder +
    /// head).
    pub fn stages(&self) -> [f64; 3] {
        let stage_of = |label: &str| match label.split('.').next().unwrap_or("") {
            "backbone" | "image_norm" => 0,
            "decoder" | "head" | "head_norm" | "action_head" => 2,
            _ => 1,
        };
        std::array::from_fn(|st| {
            median(
                self.profiles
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
    }

    /// Every launch with its median time, ns, slowest first.
    pub fn slowest_launches(&self) -> Vec<(String, f64)> {
        let first = &self.profiles[0];
        let mut v: Vec<(String, f64)> = (0..first.kernels.len())
            .map(|i| {
                (
                    first.kernels[i].label.clone(),
                    median(self.profiles.iter().map(|p| p.kernels[i].nanos).collect()),
                )
            })
            .collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1));
        v
    }

    /// The table: per kernel, the total (`dispatches` launches a step), the
    /// stage split and the 8 slowest launches.
    pub fn print(&self, dispatches: usize) {
        let total = self.total_nanos();
        println!(
            "per-kernel GPU time (timestamp queries, median of {} steps; software adapters report meaningless times):",
            self.steps()
        );
        let kernels = self.kernels();
        // The name column fits the longest kernel name.
        let w = kernels
            .iter()
            .map(|k| k.kernel.len())
            .max()
            .unwrap_or(0)
            .max(16);
        for k in &kernels {
            println!(
                "  {:<w$} {:>4} launches {:>10.1} us  {:>5.1} %  {:>8.2} GFLOP/s {:>8.2} GB/s",
                k.kernel,
                k.launches,
                k.nanos / 1e3,
                100.0 * k.nanos / total.max(1.0),
                k.gflops(),
                k.gbps()
            );
        }
        println!(
            "  {:<w$} {:>4} launches {:>10.1} us",
            "total",
            dispatches,
            total / 1e3
        );
        let stages = self.stages();
        println!(
            "stages:   backbone {:.2} ms   encoder {:.2} ms   decoder {:.2} ms   (GPU time, medians)",
            stages[0] / 1e6,
            stages[1] / 1e6,
            stages[2] / 1e6
        );
        println!("slowest launches:");
        let slowest = self.slowest_launches();
        let slowest = &slowest[..slowest.len().min(8)];
        let w = slowest
            .iter()
            .map(|(l, _)| l.len())
            .max()
            .unwrap_or(0)
            .max(32);
        for (label, ns) in slowest {
            println!("  {label:<w$} {:>10.1} us", ns / 1e3);
        }
    }
}

/// Why there is no per-kernel time on `gpu`'s adapter.
fn unavailable(gpu: &GpuDecoder) -> String {
    format!(
        "per-kernel: unavailable ({} has no TIMESTAMP_QUERY)",
        gpu.context().adapter().describe()
    )
}

/// `bench --per-kernel`: profile `steps` steps with timestamps around
/// every launch and print the median GPU time per kernel and per launch.
pub fn print_per_kernel(
    gpu: &mut GpuDecoder,
    input: &PolicyInput<'_>,
    steps: usize,
) -> anyhow::Result<()> {
    match PerKernel::measure(gpu, input, steps)? {
        Some(p) => p.print(gpu.dispatch_count()),
        None => println!("{}", unavailable(gpu)),
    }
    Ok(())
}

/// `bench --per-kernel --json`: the `kernels` array of `steps` profiled
/// steps, most expensive first; null (and a warning) where the adapter
/// has no timestamp queries.
pub fn kernels_json(
    gpu: &mut GpuDecoder,
    input: &PolicyInput<'_>,
    steps: usize,
) -> anyhow::Result<serde_json::Value> {
    Ok(match PerKernel::measure(gpu, input, steps)? {
        Some(p) => p.kernels().iter().map(KernelRow::json).collect(),
        None => {
            tracing::warn!("{}", unavailable(gpu));
            serde_json::Value::Null
        }
    })
}
