//! Per-kernel GPU time from timestamp queries (`bench --per-kernel`).

use std::collections::BTreeMap;

/// GPU time of one launch.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelTime {
    /// The launch, e.g. `decoder.3.scan`.
    pub label: String,
    /// Its kernel file stem, e.g. `selective_scan`.
    pub kernel: &'static str,
    /// Nanoseconds between the pass's begin and end timestamps.
    pub nanos: f64,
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
}

impl Profile {
    /// Sum of every launch's time, in nanoseconds.
    pub fn total_nanos(&self) -> f64 {
        self.kernels.iter().map(|k| k.nanos).sum()
    }

    /// Per-kernel totals, most expensive first.
    pub fn by_kernel(&self) -> Vec<KernelSummary> {
        let mut m: BTreeMap<&'static str, (usize, f64)> = BTreeMap::new();
        for k in &self.kernels {
            let e = m.entry(k.kernel).or_default();
            e.0 += 1;
            e.1 += k.nanos;
        }
        let mut v: Vec<KernelSummary> = m
            .into_iter()
            .map(|(kernel, (launches, nanos))| KernelSummary {
                kernel,
                launches,
                nanos,
            })
            .collect();
        v.sort_by(|a, b| b.nanos.total_cmp(&a.nanos));
        v
    }
}
