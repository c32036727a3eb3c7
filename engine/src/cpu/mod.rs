//! The CPU decoder: MODEL.md's forward pass composed from [`crate::ops`],
//! walking the model plan ([`ModelPlan`]), with weights packed once and
//! every buffer allocated once per model at the plan's sizes.

use std::time::Instant;

use autograsp_loaders::plan::{
    BackbonePlan, ConvStep, DecoderStep, EncoderStep, HeadPlan, MapShape, ModelPlan, StageId,
    TokenPlan,
};
use autograsp_loaders::{LayerNormParams, ModelConfig, ModelWeights, Normalization};

use crate::error::EngineError;
use crate::ops::conv2d_fast::PackedConv;
use crate::ops::flip::{conditional_flip, flip};
use crate::ops::head::{action_head, unnormalize_actions};
use crate::ops::image_norm_fast::normalize_imagenet_fast;
use crate::ops::isa::Isa;
use crate::ops::layer_norm::NormParams;
use crate::ops::layer_norm_fast::{layer_norm_fast, two_norm_fast};
use crate::ops::linear::LinearWeights;
use crate::ops::mamba::MambaScratch;
use crate::ops::mamba_fast::{MambaFast, mamba_residual_fast};
use crate::ops::maxpool_fast::maxpool_3x3_s2_fast;
use crate::ops::scan_order::central_aware_scan;
use crate::ops::tokens::{gather_scan, normalize_proprio};
use crate::ops::tokens_fast::{TokenWeightsFast, assemble_tokens_fast};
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
    /// conv1 and conv2 for Winograd, where eligible (the stride-1 3×3 ones).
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
    plan: ModelPlan,
    isa: Isa,
    /// Whether eligible convolutions run through Winograd F(2,3).
    winograd: bool,
    stem: PackedConv,
    blocks: Vec<Block>,
    latent_proj: PackedConv,
    proprio_proj: PackedConv,
    image_proj: PackedConv,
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

impl Buffers {
    /// Every buffer at the size the plan gives it.
    fn new(plan: &ModelPlan) -> Self {
        let b = &plan.buffers;
        // The backbone's ping-pong buffers also hold the normalised frame.
        let act = b.largest_activation.max(b.frame);
        Self {
            image: vec![0.0; b.frame],
            x: vec![0.0; act],
            t0: vec![0.0; act],
            t1: vec![0.0; act],
            t2: vec![0.0; act],
            padded: vec![0.0; b.largest_padded_input],
            gathered: vec![0.0; b.features],
            hn: vec![0.0; b.history],
            seq: vec![0.0; b.sequence],
            normed: vec![0.0; b.sequence],
            mamba: MambaScratch::from_plan(&b.mamba),
            a_norm: vec![0.0; b.actions],
            actions: vec![0.0; b.actions],
        }
    }
}

impl CpuDecoder {
    /// Pack `weights` for the CPU and allocate every buffer; the kernels
    /// use the fastest instruction set this CPU has ([`Isa::detect`]).
    /// Weights that disagree with the plan of their configuration are an
    /// [`EngineError::Weights`] (a loaded model always agrees).
    pub fn new(weights: &ModelWeights) -> Result<Self, EngineError> {
        Self::with_isa(weights, Isa::detect())
    }

    /// [`CpuDecoder::new`] on a chosen instruction-set path (one this CPU
    /// lacks runs the portable path: [`crate::ops::kernels::kernels`]).
    pub fn with_isa(weights: &ModelWeights, isa: Isa) -> Result<Self, EngineError> {
        // The kernel table, chosen once (the generic one where this CPU
        // cannot run `isa`: the registry's fallback rule).
        let isa = isa.kernels().isa;
        let plan = ModelPlan::new(&weights.config)?;
        weights.check_plan(&plan)?;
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
        let (hf, wf) = plan.tokens.grid;
        Ok(Self {
            isa,
            winograd: true,
            stem: PackedConv::from_conv_bn(&bb.conv1),
            blocks,
            latent_proj: PackedConv::from_linear(&weights.latent_proj),
            proprio_proj: PackedConv::from_linear(&weights.proprio_proj),
            image_proj: PackedConv::from_linear(&weights.image_proj),
            pos_embed: weights.pos_embed.data.clone(),
            action_queries: weights.action_queries.data.clone(),
            encoder,
            decoder,
            head_norm: Norm::new(&weights.head_norm),
            action_head: LinearWeights::from_params(&weights.action_head),
            norm: weights.norm.clone(),
            scan_order: central_aware_scan(hf, wf),
            buf: Buffers::new(&plan),
            timing: StepTiming::default(),
            plan,
        })
    }

    /// Run the eligible 3×3 convolutions (stride 1, layers 1–4) through Winograd
    /// F(2,3) (`true`, the default) or the direct kernel.
    pub fn with_winograd(mut self, on: bool) -> Self {
        self.winograd = on;
        self
    }

    /// The model plan this decoder walks.
    pub fn plan(&self) -> &ModelPlan {
        &self.plan
    }

    /// The forward pass; with `trace`, every stage of the plan is copied
    /// out as well.
    fn forward(
        &mut self,
        input: &PolicyInput<'_>,
        mut trace: Option<&mut Trace>,
    ) -> Result<(), EngineError> {
        input.validate(&self.plan.config)?;
        let tr = &mut trace;
        let t0 = Instant::now();
        self.backbone(input.frame)?;
        record(tr, &self.plan, BackbonePlan::STAGE, &self.buf.x);
        let t1 = Instant::now();
        self.tokens(input)?;
        record(tr, &self.plan, TokenPlan::STAGE, &self.buf.seq);
        self.encode()?;
        record(tr, &self.plan, EncoderStep::STAGE, &self.buf.seq);
        let t2 = Instant::now();
        self.decode()?;
        let actions_from = self.plan.dims.l1 * self.plan.dims.d_model;
        record(
            tr,
            &self.plan,
            DecoderStep::STAGE,
            &self.buf.seq[actions_from..],
        );
        self.head()?;
        let [normalised, actions] = HeadPlan::STAGES;
        record(tr, &self.plan, normalised, &self.buf.a_norm);
        record(tr, &self.plan, actions, &self.buf.actions);
        let t3 = Instant::now();
        self.timing = StepTiming {
            backbone: (t1 - t0).as_secs_f64(),
            encoder: (t2 - t1).as_secs_f64(),
            decoder: (t3 - t2).as_secs_f64(),
        };
        Ok(())
    }

    /// Steps 1–2: normalise the frame and walk the backbone plan; the
    /// features end up in `buf.x` as `Hf×Wf×512`.
    fn backbone(&mut self, frame: &[u8]) -> Result<(), EngineError> {
        let (b, plan, isa) = (&mut self.buf, &self.plan.backbone, self.isa);
        let on = self.winograd;
        fn pick(w: &Option<WinogradConv>, on: bool) -> Option<&WinogradConv> {
            w.as_ref().filter(|_| on)
        }
        normalize_imagenet_fast(isa, frame, &mut b.image)?;
        run_conv(
            isa,
            (&self.stem, None),
            &plan.stem,
            &b.image,
            None,
            &mut b.padded,
            &mut b.t0,
        )?;
        let p = &plan.pool;
        let (i, o) = (p.input, p.output);
        let got = maxpool_3x3_s2_fast(isa, &b.t0[..i.len()], i.h, i.w, i.c, &mut b.x)?;
        check_side("maxpool", got, o)?;
        for (blk, step) in self.blocks.iter().zip(&plan.blocks) {
            let x = &b.x[..step.input.len()];
            run_conv(
                isa,
                (&blk.conv1, pick(&blk.wino[0], on)),
                &step.conv1,
                x,
                None,
                &mut b.padded,
                &mut b.t0,
            )?;
            let residual: &[f32] = match (&blk.downsample, &step.downsample) {
                (Some(ds), Some(s)) => {
                    run_conv(isa, (ds, None), s, x, None, &mut b.padded, &mut b.t1)?;
                    &b.t1[..s.output.len()]
                }
                _ => x,
            };
            let t0 = &b.t0[..step.conv1.output.len()];
            run_conv(
                isa,
                (&blk.conv2, pick(&blk.wino[1], on)),
                &step.conv2,
                t0,
                Some(residual),
                &mut b.padded,
                &mut b.t2,
            )?;
            std::mem::swap(&mut b.x, &mut b.t2);
        }
        Ok(())
    }

    /// Steps 3–4: scan order, projections and `pos_embed` into `buf.seq`.
    fn tokens(&mut self, input: &PolicyInput<'_>) -> Result<(), EngineError> {
        let (b, plan) = (&mut self.buf, &self.plan);
        let features = plan.backbone.output;
        gather_scan(
            &b.x[..features.len()],
            features.w,
            features.c,
            &self.scan_order,
            &mut b.gathered,
        )?;
        normalize_proprio(
            input.proprio,
            &self.norm.proprio_mean,
            &self.norm.proprio_std,
            &mut b.hn,
        )?;
        let weights = TokenWeightsFast {
            latent_proj: &self.latent_proj,
            proprio_proj: &self.proprio_proj,
            image_proj: &self.image_proj,
            pos_embed: &self.pos_embed,
        };
        let [l1, d] = plan.tokens.output;
        assemble_tokens_fast(
            self.isa,
            &weights,
            input.latent,
            &b.hn,
            plan.dims.history,
            &b.gathered,
            &mut b.seq[..l1 * d],
        )?;
        Ok(())
    }

    /// Step 5: N1 bidirectional blocks, `x = flip(x + Mamba(LN(x)))`.
    fn encode(&mut self) -> Result<(), EngineError> {
        let (b, plan) = (&mut self.buf, &self.plan);
        let (d, eps) = (plan.dims.d_model, plan.config.layer_norm_eps);
        for ((norm, mixer), step) in self.encoder.iter().zip(&plan.encoder) {
            let len = step.len;
            layer_norm_fast(
                self.isa,
                &b.seq,
                len,
                &norm.gamma,
                &norm.beta,
                eps,
                &mut b.normed,
            )?;
            mamba_residual_fast(self.isa, mixer, &b.normed, len, &mut b.mamba, &mut b.seq)?;
            flip(&mut b.seq[..len * d], len, d)?;
        }
        Ok(())
    }

    /// Step 6: append the action queries, then N2 prefix-bidirectional
    /// blocks, `x = cond_flip(x + Mamba(two_norm(x)))`.
    fn decode(&mut self) -> Result<(), EngineError> {
        let (b, plan) = (&mut self.buf, &self.plan);
        let (l1, l2, d) = (plan.dims.l1, plan.dims.l2, plan.dims.d_model);
        let eps = plan.config.layer_norm_eps;
        b.seq[l1 * d..l2 * d].copy_from_slice(&self.action_queries);
        for (layer, step) in self.decoder.iter().zip(&plan.decoder) {
            two_norm_fast(
                self.isa,
                &b.seq,
                step.len,
                step.prefix_len,
                layer.norm_feat.params(),
                layer.norm_act.params(),
                eps,
                &mut b.normed,
            )?;
            let mixer = &layer.mixer;
            mamba_residual_fast(
                self.isa,
                mixer,
                &b.normed,
                step.len,
                &mut b.mamba,
                &mut b.seq,
            )?;
            conditional_flip(&mut b.seq, step.prefix_len, d)?;
        }
        Ok(())
    }

    /// Step 7: head and un-normalisation into `buf.actions`.
    fn head(&mut self) -> Result<(), EngineError> {
        let (b, plan) = (&mut self.buf, &self.plan);
        let (l1, l2, d) = (plan.dims.l1, plan.dims.l2, plan.dims.d_model);
        action_head(
            &b.seq[l1 * d..l2 * d],
            plan.head.norm.rows,
            self.head_norm.params(),
            plan.config.layer_norm_eps,
            &self.action_head,
            &mut b.normed,
            &mut b.a_norm,
        )?;
        unnormalize_actions(
            &b.a_norm,
            &self.norm.action_mean,
            &self.norm.action_std,
            &mut b.actions,
        )?;
        Ok(())
    }
}

/// Copy stage `id` of the plan (the first values of `data`, as many as
/// the stage holds) into the trace, when there is one.
fn record(trace: &mut Option<&mut Trace>, plan: &ModelPlan, id: StageId, data: &[f32]) {
    if let (Some(tr), Some(stage)) = (trace.as_deref_mut(), plan.stage_of(id)) {
        tr.push(
            stage.name,
            stage.shape.clone(),
            data[..stage.len()].to_vec(),
        );
    }
}

/// One planned convolution: `out = [relu](conv(input) + bias [+ residual])`
/// at the step's sizes, through the Winograd form where one is given,
/// its output checked against the plan.
#[allow(clippy::too_many_arguments)]
fn run_conv(
    isa: Isa,
    (conv, winograd): (&PackedConv, Option<&WinogradConv>),
    step: &ConvStep,
    input: &[f32],
    residual: Option<&[f32]>,
    padded: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(), EngineError> {
    let (h, w) = (step.input.h, step.input.w);
    let got = conv2d_auto(
        isa,
        input,
        h,
        w,
        conv,
        winograd,
        residual,
        step.relu(),
        padded,
        out,
    )?;
    check_side("conv2d", got, step.output)
}

/// An op's `(rows, columns)` against the planned map.
fn check_side(
    op: &'static str,
    (h, w): (usize, usize),
    planned: MapShape,
) -> Result<(), EngineError> {
    if (h, w) == (planned.h, planned.w) {
        return Ok(());
    }
    Err(EngineError::shape(
        op,
        "output positions (the plan's rows × columns)",
        planned.h.saturating_mul(planned.w),
        h.saturating_mul(w),
    ))
}

impl Policy for CpuDecoder {
    fn config(&self) -> &ModelConfig {
        &self.plan.config
    }

    fn device(&self) -> String {
        format!(
            "cpu ({} threads, {}) kernels: {}",
            rayon::current_num_threads(),
            self.isa.name(),
            self.isa.kernels().describe()
        )
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        self.forward(input, None)?;
        Ok(Actions {
            chunk: self.plan.dims.chunk,
            joints: self.plan.dims.joints,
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

#[cfg(test)]
mod fixture_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use autograsp_loaders::init::random_weights;
    use autograsp_loaders::{ConfigError, DType};

    /// The tensor a refused decoder names.
    fn refused(w: &ModelWeights) -> String {
        match CpuDecoder::new(w) {
            Err(EngineError::Weights(m)) => m.tensor,
            Err(e) => panic!("expected a weights error, got {e}"),
            Ok(_) => panic!("weights that disagree with the plan were accepted"),
        }
    }

    #[test]
    fn weights_that_disagree_with_the_plan_are_refused() {
        let w = random_weights(&ModelConfig::tiny(), 3, DType::F32).unwrap();
        let dec = CpuDecoder::new(&w).unwrap();
        assert_eq!(dec.plan().backbone.blocks.len(), w.backbone.blocks.len());

        let mut bad = w.clone();
        bad.image_proj.weight.shape = vec![bad.config.d_model, 511];
        assert_eq!(refused(&bad), "image_proj.weight");
        let mut bad = w.clone();
        bad.backbone.blocks.pop();
        assert_eq!(refused(&bad), "backbone");
        let mut bad = w.clone();
        bad.backbone.blocks[2].conv1.stride = 1;
        assert_eq!(refused(&bad), "backbone.layer2.0.conv1.weight");
        let mut bad = w.clone();
        bad.backbone.blocks[4].downsample = None;
        assert_eq!(refused(&bad), "backbone.layer3.0.downsample");
        let mut bad = w.clone();
        bad.decoder[1].mixer.dt_proj.bias = None;
        assert_eq!(refused(&bad), "decoder.1.mixer.dt_proj.bias");
        let mut bad = w.clone();
        bad.encoder[0].mixer.a_log.data.pop();
        assert_eq!(refused(&bad), "encoder.0.mixer.A_log");
        let mut bad = w.clone();
        bad.norm.action_std.pop();
        assert_eq!(refused(&bad), "norm.action_std");
        let mut bad = w.clone();
        bad.encoder.pop();
        assert_eq!(refused(&bad), "encoder");
        let mut bad = w;
        bad.config.n_encoder_layers = 0;
        assert!(matches!(
            CpuDecoder::new(&bad),
            Err(EngineError::Config(ConfigError::OutOfRange {
                key: "n_encoder_layers",
                ..
            }))
        ));
    }
}
