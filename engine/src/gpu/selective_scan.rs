//! Host side of `kernels/selective_scan.wgsl` and
//! `kernels/selective_scan_subgroup.wgsl`: the Δ projection and its
//! softplus, discretisation, the recurrence, the D skip and the `silu(g)`
//! gate in one kernel (the GPU twin of `dt_proj` + `ops::activation::softplus`
//! + `ops::selective_scan` + `ops::gate`).
//!
//! Each channel's state is split over [`ScanPlan::lanes`] invocations that
//! keep their entries in registers for the whole sequence; the sum over the
//! state is reduced either with subgroup operations or with a tree in
//! workgroup memory ([`Reduction`]), chosen when the launch is planned.
//! The sequence's B, C, dr rows and the per-(token, channel) Δ and Δ·u are
//! staged in workgroup memory, the whole sequence at once where the
//! device's workgroup memory allows.

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchShape, LaunchSpec};
use crate::gpu::flip::IndexMap;
use autograsp_kernels::selective_scan::{
    EmulatedParams, MAX_ENTRIES_PER_INVOCATION, MAX_SUBGROUP_LANES, Params, SubgroupParams,
};

/// Invocations per workgroup where the lanes and subgroups allow fewer.
const WORKGROUP: u32 = 64;
/// Invocations per channel of the workgroup-memory reduction (at most).
const TREE_LANES: u32 = 16;
/// The largest state size the kernels take.
const MAX_STATE: usize = 256;

/// Sizes of one scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanShape {
    /// Sequence length L.
    pub len: usize,
    /// Channels (d_inner).
    pub d_inner: usize,
    /// State size N.
    pub n_state: usize,
    /// Rank R of Δ (offset of B within a row of `dbc`).
    pub dt_rank: usize,
}

/// The buffers a scan reads and writes.
#[derive(Debug, Clone, Copy)]
pub struct ScanBuffers<'a> {
    /// in_proj output `[L, 2*d_inner]` (the gate is its second half).
    pub xz: &'a wgpu::Buffer,
    /// conv1d + SiLU output `[L, d_inner]`.
    pub u: &'a wgpu::Buffer,
    /// `dt_proj.weight [d_inner, R]` (F32 or F16).
    pub dt_w: &'a GpuWeight,
    /// x_proj output `[L, R + 2N]`: dr, B, C.
    pub dbc: &'a wgpu::Buffer,
    /// `[A_log (d_inner*N) | D (d_inner) | dt_proj.bias (d_inner)]`.
    pub a_log_d: &'a wgpu::Buffer,
    /// Gated output `[L, d_inner]`.
    pub out: &'a wgpu::Buffer,
}

/// How a scan sums `s·C` over the invocations of a channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduction {
    /// `selective_scan_subgroup.wgsl`: a transposing butterfly of
    /// `subgroupShuffleXor` over every `lanes` tokens (needs
    /// [`GpuContext::subgroup_sizes`]).
    Subgroup,
    /// `selective_scan.wgsl`: a tree in workgroup memory after every chunk
    /// (any device).
    Workgroup,
    /// `selective_scan_emulated.wgsl`: the [`Reduction::Subgroup`]
    /// butterfly with each shuffle through workgroup memory, at any width
    /// up to 32 on any device: for testing the widths a device's subgroups
    /// would give where they are narrower (lavapipe's 8). Never chosen by
    /// [`ScanPlan::choose`].
    EmulatedSubgroup,
}

/// The launch configuration of one scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanPlan {
    /// The reduction (and so the kernel file).
    pub reduction: Reduction,
    /// Invocations per channel, a power of two; each holds
    /// `ceil(N / lanes)` state entries.
    pub lanes: u32,
    /// Invocations per workgroup (a multiple of `lanes`).
    pub workgroup: u32,
    /// Tokens staged in workgroup memory at a time.
    pub chunk: u32,
    /// Row length of the kernel's `s_x` staging array.
    row: u32,
}

impl ScanPlan {
    /// The plan [`selective_scan`] uses: the subgroup reduction where the
    /// context allows it, otherwise the workgroup-memory tree. On a GPU,
    /// as many invocations per channel as the next power of two of N, at
    /// most the smallest subgroup size and 32 (at most 16 for the tree):
    /// the lanes are what keeps a GPU busy. On a CPU adapter (lavapipe),
    /// which runs invocations as SIMD lanes, the fewest that hold the
    /// state (one up to N = 32): there every invocation repeats the
    /// per-token work, and one lane per channel measured fastest.
    pub fn choose(ctx: &GpuContext, shape: ScanShape) -> Result<Self, EngineError> {
        let p = state_pow2(shape.n_state)?;
        let fewest = (shape.n_state as u32)
            .div_ceil(MAX_ENTRIES_PER_INVOCATION)
            .next_power_of_two();
        let cpu = ctx.adapter().device_type == wgpu::DeviceType::Cpu;
        if let Some((min_sg, _)) = ctx.subgroup_sizes() {
            let most = p.min(min_sg).min(MAX_SUBGROUP_LANES);
            let lanes = if cpu { fewest } else { most };
            if lanes >= fewest && lanes <= most {
                return Self::new(ctx, shape, Reduction::Subgroup, lanes);
            }
        }
        // At most 16 entries per invocation (N <= 256) on a GPU.
        let lanes = if cpu { fewest } else { p.min(TREE_LANES) };
        Self::new(ctx, shape, Reduction::Workgroup, lanes)
    }

    /// A plan with `reduction` and `lanes` invocations per channel, checked
    /// against the shape and the context: `lanes` a power of two up to the
    /// next power of two of N, at most 32 state entries per invocation,
    /// and for [`Reduction::Subgroup`] at most the smallest subgroup size
    /// of a context with subgroups and 32.
    pub fn new(
        ctx: &GpuContext,
        shape: ScanShape,
        reduction: Reduction,
        lanes: u32,
    ) -> Result<Self, EngineError> {
        let p = state_pow2(shape.n_state)?;
        let n = shape.n_state as u32;
        if !lanes.is_power_of_two() || lanes > p {
            return Err(EngineError::Gpu(format!(
                "selective scan: {lanes} invocations per channel is not a power of two up to {p} (d_state = {n})"
            )));
        }
        if entries(shape.n_state, lanes) > MAX_ENTRIES_PER_INVOCATION {
            return Err(EngineError::Gpu(format!(
                "selective scan: {lanes} invocations per channel hold {} state entries each, at most {MAX_ENTRIES_PER_INVOCATION}",
                entries(shape.n_state, lanes)
            )));
        }
        let mut workgroup = WORKGROUP.max(lanes);
        if reduction == Reduction::Subgroup {
            let Some((min_sg, max_sg)) = ctx.subgroup_sizes() else {
                return Err(EngineError::Gpu(
                    "selective scan: the subgroup reduction needs a device with subgroups".into(),
                ));
            };
            if lanes > min_sg.min(MAX_SUBGROUP_LANES) {
                return Err(EngineError::Gpu(format!(
                    "selective scan: {lanes} invocations per channel exceed the smallest subgroup size {min_sg} or {MAX_SUBGROUP_LANES}"
                )));
            }
            // Whole subgroups, so that g = subgroup_id * size + lane
            // numbers the workgroup.
            workgroup = workgroup.max(max_sg);
        }
        let limits = ctx.limits();
        if workgroup > limits.max_compute_invocations_per_workgroup {
            return Err(EngineError::Gpu(format!(
                "selective scan: {workgroup} invocations per workgroup, the device allows {}",
                limits.max_compute_invocations_per_workgroup
            )));
        }
        if reduction == Reduction::EmulatedSubgroup && lanes > MAX_SUBGROUP_LANES {
            return Err(EngineError::Gpu(format!(
                "selective scan: {lanes} emulated subgroup lanes per channel exceed {MAX_SUBGROUP_LANES}"
            )));
        }
        let per_wg = workgroup / lanes;
        let r = shape.dt_rank as u32;
        let row = match reduction {
            Reduction::Subgroup | Reduction::EmulatedSubgroup => r.max(per_wg),
            Reduction::Workgroup => r.max(workgroup),
        };
        // Per token: B and C rows, Δ and Δ·u per channel, one s_x row
        // (and the emulated shuffles' exchange, one value per invocation).
        let per_token = (2 * n + 2 * per_wg + row) * 4;
        let exchange = if reduction == Reduction::EmulatedSubgroup {
            workgroup * 4
        } else {
            0
        };
        let fit = limits
            .max_compute_workgroup_storage_size
            .saturating_sub(exchange)
            / per_token;
        if fit == 0 {
            return Err(EngineError::Gpu(format!(
                "selective scan: one token needs {per_token} bytes of workgroup memory, the device allows {}",
                limits.max_compute_workgroup_storage_size
            )));
        }
        // Rounded up so that nearby lengths share a pipeline.
        let len = (shape.len.max(1) as u32).next_multiple_of(16);
        Ok(Self {
            reduction,
            lanes,
            workgroup,
            chunk: fit.min(len),
            row,
        })
    }
}

/// State entries per invocation.
fn entries(n_state: usize, lanes: u32) -> u32 {
    (n_state as u32).div_ceil(lanes)
}

/// The next power of two of N, for N in 1..=256.
fn state_pow2(n: usize) -> Result<u32, EngineError> {
    if n == 0 || n > MAX_STATE {
        return Err(EngineError::Gpu(format!(
            "selective scan: d_state = {n} is outside 1..={MAX_STATE}"
        )));
    }
    Ok((n as u32).next_power_of_two())
}

/// Prepare the fused scan of `shape` with the order given by `map`, with
/// the plan [`ScanPlan::choose`] picks.
pub fn selective_scan(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: ScanShape,
    map: IndexMap,
    b: ScanBuffers<'_>,
) -> Result<Dispatch, EngineError> {
    let plan = ScanPlan::choose(ctx, shape)?;
    selective_scan_planned(ctx, label, shape, map, b, plan)
}

/// Prepare the fused scan of `shape` with the order given by `map` and the
/// launch configuration `plan` (from [`ScanPlan::new`] or
/// [`ScanPlan::choose`] for this shape).
pub fn selective_scan_planned(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    shape: ScanShape,
    map: IndexMap,
    b: ScanBuffers<'_>,
    plan: ScanPlan,
) -> Result<Dispatch, EngineError> {
    let label = label.into();
    if b.dt_w.len != shape.d_inner * shape.dt_rank {
        return Err(EngineError::Gpu(format!(
            "selective scan: dt_proj weight has {} values, needs {}x{}",
            b.dt_w.len, shape.d_inner, shape.dt_rank
        )));
    }
    if plan != ScanPlan::new(ctx, shape, plan.reduction, plan.lanes)? {
        return Err(EngineError::Gpu(format!(
            "{label}: the scan plan {plan:?} was made for another shape or device"
        )));
    }
    let params = Params {
        len: shape.len as u32,
        d_inner: shape.d_inner as u32,
        n_state: shape.n_state as u32,
        dt_rank: shape.dt_rank as u32,
        ld_xz: 2 * shape.d_inner as u32,
        ld_dbc: (shape.dt_rank + 2 * shape.n_state) as u32,
        l_rev: map.l_rev as u32,
        rev: map.reversed as u32,
    };
    let spec = LaunchSpec {
        entry: "main",
        dtype: b.dt_w.dtype,
        constants: &[
            ("WG", plan.workgroup as f64),
            ("N_STATE", shape.n_state as f64),
            ("DT_RANK", shape.dt_rank as f64),
            ("LANES", plan.lanes as f64),
            ("TCH", plan.chunk as f64),
            ("XW", plan.row as f64),
        ],
        label,
        workgroups: (shape.d_inner as u32).div_ceil(plan.workgroup / plan.lanes),
    };
    let buffers = [b.xz, b.u, &b.dt_w.buffer, b.dbc, b.a_log_d, b.out];
    let dims = LaunchShape::Scan {
        len: shape.len as u32,
        d_inner: shape.d_inner as u32,
    };
    match plan.reduction {
        Reduction::Workgroup => Dispatch::new(ctx, spec, &params, &buffers),
        Reduction::Subgroup => Dispatch::new(ctx, spec, &SubgroupParams::from(params), &buffers),
        Reduction::EmulatedSubgroup => {
            Dispatch::new(ctx, spec, &EmulatedParams::from(params), &buffers)
        }
    }
    .map(|d| d.with_shape(dims))
}
