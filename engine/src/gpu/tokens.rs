//! Host side of `kernels/tokens.wgsl`: token assembly (the GPU twin of
//! `ops::tokens`). The portable plan runs the image projection beforehand
//! as a GEMM over every cell of the feature map, and this kernel gathers it
//! in central-aware scan order, computes the latent and proprio projections
//! and adds `pos_embed` ([`tokens`]). The discrete plan does it all in the
//! image_proj GEMM's launch ([`image_tokens`]): its epilogue writes each
//! cell's row to the cell's token row with `pos_embed` added, and
//! workgroups of its own compute the latent and proprio rows
//! (`kernels/common/token_rows.wgsl` is that part, shared by both).

use autograsp_loaders::{ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::dispatch::{Dispatch, LaunchSpec};
use crate::gpu::dtype::DeviceDType;
use crate::gpu::gemm::{GemmShape, TokenEpilogue, linear_tokens};
use crate::gpu::profile::{Cost, F32_BYTES};
use autograsp_kernels::tokens::Params;

const WG: u32 = 256;

/// Largest integer every smaller one of which an f32 holds exactly: the
/// token rows travel as f32 in the constants.
const F32_EXACT_INTEGERS: usize = 1 << 24;

/// The constant inputs of token assembly on the device.
#[derive(Debug)]
pub struct GpuTokenParams {
    /// The token constants ([`token_constants`]), F32.
    pub consts: wgpu::Buffer,
    /// Cell index `r*Wf + c` of each image token.
    pub scan: wgpu::Buffer,
}

/// The token constants both kernels read (`kernels/common/token_rows.wgsl`):
/// `latent_proj.weight [d, Z] | proprio_proj.weight [d, J+F] | latent bias
/// [d] | proprio bias [d] | proprio mean [J+F] | proprio std [J+F] |
/// pos_embed [L1, d] | token row of each cell [Hf·Wf]` (`p + 1 + s` for
/// the cell at place `s` of `scan`, as f32), zero-padded to whole vec4s. An
/// error where a token row would not be an exact f32 (more than 2^24
/// tokens) or `scan` does not visit every cell once.
pub fn token_constants(w: &ModelWeights, scan: &[(usize, usize)]) -> Result<Vec<f32>, EngineError> {
    let cfg = &w.config;
    let cells = cfg.image_tokens();
    if scan.len() != cells {
        return Err(EngineError::shape(
            "tokens",
            "scan-order cells",
            cells,
            scan.len(),
        ));
    }
    if cfg.l1() >= F32_EXACT_INTEGERS {
        let (most, got) = (F32_EXACT_INTEGERS - 1, cfg.l1());
        return Err(EngineError::shape("tokens", "tokens (at most)", most, got));
    }
    let bias =
        |l: &autograsp_loaders::Linear| l.bias.as_ref().map(|b| b.data.clone()).unwrap_or_default();
    let mut v: Vec<f32> = w
        .latent_proj
        .weight
        .data
        .iter()
        .chain(&w.proprio_proj.weight.data)
        .copied()
        .collect();
    v.extend(bias(&w.latent_proj));
    v.extend(bias(&w.proprio_proj));
    v.extend(&w.norm.proprio_mean);
    v.extend(&w.norm.proprio_std);
    v.extend(&w.pos_embed.data);
    let mut row = vec![None; cells];
    for (s, &(r, c)) in scan.iter().enumerate() {
        let cell = r * cfg.feat_w() + c;
        match row.get_mut(cell) {
            Some(slot @ None) => *slot = Some(cfg.history + 1 + s),
            Some(Some(_)) => {
                return Err(EngineError::shape("tokens", "visits of a scan cell", 1, 2));
            }
            None => {
                return Err(EngineError::shape(
                    "tokens",
                    "scan cell (below)",
                    cells,
                    cell,
                ));
            }
        }
    }
    v.extend(row.into_iter().map(|t| t.unwrap_or(0) as f32));
    v.resize(v.len().next_multiple_of(4), 0.0);
    Ok(v)
}

impl GpuTokenParams {
    /// Upload from the loaded weights and the scan order (`(row, col)`
    /// pairs, as `ops::scan_order::central_aware_scan` gives them).
    pub fn upload(
        ctx: &mut GpuContext,
        w: &ModelWeights,
        scan_order: &[(usize, usize)],
    ) -> Result<Self, EngineError> {
        let consts = token_constants(w, scan_order)?;
        let scan: Vec<u32> = scan_order
            .iter()
            .map(|&(r, c)| (r * w.config.feat_w() + c) as u32)
            .collect();
        Ok(Self {
            consts: ctx.upload_f32("tokens.consts", &consts),
            scan: ctx.upload_u32("tokens.scan", &scan),
        })
    }
}

/// Prepare token assembly into `out` (`[L1, d]`) from `inputs` (`z ++ h`)
/// and `img` (image_proj of every feature cell, raster order): the
/// portable plan's launch after the image_proj GEMM.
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
        &[inputs, &p.consts, &p.scan, img, out],
    )
    .map(|dsp| dsp.with_cost(tokens_cost(cfg)))
}

/// The image projection's weight and bias on the device.
#[derive(Debug, Clone, Copy)]
pub struct ImageProj<'a> {
    /// `image_proj.weight [d, 512]`, in its device dtype.
    pub weight: &'a GpuWeight,
    /// `image_proj.bias [d]`.
    pub bias: &'a wgpu::Buffer,
}

/// Prepare image_proj over every cell of `features` (`[Hf·Wf, channels]`)
/// and token assembly into the first L1 rows of `out` (`[L1.., d]`) as one
/// launch: the discrete plan's twin of the image_proj GEMM then
/// [`tokens`] (of `ops::linear` then `ops::tokens::assemble_tokens`).
#[allow(clippy::too_many_arguments)]
pub fn image_tokens(
    ctx: &mut GpuContext,
    label: impl Into<String>,
    cfg: &ModelConfig,
    p: &GpuTokenParams,
    proj: ImageProj<'_>,
    (features, channels): (&wgpu::Buffer, usize),
    inputs: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Dispatch, EngineError> {
    let shape = GemmShape::dense(cfg.image_tokens(), cfg.d_model, channels);
    let epilogue = TokenEpilogue {
        consts: &p.consts,
        inputs,
        latent: cfg.latent_dim as u32,
        proprio: cfg.proprio_width() as u32,
        history: cfg.history as u32,
    };
    let (w, bias) = (proj.weight, Some(proj.bias));
    linear_tokens(ctx, label, shape, features, w, bias, out, epilogue)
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
