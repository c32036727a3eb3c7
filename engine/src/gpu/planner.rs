//! The decoder's plan-time parts, in the order [`crate::gpu::GpuDecoder`]
//! runs them, each taking its shapes, sizes and names from the model plan
//! ([`ModelPlan`]): upload the weights ([`DeviceWeights::upload`]),
//! allocate the activations ([`Activations::allocate`]), then record each
//! stage's launches ([`Recorder::backbone_tokens`], [`Recorder::encoder`],
//! [`Recorder::decoder_head`]), one compute pass per [`PassStage`].

use autograsp_loaders::plan::{BlockStep, MapShape, Phase};
use autograsp_loaders::{
    BasicBlock, ConvBn, DType, LayerNormParams, MambaParams, ModelConfig, ModelPlan, ModelWeights,
};

use crate::error::EngineError;
use crate::gpu::context::GpuPlan;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::conv2d::{
    ConvRead, FusedDownsample, GpuConv, PooledMap, block_scale_bias, conv2d, conv2d_downsampled,
    conv2d_pooled, conv2d_rgb8, downsample_fits, pooled_reads_fit,
};
use crate::gpu::dispatch::Dispatch;
use crate::gpu::flip::IndexMap;
use crate::gpu::gemm::{GemmShape, linear};
use crate::gpu::head::{self, head};
use crate::gpu::layer_norm;
use crate::gpu::mamba::{BlockNorm, GpuMamba, MambaBuffers};
use crate::gpu::maxpool::maxpool3x3s2;
use crate::gpu::tokens::{GpuTokenParams, ImageProj, image_tokens, tokens};
use crate::ops::scan_order::central_aware_scan;

/// The compute passes of a step, in order; each is one stage of the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PassStage {
    /// Image normalisation, the ResNet, image_proj and token assembly.
    BackboneTokens,
    /// The encoder's Mamba blocks over the L1 tokens.
    Encoder,
    /// The decoder's Mamba blocks over the L2 tokens, then the head.
    DecoderHead,
}

impl PassStage {
    /// Every pass, in execution order.
    pub const ALL: [PassStage; 3] = [
        PassStage::BackboneTokens,
        PassStage::Encoder,
        PassStage::DecoderHead,
    ];

    /// The model plan's phases this pass runs, in order.
    pub fn phases(self) -> &'static [Phase] {
        match self {
            PassStage::BackboneTokens => &[Phase::Backbone, Phase::Tokens],
            PassStage::Encoder => &[Phase::Encoder],
            PassStage::DecoderHead => &[Phase::Decoder, Phase::Head],
        }
    }

    /// The pass's label (wgpu debug label): its phases' labels joined by
    /// `+`.
    pub fn label(self) -> &'static str {
        match self {
            PassStage::BackboneTokens => "backbone+tokens",
            PassStage::Encoder => "encoder",
            PassStage::DecoderHead => "decoder+head",
        }
    }

    /// The pass that runs `phase`.
    pub fn of(phase: Phase) -> PassStage {
        match phase {
            Phase::Backbone | Phase::Tokens => PassStage::BackboneTokens,
            Phase::Encoder => PassStage::Encoder,
            Phase::Decoder | Phase::Head => PassStage::DecoderHead,
        }
    }

    /// Position in [`PassStage::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Ping-pong activation buffers of the backbone: a block reads one and
/// needs at most three others (conv1 output, shortcut, block output).
const BACKBONE_SLOTS: usize = 4;

/// A slot of the backbone's buffers that `used` does not hold (there are
/// four and a block holds at most three at once).
fn free_slot(used: &[usize]) -> usize {
    (0..BACKBONE_SLOTS)
        .find(|i| !used.contains(i))
        .expect("a residual block holds at most three of the four backbone buffers")
}

/// A residual block's weights on the device, with the plan's step.
#[derive(Debug)]
struct BlockWeights {
    step: BlockStep,
    name: String,
    conv1: GpuConv,
    conv2: GpuConv,
    /// The shortcut conv and `[scale2 | bias2 | scale_ds | bias_ds]` for
    /// the launch that fuses it into conv2.
    downsample: Option<(GpuConv, wgpu::Buffer)>,
}

/// One Mamba block on the device: its (two-)norm's
/// `[gain0 | bias0 | gain1 | bias1]` and the mixer, with the plan's label,
/// length and norm split.
#[derive(Debug)]
pub struct MambaLayer {
    /// `encoder.{i}` or `decoder.{j}`.
    label: String,
    /// Its norm's launch label where the norm runs on its own.
    norm_label: String,
    /// Tokens it runs over.
    len: usize,
    /// Rows before this take the first gain/bias set.
    split: usize,
    norm: wgpu::Buffer,
    mixer: GpuMamba,
}

/// Where a Mamba block sits in the plan: its label, its norm launch's
/// name, its length and its norm split.
struct LayerPlace {
    label: String,
    norm_label: String,
    len: usize,
    split: usize,
}

impl MambaLayer {
    fn upload(
        ctx: &mut GpuContext,
        at: LayerPlace,
        norms: (&LayerNormParams, &LayerNormParams),
        mixer: &MambaParams,
    ) -> Self {
        let label = at.label;
        Self {
            norm: layer_norm::upload_params(ctx, &format!("{label}.norm"), norms.0, norms.1),
            mixer: GpuMamba::upload(ctx, &format!("{label}.mixer"), mixer),
            norm_label: at.norm_label,
            len: at.len,
            split: at.split,
            label,
        }
    }
}

/// Every weight of the model on the device, uploaded once at load.
#[derive(Debug)]
pub struct DeviceWeights {
    stem: GpuConv,
    blocks: Vec<BlockWeights>,
    image_proj: GpuWeight,
    image_proj_bias: wgpu::Buffer,
    tokens: GpuTokenParams,
    encoder: Vec<MambaLayer>,
    decoder: Vec<MambaLayer>,
    /// The learned action queries, copied into rows L1.. of x every step.
    pub queries: wgpu::Buffer,
    head: wgpu::Buffer,
}

fn upload_block(ctx: &mut GpuContext, step: &BlockStep, blk: &BasicBlock) -> BlockWeights {
    let name = step.id.prefix();
    let downsample = blk.downsample.as_ref().map(|ds: &ConvBn| {
        let conv = GpuConv::upload(ctx, &format!("{name}.downsample"), ds);
        let sb = block_scale_bias(ctx, &format!("{name}.conv2+downsample"), &blk.conv2, ds);
        (conv, sb)
    });
    BlockWeights {
        step: *step,
        conv1: GpuConv::upload(ctx, &format!("{name}.conv1"), &blk.conv1),
        conv2: GpuConv::upload(ctx, &format!("{name}.conv2"), &blk.conv2),
        downsample,
        name,
    }
}

impl DeviceWeights {
    /// Upload every weight of `w` (matmul and conv weights F16 where the
    /// context keeps F16), named by `plan`, which `w` has been checked
    /// against (`ModelWeights::check_plan`).
    pub fn upload(
        ctx: &mut GpuContext,
        w: &ModelWeights,
        plan: &ModelPlan,
    ) -> Result<Self, EngineError> {
        let d = &plan.dims;
        let bb = &w.backbone;
        let stem = GpuConv::upload(ctx, "backbone.conv1", &bb.conv1);
        let blocks = plan
            .backbone
            .blocks
            .iter()
            .zip(&bb.blocks)
            .map(|(step, blk)| upload_block(ctx, step, blk))
            .collect();
        let ip = &w.image_proj;
        let ip_bias = ip
            .bias
            .as_ref()
            .map(|b| b.data.clone())
            .unwrap_or_else(|| vec![0.0; d.d_model]);
        let scan = central_aware_scan(d.feat_h, d.feat_w);
        let encoder = plan
            .encoder
            .iter()
            .zip(&w.encoder)
            .map(|(s, b)| {
                let label = format!("encoder.{}", s.index);
                let at = LayerPlace {
                    norm_label: format!("{label}.norm"),
                    label,
                    len: s.len,
                    split: s.len,
                };
                MambaLayer::upload(ctx, at, (&b.norm, &b.norm), &b.mixer)
            })
            .collect();
        let decoder = plan
            .decoder
            .iter()
            .zip(&w.decoder)
            .map(|(s, b)| {
                let label = format!("decoder.{}", s.index);
                let at = LayerPlace {
                    norm_label: format!("{label}.two_norm"),
                    label,
                    len: s.len,
                    split: s.prefix_len,
                };
                MambaLayer::upload(ctx, at, (&b.norm_feat, &b.norm_act), &b.mixer)
            })
            .collect();
        Ok(Self {
            stem,
            blocks,
            image_proj: ctx.upload_weight(
                "image_proj",
                &ip.weight.data,
                ip.weight.dtype == DType::F16,
            ),
            image_proj_bias: ctx.upload_f32("image_proj.bias", &ip_bias),
            tokens: GpuTokenParams::upload(ctx, w, &scan)?,
            encoder,
            decoder,
            queries: ctx.upload_f32("action_queries", &w.action_queries.data),
            head: head::upload_params(ctx, w),
        })
    }
}

/// Every activation buffer a step uses, allocated once at load.
#[derive(Debug)]
pub struct Activations {
    /// The RGB8 frame, bytes packed four to a u32.
    pub frame: wgpu::Buffer,
    /// The latent then the proprio history.
    pub inputs: wgpu::Buffer,
    /// The backbone's ping-pong buffers (one ends up holding the features).
    backbone: Vec<wgpu::Buffer>,
    /// image_proj of every feature cell.
    image_proj: wgpu::Buffer,
    /// The residual stream `[L2, d]` (tokens, then the action queries).
    pub x: wgpu::Buffer,
    mamba: MambaBuffers,
    /// The head's `a_norm [k, J]` then `a [k, J]`.
    pub head_out: wgpu::Buffer,
}

impl Activations {
    /// Allocate the buffers `plan` sizes: the backbone's hold the largest
    /// of the frame and any activation map.
    pub fn allocate(ctx: &GpuContext, plan: &ModelPlan) -> Self {
        let b = &plan.buffers;
        let biggest = b.largest_activation.max(b.frame);
        Self {
            frame: ctx.storage("frame", b.frame.next_multiple_of(4)),
            inputs: ctx.storage_f32("inputs", plan.dims.latent_dim + b.history),
            backbone: (0..BACKBONE_SLOTS)
                .map(|i| ctx.storage_f32(&format!("backbone.act{i}"), biggest))
                .collect(),
            image_proj: ctx
                .storage_f32("image_proj.out", plan.dims.image_tokens * plan.dims.d_model),
            x: ctx.storage_f32("x", b.sequence),
            mamba: MambaBuffers::from_plan(ctx, b),
            head_out: ctx.storage_f32("head.out", 2 * b.actions),
        }
    }
}

/// Where a step's launches read and write: the context they are planned
/// on, the activations, and the pass being recorded.
pub struct Recorder<'a> {
    ctx: &'a mut GpuContext,
    plan: &'a ModelPlan,
    cfg: &'a ModelConfig,
    acts: &'a Activations,
    pass: Vec<Dispatch>,
}

impl<'a> Recorder<'a> {
    /// Record a new pass of `plan`'s launches over `acts`.
    pub fn new(ctx: &'a mut GpuContext, plan: &'a ModelPlan, acts: &'a Activations) -> Self {
        Self {
            ctx,
            plan,
            cfg: &plan.config,
            acts,
            pass: Vec::new(),
        }
    }

    /// The recorded launches, in order.
    pub fn finish(self) -> Vec<Dispatch> {
        self.pass
    }
}

/// The backbone's output: which of its buffers holds the features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Features {
    slot: usize,
}

impl Activations {
    /// The backbone buffer holding the `[Hf, Wf, 512]` features.
    pub fn features(&self, f: Features) -> &wgpu::Buffer {
        &self.backbone[f.slot]
    }
}

/// A feature map's place while the backbone is recorded: its buffer and
/// the plan's shape.
#[derive(Debug, Clone, Copy)]
struct Map {
    slot: usize,
    h: usize,
    w: usize,
}

impl Map {
    fn at(slot: usize, shape: MapShape) -> Self {
        Self {
            slot,
            h: shape.h,
            w: shape.w,
        }
    }
}

impl Recorder<'_> {
    /// Stage 1: the stem on the frame (normalised as it loads), the max
    /// pool, every residual block, then image_proj and token assembly. The
    /// discrete plan folds the max pool into the first block's reads
    /// (`Recorder::first_block_pooled`) where it fits: one launch fewer.
    pub fn backbone_tokens(&mut self, wts: &DeviceWeights) -> Result<Features, EngineError> {
        let bb = &self.plan.backbone;
        let acts = self.acts;
        let a = &acts.backbone;
        let (frame, stem) = (bb.stem.input, &wts.stem);
        let d = conv2d_rgb8(
            self.ctx,
            "backbone.image_norm+conv1",
            stem,
            frame.h,
            frame.w,
            &acts.frame,
            true,
            &a[0],
        )?;
        self.pass.push(d);
        let pool = bb.pool.input;
        let stem_out = Map::at(0, pool);
        let mut blocks = wts.blocks.iter();
        let mut map = match blocks.next() {
            Some(first) if self.fold_pool(first, stem_out) => {
                self.first_block_pooled(first, stem_out)?
            }
            first => {
                let dims = (pool.h, pool.w, pool.c);
                self.pass.push(maxpool3x3s2(
                    self.ctx,
                    "backbone.maxpool",
                    dims,
                    &a[0],
                    &a[1],
                )?);
                let pooled = Map::at(1, bb.pool.output);
                match first {
                    Some(blk) => self.block(blk, pooled)?,
                    None => pooled,
                }
            }
        };
        for blk in blocks {
            map = self.block(blk, map)?;
        }
        let features = Features { slot: map.slot };
        self.tokens(wts, features)?;
        Ok(features)
    }

    /// Whether the max pool folds into block `blk`'s reads of the stem's
    /// output `stem`: the discrete plan, a block with the identity
    /// shortcut whose conv1 takes a pooled input and whose conv2 a pooled
    /// residual ([`pooled_reads_fit`]).
    fn fold_pool(&self, blk: &BlockWeights, stem: Map) -> bool {
        let pre = Some((stem.h, stem.w));
        let (c1, mid) = (blk.step.conv1.input, blk.step.conv1.output);
        self.ctx.plan() == GpuPlan::Discrete
            && blk.downsample.is_none()
            && pooled_reads_fit(&blk.conv1, (c1.h, c1.w), pre, None)
            && pooled_reads_fit(&blk.conv2, (mid.h, mid.w), None, pre)
    }

    /// The first residual block on the max pool of the stem's output
    /// `stem`, taken as conv1 loads its input and as conv2's epilogue reads
    /// the shortcut (the identity of the pooled map), so the pool has no
    /// launch and no buffer of its own.
    fn first_block_pooled(&mut self, blk: &BlockWeights, stem: Map) -> Result<Map, EngineError> {
        let a = &self.acts.backbone;
        let name = &blk.name;
        let pooled = PooledMap {
            map: &a[stem.slot],
            h: stem.h,
            w: stem.w,
        };
        let (input, mid) = (blk.step.conv1.input, blk.step.conv1.output);
        let t = free_slot(&[stem.slot]);
        let c1 = conv2d_pooled(
            self.ctx,
            format!("{name}.maxpool+conv1"),
            &blk.conv1,
            input.h,
            input.w,
            ConvRead::Pooled(pooled),
            None,
            true,
            &a[t],
        )?;
        self.pass.push(c1);
        let out = free_slot(&[stem.slot, t]);
        let c2 = conv2d_pooled(
            self.ctx,
            format!("{name}.conv2+maxpool"),
            &blk.conv2,
            mid.h,
            mid.w,
            ConvRead::Map(&a[t]),
            Some(ConvRead::Pooled(pooled)),
            true,
            &a[out],
        )?;
        self.pass.push(c2);
        Ok(Map::at(out, blk.step.output))
    }

    /// One residual block on `x` (the plan's block input): conv1, then conv2 with the shortcut
    /// (computed inside conv2's launch where it fits, else as a launch of
    /// its own or the identity).
    fn block(&mut self, blk: &BlockWeights, x: Map) -> Result<Map, EngineError> {
        let acts = self.acts;
        let a = &acts.backbone;
        let name = &blk.name;
        let t = free_slot(&[x.slot]);
        let c1 = conv2d(
            self.ctx,
            format!("{name}.conv1"),
            &blk.conv1,
            x.h,
            x.w,
            &a[x.slot],
            None,
            true,
            &a[t],
        )?;
        self.pass.push(c1);
        let mid = Map::at(t, blk.step.conv1.output);
        let out = free_slot(&[x.slot, t]);
        match &blk.downsample {
            Some((ds, sb)) if downsample_fits(&blk.conv2, (mid.h, mid.w), ds, (x.h, x.w)) => {
                let fused = FusedDownsample {
                    conv: ds,
                    scale_bias: sb,
                    x: &a[x.slot],
                    h: x.h,
                    w: x.w,
                };
                let label = format!("{name}.conv2+downsample");
                let d = conv2d_downsampled(
                    self.ctx, label, &blk.conv2, mid.h, mid.w, &a[t], fused, true, &a[out],
                )?;
                self.pass.push(d);
                Ok(Map { slot: out, ..mid })
            }
            Some((ds, _)) => {
                let label = format!("{name}.downsample");
                let d = conv2d(
                    self.ctx, label, ds, x.h, x.w, &a[x.slot], None, false, &a[out],
                )?;
                self.pass.push(d);
                self.conv2(blk, x, mid, out)
            }
            None => self.conv2(blk, x, mid, x.slot),
        }
    }

    /// conv2 on `mid` (the block's conv1 output on `x`) with the shortcut
    /// in slot `residual` added, into a slot none of them holds.
    fn conv2(
        &mut self,
        blk: &BlockWeights,
        x: Map,
        mid: Map,
        residual: usize,
    ) -> Result<Map, EngineError> {
        let acts = self.acts;
        let a = &acts.backbone;
        let out = free_slot(&[x.slot, mid.slot, residual]);
        let label = format!("{}.conv2", blk.name);
        let d = conv2d(
            self.ctx,
            label,
            &blk.conv2,
            mid.h,
            mid.w,
            &a[mid.slot],
            Some(&a[residual]),
            true,
            &a[out],
        )?;
        self.pass.push(d);
        Ok(Map { slot: out, ..mid })
    }
}

impl Recorder<'_> {
    /// Stage 1, continued: image_proj over every feature cell, then the
    /// gather and token assembly into rows 0..L1 of x; in the discrete
    /// plan one launch for both ([`image_tokens`]).
    fn tokens(&mut self, wts: &DeviceWeights, features: Features) -> Result<(), EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        let ip = &self.plan.tokens.image_proj;
        let proj = ImageProj {
            weight: &wts.image_proj,
            bias: &wts.image_proj_bias,
        };
        if self.ctx.plan() == GpuPlan::Discrete {
            let feats = (acts.features(features), ip.in_features);
            let d = image_tokens(
                self.ctx,
                "image_proj+tokens",
                cfg,
                &wts.tokens,
                proj,
                feats,
                &acts.inputs,
                &acts.x,
            )?;
            self.pass.push(d);
            return Ok(());
        }
        let shape = GemmShape::dense(ip.rows, ip.out_features, ip.in_features);
        let ip = linear(
            self.ctx,
            "image_proj",
            shape,
            acts.features(features),
            proj.weight,
            Some(proj.bias),
            &acts.image_proj,
            false,
        )?;
        self.pass.push(ip);
        let t = tokens(
            self.ctx,
            "tokens",
            cfg,
            &wts.tokens,
            &acts.inputs,
            &acts.image_proj,
            &acts.x,
        )?;
        self.pass.push(t);
        Ok(())
    }

    /// `layers` over x, starting from token order `map` and flipping the
    /// L1 prefix after every block; returns the order they leave x in.
    fn mamba_stack(
        &mut self,
        layers: &[MambaLayer],
        mut map: IndexMap,
    ) -> Result<IndexMap, EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        for layer in layers {
            let norm = BlockNorm {
                params: &layer.norm,
                split: layer.split,
                eps: cfg.layer_norm_eps,
                label: &layer.norm_label,
            };
            let launches = layer.mixer.dispatches(
                self.ctx,
                &layer.label,
                cfg,
                layer.len,
                map,
                norm,
                &acts.mamba,
                &acts.x,
            )?;
            self.pass.extend(launches);
            map = map.flipped();
        }
        Ok(map)
    }

    /// Stage 2: the encoder over x's rows 0..L1 (identity order at
    /// first); returns the order it leaves them in.
    pub fn encoder(&mut self, wts: &DeviceWeights) -> Result<IndexMap, EngineError> {
        self.mamba_stack(&wts.encoder, IndexMap::identity(self.plan.dims.l1))
    }

    /// Stage 3: the decoder over all L2 rows (the L1 prefix in order
    /// `encoded`, the action queries after it), then the head on the k
    /// action rows after the prefix.
    pub fn decoder_head(
        &mut self,
        wts: &DeviceWeights,
        encoded: IndexMap,
    ) -> Result<(), EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        self.mamba_stack(&wts.decoder, encoded)?;
        let first_row = self.plan.dims.l1;
        let h = head(
            self.ctx,
            "head",
            cfg,
            first_row,
            &acts.x,
            &wts.head,
            &acts.head_out,
        )?;
        self.pass.push(h);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::PassStage;

    #[test]
    fn pass_labels_are_their_plan_phases_and_every_phase_has_its_pass() {
        for stage in PassStage::ALL {
            let joined: Vec<&str> = stage.phases().iter().map(|p| p.label()).collect();
            assert_eq!(stage.label(), joined.join("+"));
            assert!(stage.phases().iter().all(|&p| PassStage::of(p) == stage));
            assert_eq!(PassStage::ALL[stage.index()], stage);
        }
    }
}
