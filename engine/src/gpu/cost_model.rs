//! A per-dispatch timing model of a planned step (`bench --device gpu
//! --explain`): the Rust form of `../shared/tools/gpu_model.py`, applied to
//! the launches the planner actually made (their grids, tiles and
//! constants) rather than to a replica of the planner.
//!
//! A model, not a measurement. A tiled launch (GEMM or implicit-GEMM
//! convolution, `common/tile.wgsl`) pays per K round
//! `max(w·I, I + L_mem + L_fix)` cycles, `w` the warps per scheduler on the
//! busiest compute unit, `I` the instructions a warp issues per round,
//! `L_mem` the exposed global-memory latency (less what a register
//! prefetch of the next K tile hides) and `L_fix` the round's two barriers;
//! plus a prologue, an epilogue, a cross-workgroup split-K reduction, and
//! floors at the FP32 peak and the DRAM bandwidth. The scan and the small
//! kernels have latency chains of their own. Every launch also pays a
//! dispatch gap, and a step the host's submit and readback. A fusion
//! (`LaunchEstimate::fused`) saves its launch's gap and time and costs
//! the launch it joins what it adds: a max pool folded into a
//! convolution's reads nine loads per pooled value, token assembly in
//! image_proj's epilogue its own workgroups beside the GEMM's (the longer
//! of the two counts).
//!
//! [`DeviceProfile::h100`] holds the H100 SXM figures of the Python model
//! (low / mid / high bracket clocks, latencies, unrolling and the gap);
//! [`DeviceProfile::of_adapter`] guesses figures for the adapter at hand
//! (on a software adapter such as lavapipe only the ranking of launches
//! means anything).

use crate::gpu::context::AdapterSummary;
use crate::gpu::dispatch::{Dispatch, LaunchShape};

/// Which of the three H100 scenarios (fast, middle, slow assumptions).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// High clock, short latencies, good unrolling, short gaps.
    Low,
    /// The middle assumptions (the figure quoted).
    Mid,
    /// Low clock, long latencies, poor unrolling, long gaps.
    High,
}

impl Scenario {
    /// All three, fastest first.
    pub const ALL: [Scenario; 3] = [Scenario::Low, Scenario::Mid, Scenario::High];

    fn pick(self, low: f64, mid: f64, high: f64) -> f64 {
        match self {
            Scenario::Low => low,
            Scenario::Mid => mid,
            Scenario::High => high,
        }
    }

    /// `low`, `mid` or `high`.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Low => "low",
            Scenario::Mid => "mid",
            Scenario::High => "high",
        }
    }
}

/// What the model assumes about a device.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceProfile {
    /// What the figures describe.
    pub name: String,
    /// Compute units (SMs).
    pub compute_units: u32,
    /// Warp schedulers per compute unit.
    pub schedulers: u32,
    /// FP32 lanes per compute unit.
    pub fp32_lanes: u32,
    /// SIMD width (warp size).
    pub simd: u32,
    /// Clock, Hz.
    pub clock_hz: f64,
    /// DRAM bandwidth, bytes/s.
    pub dram_bytes_per_s: f64,
    /// L2 bandwidth, bytes/s.
    pub l2_bytes_per_s: f64,
    /// Exposed latency of a tiled K round's global loads, cycles.
    pub mem_latency: f64,
    /// Latency of an L2-resident load, cycles.
    pub l2_latency: f64,
    /// A K round's two barriers and the staging store-to-load, cycles.
    pub round_fixed: f64,
    /// Loads in flight per thread in loops bound by their latency.
    pub loads_in_flight: f64,
    /// Gap between dispatches in one compute pass, µs.
    pub dispatch_gap_us: f64,
    /// Host time of a step: write inputs, submit, fence wake, map, µs.
    pub host_us: f64,
    /// The subgroup size a scan would be planned for on this device
    /// (`None`: model the scan as the plan made it).
    pub scan_subgroup: Option<u32>,
}

impl DeviceProfile {
    /// The H100 SXM of `gpu_model.py` under `s`.
    pub fn h100(s: Scenario) -> Self {
        Self {
            name: format!("H100 SXM (modelled, {} scenario)", s.name()),
            compute_units: 132,
            schedulers: 4,
            fp32_lanes: 128,
            simd: 32,
            clock_hz: s.pick(1.98e9, 1.755e9, 1.6e9),
            dram_bytes_per_s: s.pick(3.35e12, 3.0e12, 2.8e12),
            l2_bytes_per_s: 5.5e12,
            mem_latency: s.pick(330.0, 500.0, 700.0),
            l2_latency: s.pick(260.0, 330.0, 450.0),
            round_fixed: s.pick(90.0, 110.0, 140.0),
            loads_in_flight: s.pick(8.0, 4.0, 2.0),
            dispatch_gap_us: s.pick(2.0, 3.0, 5.0),
            host_us: s.pick(40.0, 80.0, 200.0),
            scan_subgroup: Some(32),
        }
    }

    /// Rough figures for `adapter`: a CPU adapter (lavapipe) as this host's
    /// cores running `simd`-wide fibres at 3 GHz with expensive barriers,
    /// any other as a mid-size discrete GPU. Only the ranking of launches
    /// means much.
    pub fn of_adapter(adapter: &AdapterSummary, host_cores: u32) -> Self {
        let simd = adapter.subgroup_sizes.1.max(1);
        if adapter.device_type == wgpu::DeviceType::Cpu {
            return Self {
                name: format!("{} (rough CPU-adapter figures)", adapter.describe()),
                compute_units: host_cores.max(1),
                schedulers: 1,
                fp32_lanes: 16,
                simd,
                clock_hz: 3.0e9,
                dram_bytes_per_s: 20e9,
                l2_bytes_per_s: 100e9,
                mem_latency: 300.0,
                l2_latency: 60.0,
                round_fixed: 3000.0,
                loads_in_flight: 2.0,
                dispatch_gap_us: 40.0,
                host_us: 300.0,
                scan_subgroup: None,
            };
        }
        Self {
            name: format!("{} (rough discrete-GPU figures)", adapter.describe()),
            compute_units: 64,
            scan_subgroup: None,
            simd: simd.max(32),
            ..Self::h100(Scenario::Mid)
        }
    }

    fn peak_flops(&self) -> f64 {
        self.compute_units as f64 * self.fp32_lanes as f64 * 2.0 * self.clock_hz
    }

    fn us(&self, cycles: f64) -> f64 {
        cycles / self.clock_hz * 1e6
    }
}

/// What bounds a launch in the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    /// Waiting on memory and barriers: too few warps to hide them.
    Latency,
    /// Instruction issue (the schedulers are busy).
    Issue,
    /// DRAM bandwidth.
    Dram,
    /// L2 bandwidth or issue (the max pool).
    L2,
    /// The FP32 peak.
    Fp32,
}

impl Bound {
    /// A short name.
    pub fn name(self) -> &'static str {
        match self {
            Bound::Latency => "latency",
            Bound::Issue => "issue",
            Bound::Dram => "DRAM",
            Bound::L2 => "L2/issue",
            Bound::Fp32 => "FP32 peak",
        }
    }
}

/// The model's view of one launch.
#[derive(Debug, Clone, PartialEq)]
pub struct LaunchEstimate {
    /// The launch label.
    pub label: String,
    /// Its kernel file stem and entry point.
    pub kernel: String,
    /// Workgroups launched.
    pub workgroups: u32,
    /// Invocations per workgroup.
    pub invocations: u32,
    /// Tile `BMxBN`, k-groups, K depth and cross-workgroup splits, for a
    /// tiled launch; the scan's lanes and channels per workgroup.
    pub tile: String,
    /// Workgroups on the busiest compute unit.
    pub per_cu: u32,
    /// K rounds a workgroup runs (tiled), tokens (scan).
    pub rounds: Option<u32>,
    /// Floating-point operations.
    pub flops: f64,
    /// Minimum bytes moved.
    pub bytes: f64,
    /// Modelled time, µs (without the dispatch gap).
    pub us: f64,
    /// What bounds it.
    pub bound: Bound,
    /// Fewer workgroups than compute units.
    pub grid_below_cus: bool,
    /// The ops fused into this launch besides its own (`image_norm`,
    /// `norm`, `conv1d`, `downsample`, `maxpool`, `maxpool residual`,
    /// `tokens`), from its entry point and constants.
    pub fused: Vec<&'static str>,
}

/// The ops `d` runs besides its own, read from its entry point and
/// constants.
pub fn fused_ops(d: &Dispatch) -> Vec<&'static str> {
    let mut ops = Vec::new();
    if d.entry == "conv_rgb8" {
        ops.push("image_norm");
    }
    for (constant, op) in [
        ("NORM_A", "norm"),
        ("CONV_A", "conv1d"),
        ("HAS_DS", "downsample"),
        ("POOL_A", "maxpool"),
        ("POOL_RES", "maxpool residual"),
        ("TOKENS", "tokens"),
    ] {
        if flag(d, constant) {
            ops.push(op);
        }
    }
    ops
}

/// The model of a whole step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepEstimate {
    /// Every launch in execution order.
    pub launches: Vec<LaunchEstimate>,
    /// Sum of the launches' times, µs.
    pub kernels_us: f64,
    /// Dispatch gaps, µs.
    pub gaps_us: f64,
    /// Host time, µs.
    pub host_us: f64,
}

impl StepEstimate {
    /// Kernels, gaps and host, µs.
    pub fn total_us(&self) -> f64 {
        self.kernels_us + self.gaps_us + self.host_us
    }
}

const TM: f64 = 8.0;
const TN: f64 = 4.0;

fn c(d: &Dispatch, name: &str) -> Option<f64> {
    d.constant(name)
}

fn flag(d: &Dispatch, name: &str) -> bool {
    c(d, name).is_some_and(|v| v != 0.0)
}

fn resident_warps(p: &DeviceProfile, wgs: u32, inv: u32) -> f64 {
    let per_cu = wgs.div_ceil(p.compute_units) as f64;
    let warps = (inv as f64 / p.simd as f64).ceil();
    (per_cu * warps / p.schedulers as f64).ceil().max(1.0)
}

fn floors(p: &DeviceProfile, d: &Dispatch, us: f64) -> (f64, Option<Bound>) {
    let cost = d.cost();
    let fl = cost.flops / p.peak_flops() * 1e6;
    let bw = cost.bytes / p.dram_bytes_per_s * 1e6;
    if bw >= us && bw >= fl {
        (bw, Some(Bound::Dram))
    } else if fl >= us {
        (fl, Some(Bound::Fp32))
    } else {
        (us, None)
    }
}

/// A tiled launch: (µs, bound, rounds per workgroup, tile text).
fn tiled(
    p: &DeviceProfile,
    d: &Dispatch,
    (m, n, k, ds_k): (u32, u32, u32, u32),
) -> (f64, Bound, u32, String) {
    let tm = c(d, "WG_Y").unwrap_or(4.0) * TM;
    let tn = c(d, "WG_X").unwrap_or(16.0) * TN;
    let kg = c(d, "SK").unwrap_or(1.0);
    let kd = c(d, "BK").unwrap_or(32.0);
    let splits = c(d, "SPLITS").unwrap_or(1.0).max(1.0);
    let prefetch = flag(d, "PREFETCH");
    let inv = d.invocations();
    let thr_g = inv as f64 / kg;
    let entry = d.entry;
    let norm = flag(d, "NORM_A");
    let conv_a = flag(d, "CONV_A");
    let conv = d.kernel.name() == "conv2d";
    let tokens = flag(d, "TOKENS");
    let acc_round = kd * (32.0 + 3.0);
    let i_round = if entry == "conv_rgb8" || entry == "conv_scalar" {
        let a_cost = if entry == "conv_rgb8" { 100.0 } else { 75.0 };
        acc_round + tm * kd / thr_g * a_cost + tn * kd / thr_g * 10.0 + 12.0
    } else {
        let a_cost = if conv && flag(d, "POOL_A") {
            // the max over a 3x3 window: nine loads, their bounds and maxes
            18.0 + 9.0 * 6.0
        } else if conv {
            18.0
        } else if conv_a {
            120.0
        } else if norm {
            if flag(d, "NORM_TWO_PASS") { 20.0 } else { 26.0 }
        } else {
            14.0
        };
        acc_round + tm * kd / 4.0 / thr_g * a_cost + tn * kd / 4.0 / thr_g * 14.0 + 12.0
    };
    // TOKENS: the workgroups past the tiles' assemble token rows 0..=p
    let tile_wgs = if tokens {
        let tiles = (m as f64 / tm).ceil() * (n as f64 / tn).ceil();
        ((tiles * splits) as u32).min(d.workgroups())
    } else {
        d.workgroups()
    };
    let w = resident_warps(p, tile_wgs, inv);
    let depth = kd * kg;
    let all_rounds = (k as f64 / depth).ceil() + (ds_k as f64 / depth).ceil();
    let rounds = (all_rounds / splits).ceil().max(1.0);
    let mut lmem = p.mem_latency;
    if conv_a {
        lmem += 60.0; // exp and division of the SiLU on the load path
    }
    // PREFETCH (`common/tile.wgsl`): round r+1's loads are issued after
    // round r's staging barrier and before its products, so only what
    // outlasts one round's instructions is exposed; the first round of each
    // K loop (the main one, the fused downsample's) has nothing to hide its
    // loads behind and costs what a round without prefetch costs.
    let exposed = if prefetch {
        (lmem - i_round).max(0.0)
    } else {
        lmem
    };
    let t_round = (w * i_round).max(i_round + exposed + p.round_fixed);
    let t_first = (w * i_round).max(i_round + lmem + p.round_fixed);
    let first_rounds = if prefetch {
        1.0 + (ds_k > 0) as u8 as f64
    } else {
        0.0
    };
    let mut pro = 250.0;
    if norm {
        // the row statistics: per_row invocations per row, K / per_row
        // elements each, a serial Welford with a division per element, or
        // two passes of independent vec4 adds (each one load latency per
        // loads in flight, two more barriers)
        let per_row = (inv as f64 / tm).max(1.0);
        let elems = k as f64 / per_row;
        let loads = (elems / 4.0 / p.loads_in_flight).ceil() * p.mem_latency;
        pro = if flag(d, "NORM_TWO_PASS") {
            2.0 * (elems + loads) + 5.0 * 60.0
        } else {
            elems * 40.0 + loads + 3.0 * 60.0
        };
    }
    if entry == "conv_vec4" {
        pro += 8.0 * 30.0;
    }
    let second_read = flag(d, "ACCUMULATE") || flag(d, "HAS_RES");
    let mut epi = p.mem_latency * (1.0 + second_read as u8 as f64) + 32.0 * 10.0;
    if kg > 1.0 {
        epi += 150.0;
    }
    if flag(d, "POOL_RES") {
        // a 3x3 max of the residual per output: loads, bounds and maxes
        epi += 32.0 * 9.0 * 3.0;
    }
    let mut extra_us = 0.0;
    if splits > 1.0 {
        // partials out and back through L2, two more global round trips
        let blocks = 1.0 + (ds_k > 0) as u8 as f64;
        extra_us = 2.0 * splits * (m as f64) * (n as f64) * 4.0 * blocks / p.l2_bytes_per_s * 1e6
            + p.us(2.0 * p.mem_latency);
    }
    let loops = rounds * t_round + first_rounds.min(rounds) * (t_first - t_round);
    let mut us = p.us(loops + pro + epi) + extra_us;
    if tokens {
        // the token rows' workgroups run beside the tiles': the longer
        us = us.max(p.us(token_rows_cycles(p)));
    }
    let (t, floor) = floors(p, d, us);
    let bound = floor.unwrap_or(if w * i_round >= i_round + exposed + p.round_fixed {
        Bound::Issue
    } else {
        Bound::Latency
    });
    let tile = format!(
        "{tm}x{tn}/{kg}/{kd}{}{}",
        if splits > 1.0 {
            format!(" x{splits}")
        } else {
            String::new()
        },
        if prefetch { " pf" } else { "" }
    );
    (t, bound, rounds as u32, tile)
}

/// Token rows 0..=p of token assembly (`common/token_rows.wgsl`), one
/// value per invocation: the proprio rows' 36 serial FMAs with a load and a
/// division each, between two L2 round trips.
fn token_rows_cycles(p: &DeviceProfile) -> f64 {
    p.l2_latency + 36.0 * (35.0 + 25.0) + p.l2_latency
}

/// The scan (`selective_scan*.wgsl`): staging, Δ, the recurrence in
/// groups of `lanes` tokens, the gated epilogue; (µs, workgroups,
/// invocations, tile text).
fn scan(p: &DeviceProfile, d: &Dispatch, len: u32, d_inner: u32) -> (f64, u32, u32, String) {
    let n_state = c(d, "N_STATE").unwrap_or(16.0);
    let rank = c(d, "DT_RANK").unwrap_or(32.0);
    let (lanes, wg) = match p.scan_subgroup {
        // as ScanPlan::choose plans it for a GPU with this subgroup size
        Some(sg) => {
            let lanes = (n_state as u32).next_power_of_two().min(sg).min(32);
            (lanes as f64, 64u32.max(lanes).max(sg) as f64)
        }
        None => (c(d, "LANES").unwrap_or(16.0), c(d, "WG").unwrap_or(64.0)),
    };
    let subgroup = p.scan_subgroup.is_some() || d.kernel.name() == "selective_scan_subgroup";
    let cpw = (wg / lanes).max(1.0);
    let l = len as f64;
    let lm = p.l2_latency;
    let ilp = p.loads_in_flight;
    let it_bc = (l * n_state / wg).ceil();
    let it_dr = (l * rank / wg).ceil();
    let stage = ((it_bc + it_dr) / ilp).ceil() * lm + it_bc * 16.0 + it_dr * 10.0;
    let nq = (l * cpw / wg).ceil();
    let deltas =
        (p.mem_latency + 150.0) + nq * (32.0 * 4.0 + 60.0) + (nq / ilp).ceil() * lm + nq * 40.0;
    let recur = if subgroup {
        (l / lanes).ceil() * (16.0 * 10.0 + 60.0 + 4.0 * 30.0)
    } else {
        // a tree over the lanes in workgroup memory after every token
        l * (16.0 + lanes.log2().max(0.0) * 60.0)
    };
    let epi = (nq / ilp).ceil() * lm + nq * 40.0;
    let cyc = stage + deltas + recur + epi + 4.0 * 30.0;
    let us = p.us(cyc).max(d.cost().bytes / p.dram_bytes_per_s * 1e6);
    let wgs = (d_inner as f64 / cpw).ceil() as u32;
    (
        us,
        wgs,
        wg as u32,
        format!("L{lanes} CPW{cpw}{}", if subgroup { "" } else { " tree" }),
    )
}

/// The model's estimate of `d` on `p`.
pub fn estimate(p: &DeviceProfile, d: &Dispatch) -> LaunchEstimate {
    let cost = d.cost();
    let mut wgs = d.workgroups();
    let mut inv = d.invocations();
    let (us, bound, rounds, tile) = match d.shape() {
        LaunchShape::Tiled { m, n, k, ds_k } if d.entry != "matvec" => {
            let (us, b, r, t) = tiled(p, d, (m, n, k, ds_k));
            (us, b, Some(r), t)
        }
        LaunchShape::Scan { len, d_inner } => {
            let (us, w, i, t) = scan(p, d, len, d_inner);
            wgs = w;
            inv = i;
            (us, Bound::Latency, Some(len), t)
        }
        _ => {
            let lm = p.l2_latency;
            let (cyc, bound) = match d.kernel.name() {
                "maxpool" => {
                    let warps = (inv as f64 / p.simd as f64).ceil();
                    let issue = (wgs as f64 * warps / (p.compute_units * p.schedulers) as f64)
                        .ceil()
                        * 110.0;
                    let lat = (9.0 / p.loads_in_flight).ceil() * lm + 200.0;
                    (issue.max(2.0 * lat), Bound::L2)
                }
                "tokens" => (token_rows_cycles(p), Bound::Latency),
                // Welford and 7 barrier levels, then 6 joints of a weight
                // load and 7 levels
                "head" => (
                    lm + 160.0 + 700.0 + lm + 6.0 * (lm + 420.0 + 40.0),
                    Bound::Latency,
                ),
                _ => (2.0 * lm + 400.0, Bound::Latency),
            };
            let mut us = p.us(cyc);
            let mut bound = bound;
            if d.kernel.name() == "maxpool" {
                let l2 = cost.bytes * 9.0 / 4.0 / p.l2_bytes_per_s * 1e6;
                us = us.max(l2);
            }
            let (t, floor) = floors(p, d, us);
            if let Some(f) = floor {
                bound = f;
            }
            (t, bound, None, "-".to_string())
        }
    };
    LaunchEstimate {
        label: d.label.clone(),
        kernel: format!("{}:{}", d.kernel.name(), d.entry),
        workgroups: wgs,
        invocations: inv,
        tile,
        per_cu: wgs.div_ceil(p.compute_units),
        rounds,
        flops: cost.flops,
        bytes: cost.bytes,
        us,
        bound,
        grid_below_cus: wgs < p.compute_units,
        fused: fused_ops(d),
    }
}

/// The model of a step of `dispatches` on `p`.
pub fn estimate_step<'a>(
    p: &DeviceProfile,
    dispatches: impl IntoIterator<Item = &'a Dispatch>,
) -> StepEstimate {
    let launches: Vec<LaunchEstimate> = dispatches.into_iter().map(|d| estimate(p, d)).collect();
    StepEstimate {
        kernels_us: launches.iter().map(|l| l.us).sum(),
        gaps_us: launches.len() as f64 * p.dispatch_gap_us,
        host_us: p.host_us,
        launches,
    }
}

#[cfg(test)]
mod tests {
    use super::{DeviceProfile, Scenario};

    #[test]
    fn h100_scenarios_bracket_the_figures() {
        let [lo, mid, hi] = Scenario::ALL.map(DeviceProfile::h100);
        assert!(lo.clock_hz > mid.clock_hz && mid.clock_hz > hi.clock_hz);
        assert!(lo.mem_latency < mid.mem_latency && mid.mem_latency < hi.mem_latency);
        // 132 SMs x 128 lanes x 2 x 1.755 GHz: 59 TFLOP/s at the middle clock
        assert!((mid.peak_flops() / 1e12 - 59.3).abs() < 0.1);
    }
}
