//! `bench --per-kernel`: GPU time per kernel and per launch from timestamp
//! queries, as a table.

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
        for k in self.kernels() {
            println!(
                "  {:<16} {:>4} launches {:>10.1} us  {:>5.1} %",
                k.kernel,
                k.launches,
                k.nanos / 1e3,
                100.0 * k.nanos / total.max(1.0)
            );
        }
        println!(
            "  {:<16} {:>4} launches {:>10.1} us",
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
        for (label, ns) in self.slowest_launches().iter().take(8) {
            println!("  {label:<32} {:>10.1} us", ns / 1e3);
        }
    }
}

/// `bench --per-kernel`: profile `steps` steps with a timestamp pair around
/// every launch and print the median GPU time per kernel and per launch.
pub fn print_per_kernel(
    gpu: &mut GpuDecoder,
    input: &PolicyInput<'_>,
    steps: usize,
) -> anyhow::Result<()> {
    match PerKernel::measure(gpu, input, steps)? {
        Some(p) => p.print(gpu.dispatch_count()),
        None => println!(
            "per-kernel: unavailable ({} has no TIMESTAMP_QUERY)",
            gpu.context().adapter().describe()
        ),
    }
    Ok(())
}
