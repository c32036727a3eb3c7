//! The whole VTM-VAE decoder on the GPU, planned once at load: every weight
//! uploaded, every activation buffer, uniform block, pipeline and bind group
//! created in [`GpuDecoder::new`] (the parts are in [`crate::gpu::planner`]).
//! A step writes the frame and the proprio/latent inputs, encodes three
//! compute passes (one per [`PassStage`]: backbone + tokens, encoder,
//! decoder + head) into one command buffer, submits it once and reads back
//! the `k×J` actions (plus the traced stages when asked).

use std::sync::{Arc, Mutex};
use std::time::Instant;

use autograsp_loaders::plan::{Phase, StageId};
use autograsp_loaders::{ModelConfig, ModelPlan, ModelWeights};

use crate::error::EngineError;
use crate::gpu::context::GpuContext;
use crate::gpu::dispatch::Dispatch;
use crate::gpu::flip::IndexMap;
use crate::gpu::planner::{Activations, DeviceWeights, Features, PassStage, Recorder};
use crate::gpu::profile::{KernelTime, Profile, ProfileMode, QueryPlan};
use crate::policy::{Actions, Policy, PolicyInput};
use crate::trace::Trace;

/// Where a traced stage's values are on the device at the end of its pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    /// The backbone's output buffer.
    Features,
    /// Rows of the residual stream from `first_row`; `encoded_order`: in
    /// the order the encoder left the L1 prefix (mapped back when read).
    X {
        first_row: usize,
        encoded_order: bool,
    },
    /// The head's output from value `first`.
    Head { first: usize },
}

/// One traced stage of the plan: its name, shape and values, the pass
/// that ends it, where it is read from, and its byte offset in the trace
/// staging buffer.
#[derive(Debug, Clone)]
struct TracedStage {
    name: &'static str,
    shape: Vec<usize>,
    len: usize,
    pass: PassStage,
    source: Source,
    offset: usize,
}

/// The plan's traced stages one after another in the trace staging buffer.
#[derive(Debug, Clone)]
struct TraceLayout {
    stages: Vec<TracedStage>,
    total: usize,
}

impl TraceLayout {
    /// Lay out every stage of `plan`, each read from the buffer its stage
    /// id names.
    fn new(plan: &ModelPlan) -> Self {
        let d = &plan.dims;
        let mut offset = 0;
        let mut stages = Vec::with_capacity(plan.stages.len());
        for st in &plan.stages {
            let source = match st.id {
                StageId::Features => Source::Features,
                StageId::Tokens | StageId::Encoded | StageId::ActionTokens => Source::X {
                    first_row: if st.phase == Phase::Decoder { d.l1 } else { 0 },
                    encoded_order: st.phase == Phase::Encoder,
                },
                StageId::ActionsNorm => Source::Head { first: 0 },
                StageId::Actions => Source::Head {
                    first: d.chunk * d.joints,
                },
            };
            stages.push(TracedStage {
                name: st.name,
                shape: st.shape.clone(),
                len: st.len(),
                pass: PassStage::of(st.phase),
                source,
                offset,
            });
            offset += st.len() * 4;
        }
        Self {
            stages,
            total: offset,
        }
    }
}

/// The decoder on a wgpu device.
pub struct GpuDecoder {
    ctx: GpuContext,
    /// The model plan the launches were recorded from (its configuration
    /// included).
    plan: ModelPlan,
    /// The passes of a step, indexed by [`PassStage::index`].
    passes: [Vec<Dispatch>; 3],
    acts: Activations,
    features: Features,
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
    /// Weights referenced only through bind groups.
    weights: DeviceWeights,
}

/// What the last step recorded and submitted.
#[derive(Debug, Clone, Copy, Default)]
struct StepCounts {
    dispatches: usize,
    submissions: usize,
}

/// Timestamp query resources, created at load where supported; sized for
/// either [`ProfileMode`].
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    staging: wgpu::Buffer,
    period_ns: f64,
    mode: ProfileMode,
}

impl Timestamps {
    /// Queries for `launches` launches over `passes` passes, where the
    /// context has timestamp queries; inside the passes where it can.
    fn new(ctx: &GpuContext, launches: usize, passes: usize) -> Option<Self> {
        if !ctx.timestamps() {
            return None;
        }
        let count = (2 * launches).max(launches + passes) as u32;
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
        let mode = if ctx.timestamps_inside_passes() {
            ProfileMode::InsidePasses
        } else {
            ProfileMode::PassPerDispatch
        };
        Some(Self {
            set,
            resolve,
            staging: ctx.staging("timestamps.staging", count as usize * 8),
            period_ns: ctx.queue.get_timestamp_period() as f64,
            mode,
        })
    }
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

/// Every launch of a step, by pass, and the token order the encoder
/// leaves x's L1 prefix in.
struct Recorded {
    passes: [Vec<Dispatch>; 3],
    features: Features,
    encoded_map: IndexMap,
}

/// Record the three passes of a step of `plan` on `acts`.
fn record_passes(
    ctx: &mut GpuContext,
    plan: &ModelPlan,
    wts: &DeviceWeights,
    acts: &Activations,
) -> Result<Recorded, EngineError> {
    let mut rec = Recorder::new(ctx, plan, acts);
    let features = rec.backbone_tokens(wts)?;
    let backbone = rec.finish();
    let mut rec = Recorder::new(ctx, plan, acts);
    let encoded_map = rec.encoder(wts)?;
    let encoder = rec.finish();
    let mut rec = Recorder::new(ctx, plan, acts);
    rec.decoder_head(wts, encoded_map)?;
    Ok(Recorded {
        passes: [backbone, encoder, rec.finish()],
        features,
        encoded_map,
    })
}

impl GpuDecoder {
    /// Plan the decoder for `weights` on the adapter chosen by
    /// [`GpuContext::new`] (the best adapter, F16 weights kept F16; use
    /// [`GpuDecoder::with_context`] to choose).
    pub fn new(weights: &ModelWeights) -> Result<Self, EngineError> {
        Self::with_context(GpuContext::new()?, weights)
    }

    /// Plan the decoder on an already opened context: upload the weights,
    /// allocate the activations, record every pass, lay out the trace and
    /// set up the timestamp queries.
    pub fn with_context(mut ctx: GpuContext, w: &ModelWeights) -> Result<Self, EngineError> {
        let started = Instant::now();
        // The same plan and the same checks as the CPU decoder, so both
        // refuse inconsistent weights with the same typed error.
        let plan = ModelPlan::new(&w.config)?;
        w.check_plan(&plan)?;
        let weights = DeviceWeights::upload(&mut ctx, w, &plan)?;
        let acts = Activations::allocate(&ctx, &plan);
        let rec = record_passes(&mut ctx, &plan, &weights, &acts)?;
        let trace = TraceLayout::new(&plan);
        let launches = rec.passes.iter().map(Vec::len).sum();
        let timestamps = Timestamps::new(&ctx, launches, rec.passes.len());
        ctx.flush_uploads()?;
        ctx.check("planning the decoder")?;
        let f16_weights = ctx.f16_uploads();
        tracing::info!(
            device = %ctx.adapter().describe(),
            dispatches = launches,
            pipelines = ctx.pipelines.len(),
            f16_tensors = f16_weights,
            profile_mode = ?timestamps.as_ref().map(|t| t.mode),
            seconds = started.elapsed().as_secs_f64(),
            "GPU decoder planned"
        );
        Ok(Self {
            actions_staging: ctx.staging("actions.staging", plan.buffers.actions * 4),
            trace_staging: ctx.staging("trace.staging", trace.total),
            ctx,
            plan,
            passes: rec.passes,
            acts,
            features: rec.features,
            trace,
            encoded_map: rec.encoded_map,
            timestamps,
            f16_weights,
            last_step: StepCounts::default(),
            ready: None,
            weights,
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
        input.validate(&self.plan.config)?;
        // Direct queue writes straight from the caller's slices (no per-step
        // staging vectors): they travel with the step's one submission. The
        // frame goes up as packed bytes; writes must be 4-byte multiples, so
        // a ragged tail of H·W·3 is padded on its own.
        let queue = &self.ctx.queue;
        let (frame, inputs) = (&self.acts.frame, &self.acts.inputs);
        let aligned = input.frame.len() / 4 * 4;
        if aligned > 0 {
            queue.write_buffer(frame, 0, &input.frame[..aligned]);
        }
        if aligned < input.frame.len() {
            let mut tail = [0u8; 4];
            tail[..input.frame.len() - aligned].copy_from_slice(&input.frame[aligned..]);
            queue.write_buffer(frame, aligned as u64, &tail);
        }
        queue.write_buffer(inputs, 0, bytemuck::cast_slice(input.latent));
        queue.write_buffer(
            inputs,
            f32_bytes(input.latent.len()),
            bytemuck::cast_slice(input.proprio),
        );
        Ok(())
    }

    /// The launches of one pass.
    fn pass(&self, stage: PassStage) -> &[Dispatch] {
        &self.passes[stage.index()]
    }

    /// Launches per pass, in order.
    fn pass_lens(&self) -> Vec<usize> {
        self.passes.iter().map(Vec::len).collect()
    }

    /// Encode one step. With `timestamps` (and timestamp queries on the
    /// device), every launch's begin and end are timed as
    /// [`Timestamps::mode`] says. Returns the encoder and the dispatches it
    /// records.
    fn encode(&self, readback: Readback, timestamps: bool) -> (wgpu::CommandEncoder, usize) {
        let dims = &self.plan.dims;
        let (d, l1, k) = (dims.d_model, dims.l1, dims.chunk);
        let mut enc = self.ctx.encoder("step");
        // The action queries take rows L1.. of the residual stream afresh.
        let (x, queries) = (&self.acts.x, &self.weights.queries);
        enc.copy_buffer_to_buffer(queries, 0, x, f32_bytes(l1 * d), f32_bytes(k * d));
        let ts = self.timestamps.as_ref().filter(|_| timestamps);
        let plan = ts.map(|t| QueryPlan::new(t.mode, &self.pass_lens()));
        let mut launch = 0usize;
        for stage in PassStage::ALL {
            match (ts, &plan) {
                (Some(t), Some(q)) if t.mode == ProfileMode::PassPerDispatch => {
                    self.record_pass_per_dispatch(&mut enc, stage, t, &q.pairs[launch..]);
                }
                (Some(t), Some(q)) => {
                    self.record_pass(&mut enc, stage, Some((t, &q.pairs[launch..])))
                }
                _ => self.record_pass(&mut enc, stage, None),
            }
            launch += self.pass(stage).len();
            if readback == Readback::Trace {
                self.copy_trace(&mut enc, stage);
            }
        }
        if readback == Readback::Actions {
            let n = self.plan.buffers.actions;
            let (head, staging) = (&self.acts.head_out, &self.actions_staging);
            enc.copy_buffer_to_buffer(head, f32_bytes(n), staging, 0, f32_bytes(n));
        }
        if let (Some(t), Some(q)) = (ts, &plan) {
            enc.resolve_query_set(&t.set, 0..q.count, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.staging, 0, q.count as u64 * 8);
        }
        (enc, launch)
    }

    /// Record `stage` as one compute pass; with `timed`, a timestamp before
    /// its first launch and after each (`pairs` the launches' queries,
    /// [`ProfileMode::InsidePasses`]).
    fn record_pass(
        &self,
        enc: &mut wgpu::CommandEncoder,
        stage: PassStage,
        timed: Option<(&Timestamps, &[(u32, u32)])>,
    ) {
        let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(stage.label()),
            timestamp_writes: None,
        });
        for (i, dsp) in self.pass(stage).iter().enumerate() {
            if let Some((t, pairs)) = timed {
                if i == 0 {
                    cp.write_timestamp(&t.set, pairs[0].0);
                }
                dsp.encode(&mut cp);
                cp.write_timestamp(&t.set, pairs[i].1);
            } else {
                dsp.encode(&mut cp);
            }
        }
    }

    /// Record `stage` as one pass per launch, each with begin and end
    /// timestamps at `pairs` ([`ProfileMode::PassPerDispatch`]).
    fn record_pass_per_dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        stage: PassStage,
        t: &Timestamps,
        pairs: &[(u32, u32)],
    ) {
        for (dsp, &(begin, end)) in self.pass(stage).iter().zip(pairs) {
            let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(&dsp.label),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: &t.set,
                    beginning_of_pass_write_index: Some(begin),
                    end_of_pass_write_index: Some(end),
                }),
            });
            dsp.encode(&mut cp);
        }
    }

    /// Copy the traced stages `pass` ends into the trace staging buffer.
    fn copy_trace(&self, enc: &mut wgpu::CommandEncoder, pass: PassStage) {
        let d = self.plan.dims.d_model;
        let st = &self.trace_staging;
        for ts in self.trace.stages.iter().filter(|t| t.pass == pass) {
            let (src, from) = match ts.source {
                Source::Features => (self.acts.features(self.features), 0),
                Source::X { first_row, .. } => (&self.acts.x, first_row * d),
                Source::Head { first } => (&self.acts.head_out, first),
            };
            let (to, bytes) = (ts.offset as u64, f32_bytes(ts.len));
            enc.copy_buffer_to_buffer(src, f32_bytes(from), st, to, bytes);
        }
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
            chunk: self.plan.dims.chunk,
            joints: self.plan.dims.joints,
            values,
        }
    }

    /// How [`GpuDecoder::profile`] takes its timestamps (`None` where the
    /// adapter lacks `TIMESTAMP_QUERY`).
    pub fn profile_mode(&self) -> Option<ProfileMode> {
        self.timestamps.as_ref().map(|t| t.mode)
    }

    /// Choose how [`GpuDecoder::profile`] takes its timestamps (to compare
    /// the two, or to keep the pass-per-dispatch figures of older runs).
    /// An error where the adapter lacks timestamp queries, or lacks
    /// `TIMESTAMP_QUERY_INSIDE_PASSES` and `mode` needs it.
    pub fn set_profile_mode(&mut self, mode: ProfileMode) -> Result<(), EngineError> {
        let inside = self.ctx.timestamps_inside_passes();
        let describe = self.ctx.adapter().describe();
        let t = self.timestamps.as_mut().ok_or_else(|| {
            EngineError::DeviceUnavailable(format!("{describe} does not support timestamp queries"))
        })?;
        if mode == ProfileMode::InsidePasses && !inside {
            return Err(EngineError::DeviceUnavailable(format!(
                "{describe} does not support timestamps inside passes (TIMESTAMP_QUERY_INSIDE_PASSES)"
            )));
        }
        t.mode = mode;
        Ok(())
    }

    /// Run one step with its launches timed (see [`GpuDecoder::profile_mode`])
    /// and return the GPU time, work and traffic of each (the actions of
    /// the step are discarded). An error where the adapter lacks
    /// `TIMESTAMP_QUERY`.
    pub fn profile(&mut self, input: &PolicyInput<'_>) -> Result<Profile, EngineError> {
        let Some(t) = self.timestamps.as_ref() else {
            return Err(EngineError::DeviceUnavailable(format!(
                "{} does not support timestamp queries; per-kernel times are unavailable",
                self.ctx.adapter().describe()
            )));
        };
        let plan = QueryPlan::new(t.mode, &self.pass_lens());
        let (staging, period) = (t.staging.clone(), t.period_ns);
        self.write_inputs(input)?;
        let enc = self.encode(Readback::Actions, true);
        let raw = self.run_step(enc, &staging, plan.count as usize * 8, "profiling step")?;
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&raw);
        let kernels = self
            .dispatches()
            .zip(plan.nanos(&ticks, period))
            .map(|(dsp, nanos)| KernelTime {
                label: dsp.label.clone(),
                kernel: dsp.kernel.name(),
                nanos,
                flops: dsp.cost().flops,
                bytes: dsp.cost().bytes,
            })
            .collect();
        Ok(Profile { kernels })
    }
}

/// Where a `map_buffer_on_submit` callback leaves its result.
type MapSlot = Arc<Mutex<Option<Result<(), wgpu::BufferAsyncError>>>>;

/// Wait for submission `index`, whose command buffer maps `staging` on
/// submit (reporting to `slot`), and return the first `bytes` bytes of it.
fn read_mapped(
    ctx: &GpuContext,
    index: wgpu::SubmissionIndex,
    staging: &wgpu::Buffer,
    bytes: usize,
    slot: &MapSlot,
    during: &str,
) -> Result<Vec<u8>, EngineError> {
    ctx.wait(index.clone(), during)?;
    let take = || slot.lock().ok().and_then(|mut g| g.take());
    // The map callback runs in the poll that saw the submission finish;
    // poll once more in case it is queued behind it.
    let mapped = match take() {
        Some(r) => r,
        None => {
            ctx.wait(index, during)?;
            take()
                .ok_or_else(|| EngineError::Gpu(format!("{during}: readback was never mapped")))?
        }
    };
    mapped.map_err(|e| EngineError::Gpu(format!("{during}: map failed: {e}")))?;
    let size = bytes.next_multiple_of(4) as u64;
    let out = {
        let view = staging
            .get_mapped_range(0..size)
            .map_err(|e| EngineError::Gpu(format!("{during}: mapped range: {e}")))?;
        view[..bytes].to_vec()
    };
    staging.unmap();
    ctx.check(during)?;
    Ok(out)
}

impl Policy for GpuDecoder {
    fn config(&self) -> &ModelConfig {
        &self.plan.config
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
        let n = self.plan.buffers.actions;
        let staging = self.actions_staging.clone();
        // The k×J actions are mapped as part of the submission
        // (`map_buffer_on_submit`): the poll that sees the step finish also
        // maps them, with no map request after the fact.
        let mapped = MapSlot::default();
        let on_map = mapped.clone();
        let size = (n * 4).next_multiple_of(4) as u64;
        commands.map_buffer_on_submit(&staging, wgpu::MapMode::Read, 0..size, move |r| {
            if let Ok(mut g) = on_map.lock() {
                *g = Some(r);
            }
        });
        let before = self.ctx.submissions();
        let index = self.ctx.submit(commands)?;
        // Encode the next step while this one runs: off the critical path.
        let (next, next_dispatches) = self.encode(Readback::Actions, false);
        let raw = read_mapped(&self.ctx, index, &staging, n * 4, &mapped, "inference step")?;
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
        let d = self.plan.dims.d_model;
        let mut trace = Trace::default();
        for ts in &self.trace.stages {
            let bytes = &raw[ts.offset..ts.offset + ts.len * 4];
            let values: Vec<f32> = bytemuck::pod_collect_to_vec(bytes);
            let values = match ts.source {
                Source::X {
                    encoded_order: true,
                    ..
                } => self.encoded_map.to_logical(&values, d),
                _ => values,
            };
            trace.push(ts.name, ts.shape.clone(), values);
        }
        Ok(trace)
    }

    // `last_timing` stays `None`: a step is one submission, so wall time
    // cannot be split by stage; `GpuDecoder::profile` gives GPU time per
    // launch instead.
}
