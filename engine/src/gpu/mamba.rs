//! One Mamba layer on the GPU (the twin of `ops::mamba`): five launches that
//! take the normalised sequence and add the layer's output onto the
//! residual stream in place.
//!
//! ```text
//! xz  = u_ln @ in_proj.wᵀ                    gemm
//! u   = silu(conv1d(xz[:, :di]))             conv1d      (index map)
//! dbc = u @ x_proj.wᵀ                        gemm
//! y   = scan(softplus(dbc[:, :R] @ dt_proj.wᵀ + b), A, B, C, D)·silu(g)
//!                                            selective_scan (index map)
//! x  += y @ out_proj.wᵀ                      gemm (accumulate)
//! ```

use autograsp_loaders::{DType, MambaParams, ModelConfig, Param};

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::conv1d::conv1d_silu;
use crate::gpu::dispatch::Dispatch;
use crate::gpu::flip::IndexMap;
use crate::gpu::gemm::{GemmShape, linear};
use crate::gpu::selective_scan::{ScanBuffers, ScanShape, selective_scan};

/// A Mamba mixer's weights on the device. The four projections keep their
/// stored dtype (F16 where the device allows); the small per-channel
/// parameters are F32.
#[derive(Debug)]
pub struct GpuMamba {
    in_proj: GpuWeight,
    conv_wb: wgpu::Buffer,
    x_proj: GpuWeight,
    dt_proj: GpuWeight,
    a_log_d: wgpu::Buffer,
    out_proj: GpuWeight,
}

/// Scratch activations shared by every Mamba layer of a model, sized for
/// the longest sequence.
#[derive(Debug)]
pub struct MambaBuffers {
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
    /// Allocate for sequences of up to `max_len` tokens.
    pub fn new(ctx: &GpuContext, cfg: &ModelConfig, max_len: usize) -> Self {
        let di = cfg.d_inner();
        Self {
            xz: ctx.storage_f32("mamba.xz", max_len * 2 * di),
            u: ctx.storage_f32("mamba.u", max_len * di),
            dbc: ctx.storage_f32("mamba.dbc", max_len * (cfg.dt_rank + 2 * cfg.d_state)),
            y: ctx.storage_f32("mamba.y", max_len * di),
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
            x_proj: weight(ctx, &format!("{label}.x_proj"), &m.x_proj.weight),
            dt_proj: weight(ctx, &format!("{label}.dt_proj"), &m.dt_proj.weight),
            a_log_d: ctx.upload_f32(&format!("{label}.A_log_D"), &a_log_d),
            out_proj: weight(ctx, &format!("{label}.out_proj"), &m.out_proj.weight),
        }
    }

    /// The launches of `x += Mamba(normed)` over `len` tokens in the order
    /// given by `map`.
    #[allow(clippy::too_many_arguments)]
    pub fn dispatches(
        &self,
        ctx: &mut GpuContext,
        label: &str,
        cfg: &ModelConfig,
        len: usize,
        map: IndexMap,
        normed: &wgpu::Buffer,
        b: &MambaBuffers,
        x: &wgpu::Buffer,
    ) -> Result<Vec<Dispatch>, EngineError> {
        let (d, di, r, n) = (cfg.d_model, cfg.d_inner(), cfg.dt_rank, cfg.d_state);
        let ldbc = r + 2 * n;
        let mut out = Vec::with_capacity(5);
        out.push(linear(
            ctx,
            format!("{label}.in_proj"),
            GemmShape::dense(len, 2 * di, d),
            normed,
            &self.in_proj,
            None,
            &b.xz,
            false,
        )?);
        out.push(conv1d_silu(
            ctx,
            format!("{label}.conv1d"),
            len,
            di,
            cfg.d_conv,
            2 * di,
            map,
            &b.xz,
            &self.conv_wb,
            &b.u,
        )?);
        out.push(linear(
            ctx,
            format!("{label}.x_proj"),
            GemmShape::dense(len, ldbc, di),
            &b.u,
            &self.x_proj,
            None,
            &b.dbc,
            false,
        )?);
        out.push(selective_scan(
            ctx,
            format!("{label}.scan"),
            ScanShape {
                len,
                d_inner: di,
                n_state: n,
                dt_rank: r,
            },
            map,
            ScanBuffers {
                xz: &b.xz,
                u: &b.u,
                dt_w: &self.dt_proj,
                dbc: &b.dbc,
                a_log_d: &self.a_log_d,
                out: &b.y,
            },
        )?);
        out.push(linear(
            ctx,
            format!("{label}.out_proj"),
            GemmShape::dense(len, d, di),
            &b.y,
            &self.out_proj,
            None,
            x,
            true,
        )?);
        Ok(out)
    }
}
