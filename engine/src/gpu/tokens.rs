//! Host side of `kernels/tokens.wgsl`: token assembly (the GPU twin of
//! `ops::tokens`). The image projection runs beforehand as a GEMM over every
//! cell of the feature map; this kernel gathers it in central-aware scan
//! order, computes the latent and proprio projections and adds `pos_embed`.

use autograsp_loaders::{ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::profile::{Cost, F32_BYTES};
use autograsp_kernels::tokens::Params;

const WG: u32 = 256;

/// The constant inputs of token assembly on the device.
#[derive(Debug)]
pub struct GpuTokenParams {
    /// `latent_proj.weight [d, Z] | proprio_proj.weight [d, J+F]` (F32).
    pub weights: wgpu::Buffer,
    /// `latent bias | proprio bias | proprio mean | proprio std | pos_embed`.
    pub small: wgpu::Buffer,
    /// Cell index `r*Wf + c` of each image token.
    pub scan: wgpu::Buffer,
}

impl GpuTokenParams {
    /// Upload from the loaded weights and the scan order (`(row, col)`
    /// pairs, as `ops::scan_order::central_aware_scan` gives them).
    pub fn upload(
        ctx: &mut GpuContext,
        w: &ModelWeights,
        scan_order: &[(usize, usize)],
    ) -> Result<Self, EngineError> {
        let cfg = &w.config;
        if scan_order.len() != cfg.image_tokens() {
            let (want, got) = (cfg.image_tokens(), scan_order.len());
            return Err(EngineError::shape("tokens", "scan-order cells", want, got));
        }
        let weights: Vec<f32> = w
            .latent_proj
            .weight
            .data
            .iter()
            .chain(&w.proprio_proj.weight.data)
            .copied()
            .collect();
        let bias = |l: &autograsp_loaders::Linear| {
            l.bias.as_ref().map(|b| b.data.clone()).unwrap_or_default()
        };
        let mut small = bias(&w.latent_proj);
        small.extend(bias(&w.proprio_proj));
        small.extend(&w.norm.proprio_mean);
        small.extend(&w.norm.proprio_std);
        small.extend(&w.pos_embed.data);
        let scan: Vec<u32> = scan_order
            .iter()
            .map(|&(r, c)| (r * cfg.feat_w() + c) as u32)
            .collect();
        Ok(Self {
            weights: ctx.upload_f32("tokens.weights", &weights),
            small: ctx.upload_f32("tokens.small", &small),
            scan: ctx.upload_u32("tokens.scan", &scan),
        })
    }
}

/// Prepare token assembly into `out` (`[L1, d]`) from `inputs` (`z ++ h`)
/// and `img` (image_proj of every feature cell, raster order).
pub fn tokens(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    cfg: &ModelConfig,
    p: &GpuTokenParams,
    inputs: &wgpu::Buffer,
    img: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let params = Params {
        d: cfg.d_model as u32,
        latent: cfg.latent_dim as u32,
        proprio: cfg.proprio_width() as u32,
        history: cfg.history as u32,
        l1: cfg.l1() as u32,
        _pad0: 0,
        _pad1: 0,
        _pad2: 0,
    };
    Dispatch::new(
        ctx,
        LaunchSpec {
            entry: "main",
            dtype: DeviceDType::F32,
            constants: &[("WG", WG as f64)],
            label: label.into(),
            workgroups: ((cfg.l1() * cfg.d_model) as u32).div_ceil(WG),
        },
        &params,
        &[inputs, &p.weights, &p.small, &p.scan, img, out],
    )
    .map(|dsp| dsp.with_cost(tokens_cost(cfg)))
}

/// The work and minimum traffic of token assembly: the latent projection
/// (`2·d·Z` and the bias), the proprio projections of every history row
/// (normalisation `2·(J+F)`, `2·d·(J+F)` and the bias each) and `pos_embed`
/// added to every row; the inputs, both projection weights, the small
/// parameters, the scan order, the gathered image rows and the output.
pub fn tokens_cost(cfg: &ModelConfig) -> Cost {
    let d = cfg.d_model as f64;
    let (z, pw, hist) = (
        cfg.latent_dim as f64,
        cfg.proprio_width() as f64,
        cfg.history as f64,
    );
    let (l1, cells) = (cfg.l1() as f64, cfg.image_tokens() as f64);
    let flops = (2.0 * z + 1.0) * d + hist * (2.0 * pw + (2.0 * pw + 1.0) * d) + l1 * d;
    let values =
        (z + hist * pw) + d * (z + pw) + (2.0 * d + 2.0 * pw + l1 * d) + cells + cells * d + l1 * d;
    Cost::new(flops, values * F32_BYTES)
}
