//! The CPU decoder: MODEL.md's forward pass composed from [`crate::ops`],
//! with weights packed once and every buffer allocated once per model.

use std::time::Instant;

use autograsp_loaders::{LayerNormParams, ModelConfig, ModelWeights, Normalization};

use crate::error::EngineError;
use crate::ops::conv2d::checked_out_size;
use crate::ops::conv2d_fast::{PackedConv, conv2d_fast};
use crate::ops::flip::{conditional_flip, flip};
use crate::ops::head::{action_head, unnormalize_actions};
use crate::ops::image_norm::normalize_imagenet;
use crate::ops::isa::Isa;
use crate::ops::layer_norm::{NormParams, layer_norm, two_norm};
use crate::ops::linear::LinearWeights;
use crate::ops::mamba::MambaScratch;
use crate::ops::mamba_fast::{MambaFast, mamba_residual_fast};
use crate::ops::maxpool_fast::maxpool_3x3_s2_fast;
use crate::ops::scan_order::central_aware_scan;
use crate::ops::tokens::{TokenWeights, assemble_tokens, gather_scan, normalize_proprio};
use crate::ops::winograd::{WinogradConv, conv2d_auto};
use crate::policy::{Actions, Policy, PolicyInput, StepTiming};
use crate::trace::Trace;

/// LayerNorm parameters owned by the CPU model.
#[derive(Debug, Clone)]
struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Norm {
    fn new(p: &LayerNormParams) -> Self {
        Self {
            gamma: p.weight.data.clone(),
            beta: p.bias.data.clone(),
        }
    }

    fn params(&self) -> NormParams<'_> {
        NormParams {
            gamma: &self.gamma,
            beta: &self.beta,
        }
    }
}

#[derive(Debug, Clone)]
struct Block {
    conv1: PackedConv,
    conv2: PackedConv,
    downsample: Option<PackedConv>,
    /// conv1 and conv2 for Winograd, where eligible (layers 1–3).
    wino: [Option<WinogradConv>; 2],
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    norm_feat: Norm,
    norm_act: Norm,
    mixer: MambaFast,
}

/// Every activation buffer of one step, allocated at construction.
#[derive(Debug, Default)]
struct Buffers {
    image: Vec<f32>,
    x: Vec<f32>,
    t0: Vec<f32>,
    t1: Vec<f32>,
    t2: Vec<f32>,
    /// The padded copy of a convolution's input.
    padded: Vec<f32>,
    gathered: Vec<f32>,
    hn: Vec<f32>,
    seq: Vec<f32>,
    normed: Vec<f32>,
    mamba: MambaScratch,
    a_norm: Vec<f32>,
    actions: Vec<f32>,
}

/// The decoder on the CPU: the reference the GPU path is checked against and
/// the fallback where no GPU exists. Convolutions and the Mamba projections
/// run the packed direct kernels of [`crate::ops::conv2d_fast`] (AVX-512,
/// AVX2+FMA or portable, picked at construction) on the rayon threads of
/// the pool the decoder is called from; each is tested against its
/// reference op in `crate::ops`.
pub struct CpuDecoder {
    cfg: ModelConfig,
    isa: Isa,
    winograd: bool,
    stem: PackedConv,
    blocks: Vec<Block>,
    latent_proj: LinearWeights,
    proprio_proj: LinearWeights,
    image_proj: LinearWeights,
    pos_embed: Vec<f32>,
    action_queries: Vec<f32>,
    encoder: Vec<(Norm, MambaFast)>,
    decoder: Vec<DecoderLayer>,
    head_norm: Norm,
    action_head: LinearWeights,
    norm: Normalization,
    scan_order: Vec<(usize, usize)>,
    buf: Buffers,
    timing: StepTiming,
}

impl CpuDecoder {
    /// Pack `weights` for the CPU and allocate every buffer; the kernels
    /// use the fastest instruction set this CPU has ([`Isa::detect`]).
    pub fn new(weights: &ModelWeights) -> Self {
        Self::with_isa(weights, Isa::detect())
    }

    /// [`CpuDecoder::new`] on a chosen instruction-set path (one this CPU
    /// lacks runs the portable path).
    pub fn with_isa(weights: &ModelWeights, isa: Isa) -> Self {
        let isa = if isa.is_available() {
            isa
        } else {
            Isa::Portable
        };
        let cfg = weights.config.clone();
        let bb = &weights.backbone;
        let blocks: Vec<Block> = bb
            .blocks
            .iter()
            .map(|b| Block {
                conv1: PackedConv::from_conv_bn(&b.conv1),
                conv2: PackedConv::from_conv_bn(&b.conv2),
                downsample: b.downsample.as_ref().map(PackedConv::from_conv_bn),
                wino: [&b.conv1, &b.conv2].map(WinogradConv::from_conv_bn),
            })
            .collect();
        let stem = PackedConv::from_conv_bn(&bb.conv1);
        let encoder: Vec<(Norm, MambaFast)> = weights
            .encoder
            .iter()
            .map(|b| (Norm::new(&b.norm), MambaFast::from_params(&b.mixer)))
            .collect();
        let decoder: Vec<DecoderLayer> = weights
            .decoder
            .iter()
            .map(|b| DecoderLayer {
                norm_feat: Norm::new(&b.norm_feat),
                norm_act: Norm::new(&b.norm_act),
                mixer: MambaFast::from_params(&b.mixer),
            })
            .collect();

        let (h, w) = (cfg.image_height, cfg.image_width);
        let sizes = backbone_sizes(&stem, &blocks, h, w);
        let max_act = sizes.max_act;
        let d = cfg.d_model;
        let buf = Buffers {
            image: vec![0.0; h * w * 3],
            x: vec![0.0; max_act],
            t0: vec![0.0; max_act],
            t1: vec![0.0; max_act],
            t2: vec![0.0; max_act],
            padded: vec![0.0; sizes.max_padded],
            gathered: vec![0.0; cfg.image_tokens() * autograsp_loaders::layout::FEATURE_CHANNELS],
            hn: vec![0.0; cfg.history * cfg.proprio_width()],
            seq: vec![0.0; cfg.l2() * d],
            normed: vec![0.0; cfg.l2() * d],
            mamba: MambaScratch::with_dims(cfg.d_inner(), cfg.dt_rank, cfg.d_state, cfg.l2()),
            a_norm: vec![0.0; cfg.chunk * cfg.joints],
            actions: vec![0.0; cfg.chunk * cfg.joints],
        };
        Self {
            isa,
            winograd: true,
            stem,
            blocks,
            latent_proj: LinearWeights::from_params(&weights.latent_proj),
            proprio_proj: LinearWeights::from_params(&weights.proprio_proj),
            image_proj: LinearWeights::from_params(&weights.image_proj),
            pos_embed: weights.pos_embed.data.clone(),
            action_queries: weights.action_queries.data.clone(),
            encoder,
            decoder,
            head_norm: Norm::new(&weights.head_norm),
            action_head: LinearWeights::from_params(&weights.action_head),
            norm: weights.norm.clone(),
            scan_order: central_aware_scan(cfg.feat_h(), cfg.feat_w()),
            buf,
            timing: StepTiming::default(),
            cfg,
        }
    }

    /// Run the eligible 3×3 convolutions (layers 1–3) through Winograd
    /// F(2,3) (`true`, the default) or the direct kernel.
    pub fn with_winograd(mut self, on: bool) -> Self {
        self.winograd = on;
        self
    }

    /// The forward pass; with `trace`, every stage is copied out as well.
    fn forward(
        &mut self,
        input: &PolicyInput<'_>,
        mut trace: Option<&mut Trace>,
    ) -> Result<(), EngineError> {
        input.validate(&self.cfg)?;
        let t0 = Instant::now();
        let (hf, wf) = self.backbone(input.frame)?;
        if hf * wf != self.cfg.image_tokens() {
            return Err(EngineError::InputShape {
                name: "backbone feature map (image tokens)",
                expected: self.cfg.image_tokens(),
                actual: hf * wf,
            });
        }
        let c = autograsp_loaders::layout::FEATURE_CHANNELS;
        if let Some(tr) = trace.as_deref_mut() {
            tr.push(
                "features",
                vec![hf, wf, c],
                self.buf.x[..hf * wf * c].to_vec(),
            );
        }
        let t1 = Instant::now();
        self.tokens(input, hf, wf);
        let (l1, d) = (self.cfg.l1(), self.cfg.d_model);
        if let Some(tr) = trace.as_deref_mut() {
            tr.push("tokens", vec![l1, d], self.buf.seq[..l1 * d].to_vec());
        }
        self.encode()?;
        if let Some(tr) = trace.as_deref_mut() {
            tr.push("encoded", vec![l1, d], self.buf.seq[..l1 * d].to_vec());
        }
        let t2 = Instant::now();
        self.decode()?;
        let (l2, k, j) = (self.cfg.l2(), self.cfg.chunk, self.cfg.joints);
        if let Some(tr) = trace.as_deref_mut() {
            tr.push(
                "action_tokens",
                vec![k, d],
                self.buf.seq[l1 * d..l2 * d].to_vec(),
            );
        }
        self.head();
        if let Some(tr) = trace {
            tr.push("actions_norm", vec![k, j], self.buf.a_norm.clone());
            tr.push("actions", vec![k, j], self.buf.actions.clone());
        }
        let t3 = Instant::now();
        self.timing = StepTiming {
            backbone: (t1 - t0).as_secs_f64(),
            encoder: (t2 - t1).as_secs_f64(),
            decoder: (t3 - t2).as_secs_f64(),
        };
        Ok(())
    }

    /// Steps 1–2: normalise the frame and run ResNet-18; the features end up
    /// in `buf.x` as `Hf×Wf×512`. Returns `(Hf, Wf)`.
    fn backbone(&mut self, frame: &[u8]) -> Result<(usize, usize), EngineError> {
        let b = &mut self.buf;
        let (mut h, mut w) = (self.cfg.image_height, self.cfg.image_width);
        normalize_imagenet(frame, &mut b.image);
        let isa = self.isa;
        let (sh, sw) = conv2d_fast(
            isa,
            &b.image,
            h,
            w,
            &self.stem,
            None,
            true,
            &mut b.padded,
            &mut b.t0,
        )?;
        let mut c = self.stem.cout;
        (h, w) = maxpool_3x3_s2_fast(isa, &b.t0[..sh * sw * c], sh, sw, c, &mut b.x)?;
        for blk in &self.blocks {
            let x = &b.x[..h * w * c];
            let (oh, ow) = conv2d_auto(
                isa,
                x,
                h,
                w,
                &blk.conv1,
                blk.wino[0].as_ref().filter(|_| self.winograd),
                None,
                true,
                &mut b.padded,
                &mut b.t0,
            )?;
            let co = blk.conv1.cout;
            let residual: &[f32] = match &blk.downsample {
                Some(ds) => {
                    conv2d_fast(isa, x, h, w, ds, None, false, &mut b.padded, &mut b.t1)?;
                    &b.t1[..oh * ow * co]
                }
                None => x,
            };
            let t0 = &b.t0[..oh * ow * co];
            conv2d_auto(
                isa,
                t0,
                oh,
                ow,
                &blk.conv2,
                blk.wino[1].as_ref().filter(|_| self.winograd),
                Some(residual),
                true,
                &mut b.padded,
                &mut b.t2,
            )?;
            std::mem::swap(&mut b.x, &mut b.t2);
            (h, w, c) = (oh, ow, co);
        }
        Ok((h, w))
    }

    /// Steps 3–4: scan order, projections and `pos_embed` into `buf.seq`.
    fn tokens(&mut self, input: &PolicyInput<'_>, hf: usize, wf: usize) {
        let b = &mut self.buf;
        let c = autograsp_loaders::layout::FEATURE_CHANNELS;
        gather_scan(
            &b.x[..hf * wf * c],
            wf,
            c,
            &self.scan_order,
            &mut b.gathered,
        );
        normalize_proprio(
            input.proprio,
            &self.norm.proprio_mean,
            &self.norm.proprio_std,
            &mut b.hn,
        );
        let weights = TokenWeights {
            latent_proj: &self.latent_proj,
            proprio_proj: &self.proprio_proj,
            image_proj: &self.image_proj,
            pos_embed: &self.pos_embed,
        };
        let l1 = self.cfg.l1();
        assemble_tokens(
            &weights,
            input.latent,
            &b.hn,
            self.cfg.history,
            &b.gathered,
            &mut b.seq[..l1 * self.cfg.d_model],
        );
    }

    /// Step 5: N1 bidirectional blocks, `x = flip(x + Mamba(LN(x)))`.
    fn encode(&mut self) -> Result<(), EngineError> {
        let (l1, d, eps) = (self.cfg.l1(), self.cfg.d_model, self.cfg.layer_norm_eps);
        let b = &mut self.buf;
        for (norm, mixer) in &self.encoder {
            layer_norm(&b.seq, l1, &norm.gamma, &norm.beta, eps, &mut b.normed);
            mamba_residual_fast(self.isa, mixer, &b.normed, l1, &mut b.mamba, &mut b.seq)?;
            flip(&mut b.seq[..l1 * d], l1, d);
        }
        Ok(())
    }

    /// Step 6: append the action queries, then N2 prefix-bidirectional
    /// blocks, `x = cond_flip(x + Mamba(two_norm(x)))`.
    fn decode(&mut self) -> Result<(), EngineError> {
        let (l1, l2, d, eps) = (
            self.cfg.l1(),
            self.cfg.l2(),
            self.cfg.d_model,
            self.cfg.layer_norm_eps,
        );
        let b = &mut self.buf;
        b.seq[l1 * d..l2 * d].copy_from_slice(&self.action_queries);
        for layer in &self.decoder {
            two_norm(
                &b.seq,
                l2,
                l1,
                layer.norm_feat.params(),
                layer.norm_act.params(),
                eps,
                &mut b.normed,
            );
            let mixer = &layer.mixer;
            mamba_residual_fast(self.isa, mixer, &b.normed, l2, &mut b.mamba, &mut b.seq)?;
            conditional_flip(&mut b.seq, l1, d);
        }
        Ok(())
    }

    /// Step 7: head and un-normalisation into `buf.actions`.
    fn head(&mut self) {
        let (l1, l2, d, k) = (
            self.cfg.l1(),
            self.cfg.l2(),
            self.cfg.d_model,
            self.cfg.chunk,
        );
        let b = &mut self.buf;
        action_head(
            &b.seq[l1 * d..l2 * d],
            k,
            self.head_norm.params(),
            self.cfg.layer_norm_eps,
            &self.action_head,
            &mut b.normed,
            &mut b.a_norm,
        );
        unnormalize_actions(
            &b.a_norm,
            &self.norm.action_mean,
            &self.norm.action_std,
            &mut b.actions,
        );
    }
}

/// The largest buffer the backbone needs at some layer.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct BackboneSizes {
    /// Values of the largest activation (any convolution's output, and the
    /// normalised frame).
    max_act: usize,
    /// Values of the largest zero-bordered copy of a padded input.
    max_padded: usize,
}

/// Walk the whole backbone for an `h×w` frame and record the largest
/// activation and im2col matrix of any layer (the stem's output is not the
/// largest for small frames: a 1×1 frame ends with a 1×1×512 map).
/// Sizes that cannot be computed (a side smaller than a padded kernel) stop
/// the walk; the forward pass then reports the error from the op.
fn backbone_sizes(stem: &PackedConv, blocks: &[Block], h: usize, w: usize) -> BackboneSizes {
    let mut sizes = BackboneSizes {
        max_act: h.saturating_mul(w).saturating_mul(stem.cin),
        max_padded: 0,
    };
    // `None` once a size cannot be computed; what was seen so far stays.
    let _ = walk_backbone(stem, blocks, h, w, &mut sizes);
    sizes
}

fn walk_backbone(
    stem: &PackedConv,
    blocks: &[Block],
    h: usize,
    w: usize,
    sizes: &mut BackboneSizes,
) -> Option<()> {
    let mut visit = |c: &PackedConv, h: usize, w: usize| -> Option<(usize, usize)> {
        let (oh, ow) = (
            checked_out_size(h, c.kernel, c.stride, c.pad)?,
            checked_out_size(w, c.kernel, c.stride, c.pad)?,
        );
        let positions = oh.checked_mul(ow)?;
        let (ph, pw) = (h.checked_add(2 * c.pad)?, w.checked_add(2 * c.pad)?);
        let padded = ph.checked_mul(pw)?.checked_mul(c.cin)?;
        sizes.max_padded = sizes.max_padded.max(padded);
        sizes.max_act = sizes.max_act.max(positions.checked_mul(c.cout)?);
        Some((oh, ow))
    };
    let (sh, sw) = visit(stem, h, w)?;
    // The max-pool's output is smaller than its input: nothing to record.
    let (mut h, mut w) = (
        checked_out_size(sh, 3, 2, 1)?,
        checked_out_size(sw, 3, 2, 1)?,
    );
    for blk in blocks {
        let (oh, ow) = visit(&blk.conv1, h, w)?;
        if let Some(ds) = &blk.downsample {
            visit(ds, h, w)?;
        }
        visit(&blk.conv2, oh, ow)?;
        (h, w) = (oh, ow);
    }
    Some(())
}

impl Policy for CpuDecoder {
    fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn device(&self) -> String {
        format!(
            "cpu ({} threads, {})",
            rayon::current_num_threads(),
            self.isa.name()
        )
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        self.forward(input, None)?;
        Ok(Actions {
            chunk: self.cfg.chunk,
            joints: self.cfg.joints,
            values: self.buf.actions.clone(),
        })
    }

    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        let mut trace = Trace::default();
        self.forward(input, Some(&mut trace))?;
        Ok(trace)
    }

    fn last_timing(&self) -> Option<StepTiming> {
        Some(self.timing)
    }
}
