//! Per-kernel GPU time from timestamp queries (`bench --per-kernel`).

use std::collections::BTreeMap;

/// GPU time of one launch.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelTime {
    /// The launch, e.g. `decoder.3.scan`.
    pub label: String,
    /// Its kernel file stem, e.g. `selective_scan`.
    pub kernel: &'static str,
    /// Nanoseconds between the launch's begin and end timestamps.
    pub nanos: f64,
    /// The launch's arithmetic work in floating-point operations (a
    /// multiply-add counts two), see [`Cost`].
    pub flops: f64,
    /// The launch's minimum memory traffic in bytes: weights, inputs read
    /// and outputs written, each once, see [`Cost`].
    pub bytes: f64,
}

/// What one launch computes and moves at the least, estimated where it is
/// planned from its shapes (M, N, K, channels, tokens): `flops` its
/// arithmetic work (a multiply-add counts two; exp, division and the like
/// count one each), `bytes` its minimum memory traffic (every weight,
/// parameter and input value read once, every output written once, in
/// their device dtypes). Divided by a launch's time they give GFLOP/s and
/// GB/s.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Cost {
    /// Floating-point operations.
    pub flops: f64,
    /// Bytes read and written.
    pub bytes: f64,
}

impl Cost {
    /// A cost of `flops` operations and `bytes` bytes.
    pub fn new(flops: f64, bytes: f64) -> Self {
        Self { flops, bytes }
    }
}

impl std::ops::Add for Cost {
    type Output = Cost;
    fn add(self, o: Cost) -> Cost {
        Cost::new(self.flops + o.flops, self.bytes + o.bytes)
    }
}

/// Operations counted per element of a LayerNorm: mean (1), centred square
/// (3), then `(x - mean) · rstd · gain + bias` (4).
pub const NORM_FLOPS_PER_ELEMENT: f64 = 8.0;
/// Operations counted per SiLU, `x / (1 + exp(-x))`: negate, exp, add,
/// divide.
pub const SILU_FLOPS: f64 = 4.0;
/// Bytes of one F32 value.
pub const F32_BYTES: f64 = 4.0;

/// The timed launches of one step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile {
    /// Every launch, in execution order.
    pub kernels: Vec<KernelTime>,
}

/// Time summed over the launches of one kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelSummary {
    /// Kernel file stem.
    pub kernel: &'static str,
    /// Launches per step.
    pub launches: usize,
    /// Summed nanoseconds.
    pub nanos: f64,
    /// Summed floating-point operations of its launches.
    pub flops: f64,
    /// Summed minimum memory traffic of its launches, in bytes.
    pub bytes: f64,
}

impl Profile {
    /// Sum of every launch's arithmetic work and traffic.
    pub fn total_cost(&self) -> Cost {
        self.kernels
            .iter()
            .fold(Cost::default(), |c, k| c + Cost::new(k.flops, k.bytes))
    }

    /// Sum of every launch's time, in nanoseconds.
    pub fn total_nanos(&self) -> f64 {
        self.kernels.iter().map(|k| k.nanos).sum()
    }

    /// Per-kernel totals, most expensive first.
    pub fn by_kernel(&self) -> Vec<KernelSummary> {
        let mut m: BTreeMap<&'static str, KernelSummary> = BTreeMap::new();
        for k in &self.kernels {
            let e = m.entry(k.kernel).or_insert(KernelSummary {
                kernel: k.kernel,
                launches: 0,
                nanos: 0.0,
                flops: 0.0,
                bytes: 0.0,
            });
            e.launches += 1;
            e.nanos += k.nanos;
            e.flops += k.flops;
            e.bytes += k.bytes;
        }
        let mut v: Vec<KernelSummary> = m.into_values().collect();
        v.sort_by(|a, b| b.nanos.total_cmp(&a.nanos));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::{KernelTime, Profile};

    fn launch(kernel: &'static str, nanos: f64, flops: f64, bytes: f64) -> KernelTime {
        KernelTime {
            label: format!("{kernel}.x"),
            kernel,
            nanos,
            flops,
            bytes,
        }
    }

    #[test]
    fn summaries_add_time_work_and_traffic_per_kernel() {
        let p = Profile {
            kernels: vec![
                launch("gemm", 10.0, 100.0, 40.0),
                launch("head", 50.0, 7.0, 3.0),
                launch("gemm", 30.0, 200.0, 60.0),
            ],
        };
        let s = p.by_kernel();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].kernel, s[0].launches), ("head", 1));
        assert_eq!((s[0].nanos, s[0].flops, s[0].bytes), (50.0, 7.0, 3.0));
        assert_eq!((s[1].kernel, s[1].launches), ("gemm", 2));
        assert_eq!((s[1].nanos, s[1].flops, s[1].bytes), (40.0, 300.0, 100.0));
        let t = p.total_cost();
        assert_eq!((t.flops, t.bytes), (307.0, 103.0));
        assert_eq!(p.total_nanos(), 90.0);
    }
}
