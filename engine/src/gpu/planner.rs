//! The decoder's plan-time parts, in the order [`crate::gpu::GpuDecoder`]
//! runs them: upload the weights ([`DeviceWeights::upload`]), allocate the
//! activations ([`Activations::allocate`]), then record each stage's
//! launches ([`record_backbone_tokens`], [`record_encoder`],
//! [`record_decoder_head`]), one compute pass per [`PassStage`].

use autograsp_loaders::layout::FEATURE_CHANNELS;
use autograsp_loaders::{
    BasicBlock, ConvBn, DType, LayerNormParams, MambaParams, ModelConfig, ModelWeights,
};

use crate::error::EngineError;
use crate::gpu::context::{GpuContext, GpuWeight};
use crate::gpu::conv2d::{
    FusedDownsample, GpuConv, block_scale_bias, conv2d, conv2d_downsampled, conv2d_rgb8,
    downsample_fits,
};
use crate::gpu::dispatch::Dispatch;
use crate::gpu::flip::IndexMap;
use crate::gpu::gemm::{GemmShape, linear};
use crate::gpu::head::{self, head};
use crate::gpu::layer_norm;
use crate::gpu::mamba::{BlockNorm, GpuMamba, MambaBuffers};
use crate::gpu::maxpool::{maxpool3x3s2, pooled};
use crate::gpu::tokens::{GpuTokenParams, tokens};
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

    /// The pass's label (wgpu debug label and profile grouping).
    pub fn label(self) -> &'static str {
        match self {
            PassStage::BackboneTokens => "backbone+tokens",
            PassStage::Encoder => "encoder",
            PassStage::DecoderHead => "decoder+head",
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

/// A residual block's weights on the device.
#[derive(Debug)]
struct BlockWeights {
    name: String,
    conv1: GpuConv,
    conv2: GpuConv,
    /// The shortcut conv and `[scale2 | bias2 | scale_ds | bias_ds]` for
    /// the launch that fuses it into conv2.
    downsample: Option<(GpuConv, wgpu::Buffer)>,
}

/// One Mamba block's weights on the device: its (two-)norm's
/// `[gain0 | bias0 | gain1 | bias1]` and the mixer.
#[derive(Debug)]
pub struct MambaLayer {
    norm: wgpu::Buffer,
    mixer: GpuMamba,
}

impl MambaLayer {
    fn upload(
        ctx: &mut GpuContext,
        label: &str,
        norms: (&LayerNormParams, &LayerNormParams),
        mixer: &MambaParams,
    ) -> Self {
        Self {
            norm: layer_norm::upload_params(ctx, &format!("{label}.norm"), norms.0, norms.1),
            mixer: GpuMamba::upload(ctx, &format!("{label}.mixer"), mixer),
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

fn upload_block(ctx: &mut GpuContext, name: String, blk: &BasicBlock) -> BlockWeights {
    let downsample = blk.downsample.as_ref().map(|ds: &ConvBn| {
        let conv = GpuConv::upload(ctx, &format!("{name}.downsample"), ds);
        let sb = block_scale_bias(ctx, &format!("{name}.conv2+downsample"), &blk.conv2, ds);
        (conv, sb)
    });
    BlockWeights {
        conv1: GpuConv::upload(ctx, &format!("{name}.conv1"), &blk.conv1),
        conv2: GpuConv::upload(ctx, &format!("{name}.conv2"), &blk.conv2),
        downsample,
        name,
    }
}

impl DeviceWeights {
    /// Upload every weight of `w` (matmul and conv weights F16 where the
    /// context keeps F16).
    pub fn upload(ctx: &mut GpuContext, w: &ModelWeights) -> Result<Self, EngineError> {
        let cfg = &w.config;
        let bb = &w.backbone;
        let blocks = bb
            .blocks
            .iter()
            .enumerate()
            .map(|(bi, blk)| {
                upload_block(ctx, format!("backbone.layer{}.{}", bi / 2 + 1, bi % 2), blk)
            })
            .collect();
        let ip = &w.image_proj;
        let ip_bias = ip
            .bias
            .as_ref()
            .map(|b| b.data.clone())
            .unwrap_or_else(|| vec![0.0; cfg.d_model]);
        let scan = central_aware_scan(cfg.feat_h(), cfg.feat_w());
        let encoder = w
            .encoder
            .iter()
            .enumerate()
            .map(|(i, b)| {
                MambaLayer::upload(ctx, &format!("encoder.{i}"), (&b.norm, &b.norm), &b.mixer)
            })
            .collect();
        let decoder = w
            .decoder
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let norms = (&b.norm_feat, &b.norm_act);
                MambaLayer::upload(ctx, &format!("decoder.{i}"), norms, &b.mixer)
            })
            .collect();
        Ok(Self {
            stem: GpuConv::upload(ctx, "backbone.conv1", &bb.conv1),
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
    /// Allocate for `cfg`; the backbone's buffers take the largest of the
    /// frame and the stem's output.
    pub fn allocate(ctx: &GpuContext, cfg: &ModelConfig, weights: &DeviceWeights) -> Self {
        let (h, w) = (cfg.image_height, cfg.image_width);
        let biggest = weights.stem.shape(h, w).out_len().max(h * w * 3);
        Self {
            frame: ctx.storage("frame", (h * w * 3).next_multiple_of(4)),
            inputs: ctx.storage_f32("inputs", cfg.latent_dim + cfg.history * cfg.proprio_width()),
            backbone: (0..BACKBONE_SLOTS)
                .map(|i| ctx.storage_f32(&format!("backbone.act{i}"), biggest))
                .collect(),
            image_proj: ctx.storage_f32("image_proj.out", cfg.image_tokens() * cfg.d_model),
            x: ctx.storage_f32("x", cfg.l2() * cfg.d_model),
            mamba: MambaBuffers::new(ctx, cfg, cfg.l2()),
            head_out: ctx.storage_f32("head.out", 2 * cfg.chunk * cfg.joints),
        }
    }
}

/// Where a step's launches read and write: the context they are planned
/// on, the activations, and the pass being recorded.
pub struct Recorder<'a> {
    ctx: &'a mut GpuContext,
    cfg: &'a ModelConfig,
    acts: &'a Activations,
    pass: Vec<Dispatch>,
}

impl<'a> Recorder<'a> {
    /// Record a new pass over `acts`.
    pub fn new(ctx: &'a mut GpuContext, cfg: &'a ModelConfig, acts: &'a Activations) -> Self {
        Self {
            ctx,
            cfg,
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

/// A feature map's place while the backbone is recorded.
#[derive(Debug, Clone, Copy)]
struct Map {
    slot: usize,
    h: usize,
    w: usize,
}

impl Recorder<'_> {
    /// Stage 1: the stem on the frame (normalised as it loads), the max
    /// pool, every residual block, then image_proj and token assembly.
    pub fn backbone_tokens(&mut self, wts: &DeviceWeights) -> Result<Features, EngineError> {
        let cfg = self.cfg;
        let (h, w) = (cfg.image_height, cfg.image_width);
        let acts = self.acts;
        let a = &acts.backbone;
        let stem = &wts.stem;
        let s = stem.shape(h, w);
        let d = conv2d_rgb8(
            self.ctx,
            "backbone.image_norm+conv1",
            stem,
            h,
            w,
            &acts.frame,
            true,
            &a[0],
        )?;
        self.pass.push(d);
        let dims = (s.ho(), s.wo(), stem.cout);
        self.pass.push(maxpool3x3s2(
            self.ctx,
            "backbone.maxpool",
            dims,
            &a[0],
            &a[1],
        )?);
        let (ph, pw) = pooled(s.ho(), s.wo());
        let mut map = Map {
            slot: 1,
            h: ph,
            w: pw,
        };
        for blk in &wts.blocks {
            map = self.block(blk, map)?;
        }
        if (map.h, map.w) != (cfg.feat_h(), cfg.feat_w()) {
            return Err(EngineError::Gpu(format!(
                "backbone output {}×{} disagrees with the configuration's {}×{}",
                map.h,
                map.w,
                cfg.feat_h(),
                cfg.feat_w()
            )));
        }
        let features = Features { slot: map.slot };
        self.tokens(wts, features)?;
        Ok(features)
    }

    /// One residual block on `x`: conv1, then conv2 with the shortcut
    /// (computed inside conv2's launch where it fits, else as a launch of
    /// its own or the identity).
    fn block(&mut self, blk: &BlockWeights, x: Map) -> Result<Map, EngineError> {
        let acts = self.acts;
        let a = &acts.backbone;
        let name = &blk.name;
        let s1 = blk.conv1.shape(x.h, x.w);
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
        let mid = Map {
            slot: t,
            h: s1.ho(),
            w: s1.wo(),
        };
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

/// The Mamba blocks of one stage: where their labels start, what their
/// norm launch is called where it runs on its own, and how many tokens
/// they see.
#[derive(Debug, Clone, Copy)]
struct MambaStack {
    prefix: &'static str,
    norm: &'static str,
    len: usize,
}

impl Recorder<'_> {
    /// Stage 1, continued: image_proj over every feature cell, then the
    /// gather and token assembly into rows 0..L1 of x.
    fn tokens(&mut self, wts: &DeviceWeights, features: Features) -> Result<(), EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        let shape = GemmShape::dense(cfg.image_tokens(), cfg.d_model, FEATURE_CHANNELS);
        let ip = linear(
            self.ctx,
            "image_proj",
            shape,
            acts.features(features),
            &wts.image_proj,
            Some(&wts.image_proj_bias),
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

    /// `layers` over the first `stack.len` rows of x, starting from token
    /// order `map` and flipping the L1 prefix after every block; returns
    /// the order they leave x in.
    fn mamba_stack(
        &mut self,
        stack: MambaStack,
        layers: &[MambaLayer],
        mut map: IndexMap,
    ) -> Result<IndexMap, EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        for (i, layer) in layers.iter().enumerate() {
            let label = format!("{}.{i}", stack.prefix);
            let norm = BlockNorm {
                params: &layer.norm,
                split: cfg.l1(),
                eps: cfg.layer_norm_eps,
                label: &format!("{label}.{}", stack.norm),
            };
            let launches = layer.mixer.dispatches(
                self.ctx,
                &label,
                cfg,
                stack.len,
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
        let stack = MambaStack {
            prefix: "encoder",
            norm: "norm",
            len: self.cfg.l1(),
        };
        self.mamba_stack(stack, &wts.encoder, IndexMap::identity(self.cfg.l1()))
    }

    /// Stage 3: the decoder over all L2 rows (the L1 prefix in order
    /// `encoded`, the action queries after it), then the head on the k
    /// action rows.
    pub fn decoder_head(
        &mut self,
        wts: &DeviceWeights,
        encoded: IndexMap,
    ) -> Result<(), EngineError> {
        let (cfg, acts) = (self.cfg, self.acts);
        let stack = MambaStack {
            prefix: "decoder",
            norm: "two_norm",
            len: cfg.l2(),
        };
        self.mamba_stack(stack, &wts.decoder, encoded)?;
        let h = head(
            self.ctx,
            "head",
            cfg,
            cfg.l1(),
            &acts.x,
            &wts.head,
            &acts.head_out,
        )?;
        self.pass.push(h);
        Ok(())
    }
}
