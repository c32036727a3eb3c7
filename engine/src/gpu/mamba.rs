//! One Mamba block on the GPU (its (two-)norm, then the twin of
//! `ops::mamba`): four launches that read the residual stream and add the
//! layer's output onto it in place.
//!
//! ```text
//! xz  = two_norm(x) @ in_proj.wᵀ             gemm, norm fused into the A-load
//! dbc = u @ x_proj.wᵀ,                       gemm, conv1d fused into the A-load,
//!   u = silu(conv1d(xz[:, :di]))               u stored for the scan (index map)
//! y   = scan(softplus(dbc[:, :R] @ dt_proj.wᵀ + b), A, B, C, D)·silu(g)
//!                                            selective_scan (index map)
//! x  += y @ out_proj.wᵀ                      gemm (accumulate)
//! ```
//!
//! Where a width is not a multiple of 4 (or the sequence is one token) the
//! fused A-load does not apply and the norm and the conv run as launches
//! of their own (`layer_norm.wgsl`, `conv1d.wgsl`): six launches.

use autograsp_loaders::plan::BufferPlan;
use autograsp_loaders::{DType, MambaParams, ModelConfig, Param};

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::conv1d::conv1d_silu;
use crate::gpu::dispatch::Dispatch;
use crate::gpu::flip::IndexMap;
use crate::gpu::gemm::{
    GemmShape, Prologue, conv_weights_tap_major, linear, linear_fused, prologue_fits,
};
use crate::gpu::layer_norm::two_norm;
use crate::gpu::profile::{Cost, F32_BYTES, SILU_FLOPS};
use crate::gpu::selective_scan::{ScanBuffers, ScanShape, selective_scan};

/// A Mamba mixer's weights on the device. The four projections keep their
/// stored dtype (F16 where the device allows); the small per-channel
/// parameters are F32.
#[derive(Debug)]
pub struct GpuMamba {
    in_proj: GpuWeight,
    conv_wb: wgpu::Buffer,
    conv_tap_major: wgpu::Buffer,
    x_proj: GpuWeight,
    dt_proj: GpuWeight,
    a_log_d: wgpu::Buffer,
    out_proj: GpuWeight,
}

/// The block's input: the residual stream and its (two-)norm.
#[derive(Debug, Clone, Copy)]
pub struct BlockNorm<'a> {
    /// `[gain0 | bias0 | gain1 | bias1]` (see `layer_norm::upload_params`).
    pub params: &'a wgpu::Buffer,
    /// Rows before this use the first set.
    pub split: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
    /// Label of the norm (used where it runs as a launch of its own).
    pub label: &'a str,
}

/// Scratch activations shared by every Mamba layer of a model, sized for
/// the longest sequence.
#[derive(Debug)]
pub struct MambaBuffers {
    /// `[L, d]`: the normalised sequence, where the norm is not fused.
    pub normed: wgpu::Buffer,
    /// `[L, 2*d_inner]`.
    pub xz: wgpu::Buffer,
    /// `[L, d_inner]`.
    pub u: wgpu::Buffer,
    /// `[L, R + 2N]`.
    pub dbc: wgpu::Buffer,
    /// `[L, d_inner]`.
    pub y: wgpu::Buffer,
}

impl MambaBuffers {
    /// Allocate the sizes the model plan gives (every layer's scratch for
    /// the longest sequence, L2 tokens).
    pub fn from_plan(ctx: &GpuContext, b: &BufferPlan) -> Self {
        Self {
            normed: ctx.storage_f32("normed", b.sequence),
            xz: ctx.storage_f32("mamba.xz", b.mamba.xz),
            u: ctx.storage_f32("mamba.u", b.mamba.u),
            dbc: ctx.storage_f32("mamba.dbc", b.mamba.x_dbl),
            y: ctx.storage_f32("mamba.y", b.mamba.y),
        }
    }
}

fn weight(ctx: &mut GpuContext, label: &str, p: &Param) -> GpuWeight {
    ctx.upload_weight(label, &p.data, p.dtype == DType::F16)
}

impl GpuMamba {
    /// Upload one mixer.
    pub fn upload(ctx: &mut GpuContext, label: &str, m: &MambaParams) -> Self {
        let conv_wb: Vec<f32> = m
            .conv1d_weight
            .data
            .iter()
            .chain(&m.conv1d_bias.data)
            .copied()
            .collect();
        let dt_bias = m
            .dt_proj
            .bias
            .as_ref()
            .map(|b| b.data.clone())
            .unwrap_or_else(|| vec![0.0; m.dt_proj.out_features()]);
        let a_log_d: Vec<f32> = m
            .a_log
            .data
            .iter()
            .chain(&m.d.data)
            .chain(&dt_bias)
            .copied()
            .collect();
        Self {
            in_proj: weight(ctx, &format!("{label}.in_proj"), &m.in_proj.weight),
            conv_wb: ctx.upload_f32(&format!("{label}.conv1d"), &conv_wb),
            conv_tap_major: ctx.upload_f32(
                &format!("{label}.conv1d.tap_major"),
                &conv_weights_tap_major(&m.conv1d_weight.data, &m.conv1d_bias.data),
            ),
            x_proj: weight(ctx, &format!("{label}.x_proj"), &m.x_proj.weight),
            dt_proj: weight(ctx, &format!("{label}.dt_proj"), &m.dt_proj.weight),
            a_log_d: ctx.upload_f32(&format!("{label}.A_log_D"), &a_log_d),
            out_proj: weight(ctx, &format!("{label}.out_proj"), &m.out_proj.weight),
        }
    }

    /// The launches of `x += Mamba(two_norm(x))` over `len` tokens in the
    /// order given by `map`.
    #[allow(clippy::too_many_arguments)]
    pub fn dispatches(
        &self,
        ctx: &mut GpuContext,
        label: &str,
        cfg: &ModelConfig,
        len: usize,
        map: IndexMap,
        norm: BlockNorm<'_>,
        b: &MambaBuffers,
        x: &wgpu::Buffer,
    ) -> Result<Vec<Dispatch>, EngineError> {
        let run = LayerRun {
            label,
            cfg,
            len,
            map,
            b,
        };
        let mut out = Vec::with_capacity(6);
        self.norm_in_proj(ctx, &run, norm, x, &mut out)?;
        self.conv_x_proj(ctx, &run, &mut out)?;
        out.push(self.scan(ctx, &run)?);
        let di = cfg.d_inner();
        out.push(linear(
            ctx,
            format!("{label}.out_proj"),
            GemmShape::dense(len, cfg.d_model, di),
            &b.y,
            &self.out_proj,
            None,
            x,
            true,
        )?);
        Ok(out)
    }

    /// `xz = two_norm(x) @ in_proj.wᵀ`: one launch with the norm fused into
    /// the A-load where the shape takes it, else the norm's own launch and
    /// the GEMM.
    fn norm_in_proj(
        &self,
        ctx: &mut GpuContext,
        run: &LayerRun<'_>,
        norm: BlockNorm<'_>,
        x: &wgpu::Buffer,
        out: &mut Vec<Dispatch>,
    ) -> Result<(), EngineError> {
        let (label, b, d) = (run.label, run.b, run.cfg.d_model);
        let shape = GemmShape::dense(run.len, 2 * run.cfg.d_inner(), d);
        if prologue_fits(&shape) {
            let prologue = Prologue::Norm {
                params: norm.params,
                split: norm.split as u32,
                eps: norm.eps,
            };
            let label = format!("{label}.norm+in_proj");
            out.push(linear_fused(
                ctx,
                label,
                shape,
                x,
                &self.in_proj,
                None,
                &b.xz,
                false,
                prologue,
            )?);
            return Ok(());
        }
        let (split, eps) = (norm.split, norm.eps);
        out.push(two_norm(
            ctx,
            norm.label,
            run.len,
            d,
            split,
            eps,
            x,
            norm.params,
            &b.normed,
        )?);
        let label = format!("{label}.in_proj");
        out.push(linear(
            ctx,
            label,
            shape,
            &b.normed,
            &self.in_proj,
            None,
            &b.xz,
            false,
        )?);
        Ok(())
    }

    /// `dbc = u @ x_proj.wᵀ` with `u = silu(conv1d(xz[:, :di]))` (rows
    /// `2·di` apart) stored for the scan: one launch with the conv fused
    /// into the A-load where the shape takes it, else the conv's own launch
    /// and the GEMM.
    fn conv_x_proj(
        &self,
        ctx: &mut GpuContext,
        run: &LayerRun<'_>,
        out: &mut Vec<Dispatch>,
    ) -> Result<(), EngineError> {
        let (label, b, cfg) = (run.label, run.b, run.cfg);
        let di = cfg.d_inner();
        let ldbc = cfg.dt_rank + 2 * cfg.d_state;
        let shape = GemmShape {
            lda: (2 * di) as u32,
            ..GemmShape::dense(run.len, ldbc, di)
        };
        if prologue_fits(&shape) {
            let prologue = Prologue::Conv {
                wb: &self.conv_tap_major,
                taps: cfg.d_conv as u32,
                map: run.map,
                u: &b.u,
            };
            let label = format!("{label}.conv1d+x_proj");
            let w = &self.x_proj;
            out.push(linear_fused(
                ctx, label, shape, &b.xz, w, None, &b.dbc, false, prologue,
            )?);
            return Ok(());
        }
        out.push(conv1d_silu(
            ctx,
            format!("{label}.conv1d"),
            run.len,
            di,
            cfg.d_conv,
            2 * di,
            run.map,
            &b.xz,
            &self.conv_wb,
            &b.u,
        )?);
        let shape = GemmShape::dense(run.len, ldbc, di);
        let label = format!("{label}.x_proj");
        out.push(linear(
            ctx,
            label,
            shape,
            &b.u,
            &self.x_proj,
            None,
            &b.dbc,
            false,
        )?);
        Ok(())
    }

    /// The fused Δ projection, scan and gate into `y`, with its cost.
    fn scan(&self, ctx: &mut GpuContext, run: &LayerRun<'_>) -> Result<Dispatch, EngineError> {
        let (cfg, b) = (run.cfg, run.b);
        let shape = ScanShape {
            len: run.len,
            d_inner: cfg.d_inner(),
            n_state: cfg.d_state,
            dt_rank: cfg.dt_rank,
        };
        let buffers = ScanBuffers {
            xz: &b.xz,
            u: &b.u,
            dt_w: &self.dt_proj,
            dbc: &b.dbc,
            a_log_d: &self.a_log_d,
            out: &b.y,
        };
        let label = format!("{}.scan", run.label);
        let d = selective_scan(ctx, label, shape, run.map, buffers)?;
        Ok(d.with_cost(scan_cost(&shape, &self.dt_proj)))
    }
}

/// What every launch of one layer shares: its label, the model, the
/// sequence length and token order, and the scratch buffers.
struct LayerRun<'a> {
    label: &'a str,
    cfg: &'a ModelConfig,
    len: usize,
    map: IndexMap,
    b: &'a MambaBuffers,
}

/// The work and minimum traffic of the fused scan: per token and channel
/// Δ (`2·R` for the projection, its bias and a softplus of three
/// operations), `8·N` for the recurrence (`exp(Δ·A)`, `Δ·B·u`, the state
/// update and `y += s·C`, two each), the D skip and the `silu(g)` gate;
/// `exp(A_log)` once per channel and state. u, the gate half of xz, dbc,
/// `dt_proj.weight` in its device dtype, `[A_log | D | dt bias]` and the
/// output, each once.
pub fn scan_cost(s: &ScanShape, dt_w: &GpuWeight) -> Cost {
    let (l, di, n, r) = (
        s.len as f64,
        s.d_inner as f64,
        s.n_state as f64,
        s.dt_rank as f64,
    );
    let per_value = 2.0 * r + 4.0 + 8.0 * n + 2.0 + SILU_FLOPS + 1.0;
    let flops = l * di * per_value + 2.0 * di * n;
    let values = 3.0 * l * di + l * (r + 2.0 * n) + di * n + 2.0 * di;
    let bytes = values * F32_BYTES + di * r * dt_w.dtype.size() as f64;
    Cost::new(flops, bytes)
}
