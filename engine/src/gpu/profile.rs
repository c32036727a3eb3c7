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

/// How a profiled step takes its timestamps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProfileMode {
    /// The step's own passes (one per stage), a timestamp written before
    /// the first launch of each and after every launch
    /// (`ComputePass::write_timestamp`, where the adapter has
    /// `TIMESTAMP_QUERY_INSIDE_PASSES`): the step is recorded as it runs
    /// unprofiled.
    InsidePasses,
    /// One pass per launch with begin and end timestamps (the fallback
    /// with `TIMESTAMP_QUERY` alone): every launch pays a pass's overhead
    /// and loses its overlap with its neighbours, so the times run high.
    PassPerDispatch,
}

/// Where each launch's begin and end timestamps go in the query set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QueryPlan {
    /// `(begin, end)` query index of every launch, in execution order.
    pub pairs: Vec<(u32, u32)>,
    /// Queries written in all.
    pub count: u32,
}

impl QueryPlan {
    /// The queries of a step whose passes hold `pass_lens` launches:
    /// inside passes, a pass of n launches writes n + 1 timestamps and
    /// launch i runs between timestamps i and i + 1; one pass per launch
    /// writes two per launch.
    pub fn new(mode: ProfileMode, pass_lens: &[usize]) -> Self {
        let mut pairs = Vec::with_capacity(pass_lens.iter().sum());
        let mut next = 0u32;
        for &n in pass_lens {
            match mode {
                ProfileMode::InsidePasses => {
                    pairs.extend((0..n as u32).map(|i| (next + i, next + i + 1)));
                    next += n as u32 + 1;
                }
                ProfileMode::PassPerDispatch => {
                    pairs.extend((0..n as u32).map(|i| (next + 2 * i, next + 2 * i + 1)));
                    next += 2 * n as u32;
                }
            }
        }
        Self { pairs, count: next }
    }

    /// Nanoseconds of every launch from the resolved `ticks`
    /// (`period_ns` per tick; a pair that runs backwards reads 0).
    pub fn nanos(&self, ticks: &[u64], period_ns: f64) -> Vec<f64> {
        self.pairs
            .iter()
            .map(|&(b, e)| {
                let (b, e) = (ticks[b as usize], ticks[e as usize]);
                e.saturating_sub(b) as f64 * period_ns
            })
            .collect()
    }
}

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
    use super::{KernelTime, Profile, ProfileMode, QueryPlan};

    #[test]
    fn query_plans_pair_every_launch_once() {
        let inside = QueryPlan::new(ProfileMode::InsidePasses, &[2, 0, 3]);
        assert_eq!(inside.pairs, vec![(0, 1), (1, 2), (4, 5), (5, 6), (6, 7)]);
        assert_eq!(inside.count, 8);
        let apart = QueryPlan::new(ProfileMode::PassPerDispatch, &[2, 0, 3]);
        assert_eq!(apart.pairs, vec![(0, 1), (2, 3), (4, 5), (6, 7), (8, 9)]);
        assert_eq!(apart.count, 10);
        let ticks = [10, 14, 20, 0, 30, 31, 33, 40];
        assert_eq!(inside.nanos(&ticks, 2.0), vec![8.0, 12.0, 2.0, 4.0, 14.0]);
        // A pair that runs backwards reads 0, not a wrapped huge time.
        let back = QueryPlan::new(ProfileMode::InsidePasses, &[1]);
        assert_eq!(back.nanos(&[5, 3], 1.0), vec![0.0]);
    }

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
