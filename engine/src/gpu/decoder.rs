//! The whole VTM-VAE decoder on the GPU, planned once at load: every weight
//! uploaded, every activation buffer, uniform block, pipeline and bind group
//! created in [`GpuDecoder::new`]. A step writes the frame and the
//! proprio/latent inputs, encodes three compute passes (backbone + tokens,
//! encoder, decoder + head) into one command buffer, submits it once and
//! reads back the `k×J` actions (plus the traced stages when asked).

use std::time::Instant;

use autograsp_loaders::{DType, ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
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
use crate::gpu::profile::{KernelTime, Profile};
use crate::gpu::tokens::{GpuTokenParams, tokens};
use crate::ops::scan_order::central_aware_scan;
use crate::policy::{Actions, Policy, PolicyInput};
use crate::trace::Trace;

/// Byte offsets of the traced stages inside the trace staging buffer.
#[derive(Debug, Clone, Copy)]
struct TraceLayout {
    features: usize,
    tokens: usize,
    encoded: usize,
    action_tokens: usize,
    head: usize,
    total: usize,
}

/// The decoder on a wgpu device.
pub struct GpuDecoder {
    ctx: GpuContext,
    cfg: ModelConfig,
    /// The three passes of a step, in order.
    passes: [Vec<Dispatch>; 3],
    frame: wgpu::Buffer,
    inputs: wgpu::Buffer,
    features: wgpu::Buffer,
    x: wgpu::Buffer,
    queries: wgpu::Buffer,
    head_out: wgpu::Buffer,
    actions_staging: wgpu::Buffer,
    trace_staging: wgpu::Buffer,
    trace: TraceLayout,
    encoded_map: IndexMap,
    timestamps: Option<Timestamps>,
    f16_weights: usize,
    last_step: StepCounts,
    /// The next inference step's commands, encoded while the previous step
    /// ran (a step's commands never change: bind groups are fixed and the
    /// inputs travel by queue writes, which precede the next submission).
    ready: Option<(wgpu::CommandBuffer, usize)>,
    /// Weights and activations referenced only through bind groups.
    _keep: Vec<wgpu::Buffer>,
    _mixers: Vec<GpuMamba>,
}

/// What the last step recorded and submitted.
#[derive(Debug, Clone, Copy, Default)]
struct StepCounts {
    dispatches: usize,
    submissions: usize,
}

/// Timestamp query resources, created at load where supported.
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    staging: wgpu::Buffer,
    period_ns: f64,
}

impl std::fmt::Debug for GpuDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuDecoder")
            .field("device", &self.device())
            .field("dispatches", &self.dispatch_count())
            .finish()
    }
}

fn f32_bytes(n: usize) -> u64 {
    (n * 4) as u64
}

impl GpuDecoder {
    /// Plan the decoder for `weights` on the adapter chosen by
    /// [`GpuContext::new`] (the best adapter, F16 weights kept F16; use
    /// [`GpuDecoder::with_context`] to choose).
    pub fn new(weights: &ModelWeights) -> Result<Self, EngineError> {
        Self::with_context(GpuContext::new()?, weights)
    }

    /// Plan the decoder on an already opened context.
    pub fn with_context(mut ctx: GpuContext, w: &ModelWeights) -> Result<Self, EngineError> {
        let started = Instant::now();
        let cfg = w.config.clone();
        let (h, wd) = (cfg.image_height, cfg.image_width);
        let (d, l1, l2, k, j) = (cfg.d_model, cfg.l1(), cfg.l2(), cfg.chunk, cfg.joints);
        let mut keep = Vec::new();
        let mut pass0 = Vec::new();

        // Per-step inputs.
        let frame = ctx.storage("frame", (h * wd * 3).next_multiple_of(4));
        let inputs = ctx.storage_f32("inputs", cfg.latent_dim + cfg.history * cfg.proprio_width());

        // Backbone.
        let bb = &w.backbone;
        let stem = GpuConv::upload(&mut ctx, "backbone.conv1", &bb.conv1);
        let (h1, w1) = (stem.shape(h, wd).ho(), stem.shape(h, wd).wo());
        let biggest = (h1 * w1 * stem.cout).max(h * wd * 3);
        let act: Vec<wgpu::Buffer> = (0..4)
            .map(|i| ctx.storage_f32(&format!("backbone.act{i}"), biggest))
            .collect();
        // The stem reads the frame's bytes, normalising them as it loads.
        pass0.push(conv2d_rgb8(
            &mut ctx,
            "backbone.image_norm+conv1",
            &stem,
            h,
            wd,
            &frame,
            true,
            &act[0],
        )?);
        let (mut ch, mut cw) = pooled(h1, w1);
        pass0.push(maxpool3x3s2(
            &mut ctx,
            "backbone.maxpool",
            (h1, w1, stem.cout),
            &act[0],
            &act[1],
        )?);
        let mut cur = 1usize;
        let mut channels = stem.cout;
        let free = |used: &[usize]| (0..4).find(|i| !used.contains(i)).expect("4 buffers");
        for (bi, blk) in bb.blocks.iter().enumerate() {
            let name = format!("backbone.layer{}.{}", bi / 2 + 1, bi % 2);
            let c1 = GpuConv::upload(&mut ctx, &format!("{name}.conv1"), &blk.conv1);
            let c2 = GpuConv::upload(&mut ctx, &format!("{name}.conv2"), &blk.conv2);
            let t = free(&[cur]);
            let s1 = c1.shape(ch, cw);
            pass0.push(conv2d(
                &mut ctx,
                format!("{name}.conv1"),
                &c1,
                ch,
                cw,
                &act[cur],
                None,
                true,
                &act[t],
            )?);
            let dsw = blk
                .downsample
                .as_ref()
                .map(|ds| GpuConv::upload(&mut ctx, &format!("{name}.downsample"), ds));
            let o = match (&dsw, &blk.downsample) {
                // The shortcut computed inside conv2's launch.
                (Some(dsc), Some(ds))
                    if downsample_fits(&c2, (s1.ho(), s1.wo()), dsc, (ch, cw)) =>
                {
                    let sb = block_scale_bias(
                        &mut ctx,
                        &format!("{name}.conv2+downsample"),
                        &blk.conv2,
                        ds,
                    );
                    let o = free(&[cur, t]);
                    pass0.push(conv2d_downsampled(
                        &mut ctx,
                        format!("{name}.conv2+downsample"),
                        &c2,
                        s1.ho(),
                        s1.wo(),
                        &act[t],
                        FusedDownsample {
                            conv: dsc,
                            scale_bias: &sb,
                            x: &act[cur],
                            h: ch,
                            w: cw,
                        },
                        true,
                        &act[o],
                    )?);
                    keep.push(sb);
                    o
                }
                _ => {
                    let res = match &dsw {
                        Some(dsc) => {
                            let r = free(&[cur, t]);
                            pass0.push(conv2d(
                                &mut ctx,
                                format!("{name}.downsample"),
                                dsc,
                                ch,
                                cw,
                                &act[cur],
                                None,
                                false,
                                &act[r],
                            )?);
                            r
                        }
                        None => cur,
                    };
                    let o = free(&[cur, t, res]);
                    pass0.push(conv2d(
                        &mut ctx,
                        format!("{name}.conv2"),
                        &c2,
                        s1.ho(),
                        s1.wo(),
                        &act[t],
                        Some(&act[res]),
                        true,
                        &act[o],
                    )?);
                    o
                }
            };
            if let Some(dsc) = dsw {
                keep.push(dsc.weight.buffer);
                keep.push(dsc.scale_bias);
            }
            (ch, cw, channels, cur) = (s1.ho(), s1.wo(), c2.cout, o);
            keep.extend([
                c1.weight.buffer,
                c1.scale_bias,
                c2.weight.buffer,
                c2.scale_bias,
            ]);
        }
        keep.extend([stem.weight.buffer, stem.scale_bias]);
        if (ch, cw) != (cfg.feat_h(), cfg.feat_w()) {
            return Err(EngineError::Gpu(format!(
                "backbone output {ch}×{cw} disagrees with the configuration's {}×{}",
                cfg.feat_h(),
                cfg.feat_w()
            )));
        }
        let mut act = act;
        let features = act.swap_remove(cur);
        keep.extend(act);

        // Tokens: image_proj over every cell, then the gather/assembly.
        let cells = cfg.image_tokens();
        let ip = &w.image_proj;
        let ip_w = ctx.upload_weight("image_proj", &ip.weight.data, ip.weight.dtype == DType::F16);
        let ip_b = ctx.upload_f32(
            "image_proj.bias",
            &ip.bias
                .as_ref()
                .map(|b| b.data.clone())
                .unwrap_or_else(|| vec![0.0; d]),
        );
        let img_proj = ctx.storage_f32("image_proj.out", cells * d);
        pass0.push(linear(
            &mut ctx,
            "image_proj",
            GemmShape::dense(cells, d, channels),
            &features,
            &ip_w,
            Some(&ip_b),
            &img_proj,
            false,
        )?);
        let scan = central_aware_scan(cfg.feat_h(), cfg.feat_w());
        let tp = GpuTokenParams::upload(&mut ctx, w, &scan)?;
        let x = ctx.storage_f32("x", l2 * d);
        pass0.push(tokens(
            &mut ctx, "tokens", &cfg, &tp, &inputs, &img_proj, &x,
        )?);
        keep.extend([ip_w.buffer, ip_b, img_proj, tp.weights, tp.small, tp.scan]);

        // Encoder: x rows 0..L1, flipped after every block (index maps).
        let mb = MambaBuffers::new(&ctx, &cfg, l2);
        let mut pass1 = Vec::new();
        let mut mixers = Vec::new();
        let mut map = IndexMap::identity(l1);
        for (i, blk) in w.encoder.iter().enumerate() {
            let label = format!("encoder.{i}");
            let lnp =
                layer_norm::upload_params(&mut ctx, &format!("{label}.norm"), &blk.norm, &blk.norm);
            let norm = BlockNorm {
                params: &lnp,
                split: l1,
                eps: cfg.layer_norm_eps,
                label: &format!("{label}.norm"),
            };
            let m = GpuMamba::upload(&mut ctx, &format!("{label}.mixer"), &blk.mixer);
            pass1.extend(m.dispatches(&mut ctx, &label, &cfg, l1, map, norm, &mb, &x)?);
            keep.push(lnp);
            mixers.push(m);
            map = map.flipped();
        }
        let encoded_map = map;

        // Decoder: [x ++ action queries], two-norm, conditional flips.
        let queries = ctx.upload_f32("action_queries", &w.action_queries.data);
        let mut pass2 = Vec::new();
        for (jd, blk) in w.decoder.iter().enumerate() {
            let label = format!("decoder.{jd}");
            let lnp = layer_norm::upload_params(
                &mut ctx,
                &format!("{label}.norm"),
                &blk.norm_feat,
                &blk.norm_act,
            );
            let norm = BlockNorm {
                params: &lnp,
                split: l1,
                eps: cfg.layer_norm_eps,
                label: &format!("{label}.two_norm"),
            };
            let m = GpuMamba::upload(&mut ctx, &format!("{label}.mixer"), &blk.mixer);
            pass2.extend(m.dispatches(&mut ctx, &label, &cfg, l2, map, norm, &mb, &x)?);
            keep.push(lnp);
            mixers.push(m);
            map = map.flipped();
        }
        let hp = head::upload_params(&mut ctx, w);
        let head_out = ctx.storage_f32("head.out", 2 * k * j);
        pass2.push(head(&mut ctx, "head", &cfg, l1, &x, &hp, &head_out)?);
        keep.extend([hp, mb.normed, mb.xz, mb.u, mb.dbc, mb.y]);

        // Readback and trace staging.
        let actions_staging = ctx.staging("actions.staging", k * j * 4);
        let mut off = 0;
        let mut take = |n: usize| {
            let o = off;
            off += n * 4;
            o
        };
        let trace = TraceLayout {
            features: take(cells * channels),
            tokens: take(l1 * d),
            encoded: take(l1 * d),
            action_tokens: take(k * d),
            head: take(2 * k * j),
            total: 0,
        };
        let trace = TraceLayout {
            total: off,
            ..trace
        };
        let trace_staging = ctx.staging("trace.staging", trace.total);

        let n_dispatch = pass0.len() + pass1.len() + pass2.len();
        let timestamps = if ctx.timestamps() {
            let count = (2 * n_dispatch) as u32;
            let set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count,
            });
            let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamps.resolve"),
                size: count as u64 * 8,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let staging = ctx.staging("timestamps.staging", count as usize * 8);
            Some(Timestamps {
                set,
                resolve,
                staging,
                period_ns: ctx.queue.get_timestamp_period() as f64,
            })
        } else {
            None
        };
        ctx.flush_uploads()?;
        ctx.check("planning the decoder")?;
        let f16_weights = ctx.f16_uploads();
        tracing::info!(
            device = %ctx.adapter().describe(),
            dispatches = n_dispatch,
            pipelines = ctx.pipelines.len(),
            f16_tensors = f16_weights,
            seconds = started.elapsed().as_secs_f64(),
            "GPU decoder planned"
        );
        Ok(Self {
            ctx,
            cfg,
            passes: [pass0, pass1, pass2],
            frame,
            inputs,
            features,
            x,
            queries,
            head_out,
            actions_staging,
            trace_staging,
            trace,
            encoded_map,
            timestamps,
            f16_weights,
            last_step: StepCounts::default(),
            ready: None,
            _keep: keep,
            _mixers: mixers,
        })
    }
}

/// What a step reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Readback {
    Actions,
    Trace,
}

impl GpuDecoder {
    /// The context (adapter, features, limits).
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Number of kernel launches per step.
    pub fn dispatch_count(&self) -> usize {
        self.passes.iter().map(Vec::len).sum()
    }

    /// Compute dispatches the last step encoded, all of them (counted as
    /// they are recorded; split-K reduces inside its workgroups, so it adds
    /// none): what `bench --json` reports as `dispatches`. 0 before the
    /// first step.
    pub fn dispatches_per_step(&self) -> usize {
        self.last_step.dispatches
    }

    /// Queue submissions the last step made (counted by the context): what
    /// `bench --json` reports as `submissions`. 0 before the first step.
    pub fn submissions_per_step(&self) -> usize {
        self.last_step.submissions
    }

    /// Labels and kernels of every launch of a step, in order.
    pub fn dispatches(&self) -> impl Iterator<Item = &Dispatch> {
        self.passes.iter().flatten()
    }

    /// Number of weight tensors kept as F16 on the device (matmul and conv
    /// weights stored as F16; small per-channel parameters are F32).
    pub fn f16_tensors(&self) -> usize {
        self.f16_weights
    }

    /// Whether [`GpuDecoder::profile`] can measure (the adapter has
    /// `TIMESTAMP_QUERY`).
    pub fn can_profile(&self) -> bool {
        self.timestamps.is_some()
    }

    fn write_inputs(&mut self, input: &PolicyInput<'_>) -> Result<(), EngineError> {
        input.validate(&self.cfg)?;
        // Direct queue writes straight from the caller's slices (no per-step
        // staging vectors): they travel with the step's one submission. The
        // frame goes up as packed bytes; writes must be 4-byte multiples, so
        // a ragged tail of H·W·3 is padded on its own.
        let queue = &self.ctx.queue;
        let aligned = input.frame.len() / 4 * 4;
        if aligned > 0 {
            queue.write_buffer(&self.frame, 0, &input.frame[..aligned]);
        }
        if aligned < input.frame.len() {
            let mut tail = [0u8; 4];
            tail[..input.frame.len() - aligned].copy_from_slice(&input.frame[aligned..]);
            queue.write_buffer(&self.frame, aligned as u64, &tail);
        }
        queue.write_buffer(&self.inputs, 0, bytemuck::cast_slice(input.latent));
        queue.write_buffer(
            &self.inputs,
            f32_bytes(input.latent.len()),
            bytemuck::cast_slice(input.proprio),
        );
        Ok(())
    }

    /// Encode one step. With `per_dispatch_timestamps`, every launch gets
    /// its own pass with begin/end timestamps.
    fn encode(&self, readback: Readback, timestamps: bool) -> (wgpu::CommandEncoder, usize) {
        let cfg = &self.cfg;
        let (d, l1, k, j) = (cfg.d_model, cfg.l1(), cfg.chunk, cfg.joints);
        let mut enc = self.ctx.encoder("step");
        // The action queries take rows L1.. of the residual stream afresh.
        enc.copy_buffer_to_buffer(
            &self.queries,
            0,
            &self.x,
            f32_bytes(l1 * d),
            f32_bytes(k * d),
        );
        let ts = self.timestamps.as_ref().filter(|_| timestamps);
        let mut query = 0u32;
        let mut dispatches = 0usize;
        for (pi, pass) in self.passes.iter().enumerate() {
            match ts {
                None => {
                    let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(["backbone+tokens", "encoder", "decoder+head"][pi]),
                        timestamp_writes: None,
                    });
                    for dsp in pass {
                        dsp.encode(&mut cp);
                        dispatches += 1;
                    }
                }
                Some(t) => {
                    for dsp in pass {
                        let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                            label: Some(&dsp.label),
                            timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                                query_set: &t.set,
                                beginning_of_pass_write_index: Some(query),
                                end_of_pass_write_index: Some(query + 1),
                            }),
                        });
                        dsp.encode(&mut cp);
                        dispatches += 1;
                        query += 2;
                    }
                }
            }
            if readback == Readback::Trace {
                let tl = &self.trace;
                let st = &self.trace_staging;
                match pi {
                    0 => {
                        let cells = cfg.image_tokens() * 512;
                        enc.copy_buffer_to_buffer(
                            &self.features,
                            0,
                            st,
                            tl.features as u64,
                            f32_bytes(cells),
                        );
                        enc.copy_buffer_to_buffer(
                            &self.x,
                            0,
                            st,
                            tl.tokens as u64,
                            f32_bytes(l1 * d),
                        );
                    }
                    1 => enc.copy_buffer_to_buffer(
                        &self.x,
                        0,
                        st,
                        tl.encoded as u64,
                        f32_bytes(l1 * d),
                    ),
                    _ => {
                        enc.copy_buffer_to_buffer(
                            &self.x,
                            f32_bytes(l1 * d),
                            st,
                            tl.action_tokens as u64,
                            f32_bytes(k * d),
                        );
                        enc.copy_buffer_to_buffer(
                            &self.head_out,
                            0,
                            st,
                            tl.head as u64,
                            f32_bytes(2 * k * j),
                        );
                    }
                }
            }
        }
        if readback == Readback::Actions {
            enc.copy_buffer_to_buffer(
                &self.head_out,
                f32_bytes(k * j),
                &self.actions_staging,
                0,
                f32_bytes(k * j),
            );
        }
        if let Some(t) = ts {
            enc.resolve_query_set(&t.set, 0..query, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.staging, 0, query as u64 * 8);
        }
        (enc, dispatches)
    }

    /// Submit a step encoded by [`Self::encode`] and read `bytes` of
    /// `staging` back, recording what the step dispatched and submitted.
    fn run_step(
        &mut self,
        (enc, dispatches): (wgpu::CommandEncoder, usize),
        staging: &wgpu::Buffer,
        bytes: usize,
        during: &str,
    ) -> Result<Vec<u8>, EngineError> {
        let before = self.ctx.submissions();
        let raw = self.ctx.submit_and_read(enc, staging, bytes, during)?;
        self.last_step = StepCounts {
            dispatches,
            submissions: (self.ctx.submissions() - before) as usize,
        };
        Ok(raw)
    }

    fn actions_from(&self, values: Vec<f32>) -> Actions {
        Actions {
            chunk: self.cfg.chunk,
            joints: self.cfg.joints,
            values,
        }
    }

    /// Run one step with a timestamp pair around every launch and return
    /// the GPU time of each (the actions of the step are discarded). An
    /// error where the adapter lacks `TIMESTAMP_QUERY`.
    pub fn profile(&mut self, input: &PolicyInput<'_>) -> Result<Profile, EngineError> {
        if self.timestamps.is_none() {
            return Err(EngineError::DeviceUnavailable(format!(
                "{} does not support timestamp queries; per-kernel times are unavailable",
                self.ctx.adapter().describe()
            )));
        }
        self.write_inputs(input)?;
        let enc = self.encode(Readback::Actions, true);
        let t = self.timestamps.as_ref().expect("checked above");
        let bytes = self.dispatch_count() * 16;
        let staging = t.staging.clone();
        let period = t.period_ns;
        let raw = self.run_step(enc, &staging, bytes, "profiling step")?;
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&raw);
        let kernels = self
            .dispatches()
            .zip(ticks.chunks_exact(2))
            .map(|(dsp, pair)| KernelTime {
                label: dsp.label.clone(),
                kernel: dsp.kernel.name(),
                nanos: pair[1].saturating_sub(pair[0]) as f64 * period,
                flops: dsp.cost().flops,
                bytes: dsp.cost().bytes,
            })
            .collect();
        Ok(Profile { kernels })
    }
}

impl Policy for GpuDecoder {
    fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn device(&self) -> String {
        let a = self.ctx.adapter();
        format!("{} ({:?})", a.name, a.backend)
    }

    fn last_launches(&self) -> Option<crate::policy::StepLaunches> {
        Some(crate::policy::StepLaunches {
            dispatches: self.dispatches_per_step(),
            submissions: self.submissions_per_step(),
        })
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        self.write_inputs(input)?;
        let (commands, dispatches) = match self.ready.take() {
            Some(ready) => ready,
            None => {
                let (enc, n) = self.encode(Readback::Actions, false);
                (enc.finish(), n)
            }
        };
        let n = self.cfg.chunk * self.cfg.joints;
        let staging = self.actions_staging.clone();
        let before = self.ctx.submissions();
        let index = self.ctx.submit(commands)?;
        // Encode the next step while this one runs: off the critical path.
        let (next, next_dispatches) = self.encode(Readback::Actions, false);
        let raw = self
            .ctx
            .read_after(index, &staging, n * 4, "inference step")?;
        self.ready = Some((next.finish(), next_dispatches));
        self.last_step = StepCounts {
            dispatches,
            submissions: (self.ctx.submissions() - before) as usize,
        };
        Ok(self.actions_from(bytemuck::pod_collect_to_vec(&raw)))
    }

    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        self.write_inputs(input)?;
        let enc = self.encode(Readback::Trace, false);
        let staging = self.trace_staging.clone();
        let total = self.trace.total;
        let raw = self.run_step(enc, &staging, total, "traced step")?;
        let cfg = &self.cfg;
        let (d, l1, k, j) = (cfg.d_model, cfg.l1(), cfg.chunk, cfg.joints);
        let tl = self.trace;
        let slice = |off: usize, n: usize| -> Vec<f32> {
            bytemuck::pod_collect_to_vec(&raw[off..off + n * 4])
        };
        let mut trace = Trace::default();
        trace.push(
            "features",
            vec![cfg.feat_h(), cfg.feat_w(), 512],
            slice(tl.features, cfg.image_tokens() * 512),
        );
        trace.push("tokens", vec![l1, d], slice(tl.tokens, l1 * d));
        let encoded = self.encoded_map.to_logical(&slice(tl.encoded, l1 * d), d);
        trace.push("encoded", vec![l1, d], encoded);
        trace.push("action_tokens", vec![k, d], slice(tl.action_tokens, k * d));
        let head = slice(tl.head, 2 * k * j);
        trace.push("actions_norm", vec![k, j], head[..k * j].to_vec());
        trace.push("actions", vec![k, j], head[k * j..].to_vec());
        Ok(trace)
    }

    // `last_timing` stays `None`: a step is one submission, so wall time
    // cannot be split by stage; `GpuDecoder::profile` gives GPU time per
    // launch instead.
}
