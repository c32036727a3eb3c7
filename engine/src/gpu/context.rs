//! Adapter selection, device creation with error capture, buffer helpers,
//! batched uploads and a synchronous submit-and-read with a timeout.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::error::EngineError;
use crate::gpu::dtype::DeviceDType;
use crate::gpu::pipeline::PipelineCache;

/// The CLI's environment variable that picks an adapter by
/// (case-insensitive) substring of its name, e.g. `AUTOGRASP_ADAPTER=llvmpipe`
/// (the CLI maps it onto [`GpuOptions::adapter`]; the library reads no
/// environment).
pub const ADAPTER_ENV: &str = "AUTOGRASP_ADAPTER";
/// The CLI's environment variable that, set to `1`, keeps every weight in
/// F32 on the device even where the adapter supports `SHADER_F16` (mapped
/// onto [`GpuOptions::allow_f16`]).
pub const FORCE_F32_ENV: &str = "AUTOGRASP_FORCE_F32";
/// The CLI's environment variable that forces the launch plan:
/// `discrete` (what a discrete GPU gets: tiles sized from the device's
/// workgroup memory, split-K across workgroups) or `portable` (what any
/// other adapter gets); unset or `auto` chooses by adapter type (mapped
/// onto [`GpuOptions::plan`]).
pub const PLAN_ENV: &str = "AUTOGRASP_GPU_PLAN";
/// Workgroups the discrete plan aims every GEMM and convolution at: two
/// per SM of a 132-SM H100.
pub const DISCRETE_TARGET: u32 = 264;
/// Write this many buffers through the queue, then submit and wait before
/// writing more (large unflushed batches of `write_buffer` have silently
/// lost data in other engines).
const UPLOAD_BATCH: usize = 64;
/// Also flush after this many bytes of pending uploads.
const UPLOAD_BATCH_BYTES: usize = 64 << 20;
/// How long one step may take before the device is considered hung.
pub const DEFAULT_POLL_TIMEOUT: Duration = Duration::from_secs(120);

/// What the engine knows about one adapter (for `autograsp devices` and for
/// error messages).
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    /// Adapter name as the driver reports it.
    pub name: String,
    /// Backend (Vulkan, Metal, Dx12, Gl).
    pub backend: wgpu::Backend,
    /// Discrete, integrated, virtual, CPU or other.
    pub device_type: wgpu::DeviceType,
    /// Driver name and version string.
    pub driver: String,
    /// Whether it can run compute shaders at all.
    pub compute: bool,
    /// Supported features.
    pub features: wgpu::Features,
    /// Supported limits.
    pub limits: wgpu::Limits,
    /// Smallest and largest subgroup size the driver may pick.
    pub subgroup_sizes: (u32, u32),
}

impl AdapterSummary {
    fn of(adapter: &wgpu::Adapter) -> Self {
        let info = adapter.get_info();
        Self {
            name: info.name,
            backend: info.backend,
            device_type: info.device_type,
            driver: format!("{} {}", info.driver, info.driver_info)
                .trim()
                .to_string(),
            compute: adapter
                .get_downlevel_capabilities()
                .flags
                .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS),
            features: adapter.features(),
            limits: adapter.limits(),
            subgroup_sizes: (info.subgroup_min_size, info.subgroup_max_size),
        }
    }

    /// `name (backend, type)`, the form used in logs and `Policy::device()`.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {:?})", self.name, self.backend, self.device_type)
    }

    /// Preference rank: discrete > integrated > virtual > CPU > other, then
    /// native backends over GL.
    pub fn rank(&self) -> (u8, u8) {
        let ty = match self.device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        let backend = match self.backend {
            wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
            _ => 1,
        };
        (ty, backend)
    }
}

/// The wgpu instance: the primary compute backends (Vulkan, Metal, DX12)
/// unless `WGPU_BACKEND` names others. GL is left out by default: it offers
/// no compute beyond what Vulkan does here, and probing EGL on a headless
/// host prints driver errors.
fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu can see on this host (respecting `WGPU_BACKEND`).
pub fn list_adapters() -> Vec<AdapterSummary> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(AdapterSummary::of)
        .collect()
}

/// The adapter [`GpuContext::with_options`] would open, described without
/// opening a device; the instance is dropped before this returns, so a
/// caller that decides against the GPU keeps nothing of it.
pub fn preferred_adapter(opts: &GpuOptions) -> Result<AdapterSummary, EngineError> {
    let inst = instance();
    select_adapter(&inst, opts.adapter.as_deref()).map(|(_, summary)| summary)
}

/// Choose an adapter: the one whose name contains `AUTOGRASP_ADAPTER` when
/// set, otherwise the best compute-capable one. The error lists every
/// adapter seen.
fn select_adapter(
    inst: &wgpu::Instance,
    wanted: Option<&str>,
) -> Result<(wgpu::Adapter, AdapterSummary), EngineError> {
    let adapters = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    let summaries: Vec<AdapterSummary> = adapters.iter().map(AdapterSummary::of).collect();
    let seen = || {
        if summaries.is_empty() {
            "no adapters at all (is a Vulkan driver such as mesa-vulkan-drivers installed?)"
                .to_string()
        } else {
            summaries
                .iter()
                .map(|s| s.describe())
                .collect::<Vec<_>>()
                .join("; ")
        }
    };
    let wanted = wanted.map(str::trim).filter(|s| !s.is_empty());
    let mut candidates: Vec<usize> = (0..summaries.len())
        .filter(|&i| summaries[i].compute)
        .filter(|&i| match &wanted {
            Some(w) => summaries[i].name.to_lowercase().contains(&w.to_lowercase()),
            None => true,
        })
        .collect();
    candidates.sort_by_key(|&i| summaries[i].rank());
    match candidates.first() {
        Some(&i) => {
            let summary = summaries[i].clone();
            let adapter = adapters.into_iter().nth(i).expect("index from enumerate");
            Ok((adapter, summary))
        }
        None => Err(EngineError::DeviceUnavailable(match wanted {
            Some(w) => format!(
                "no compute-capable GPU adapter's name contains {w:?} (the adapter option, {ADAPTER_ENV} on the CLI); adapters seen: {}",
                seen()
            ),
            None => format!("no compute-capable GPU adapter; adapters seen: {}", seen()),
        })),
    }
}

/// Split-K target by adapter type: enough workgroups to fill a discrete
/// GPU's compute units twice over; a CPU adapter (lavapipe) gains nothing
/// from more workgroups than cores.
fn default_split_k_target(ty: wgpu::DeviceType) -> u32 {
    match ty {
        wgpu::DeviceType::Cpu => 1,
        wgpu::DeviceType::IntegratedGpu => 64,
        _ => 256,
    }
}

/// How the launches of a step are planned.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum GpuPlan {
    /// [`GpuPlan::Discrete`] on a discrete GPU, [`GpuPlan::Portable`] on
    /// anything else.
    #[default]
    Auto,
    /// Tiles within the portable 16 KiB of workgroup memory, K split over
    /// groups of invocations inside a workgroup for small grids
    /// ([`GpuContext::split_k_target`] by adapter type).
    Portable,
    /// Tiles and K depth sized from the device's workgroup-memory limit, K
    /// split across the workgroups of one dispatch for grids below
    /// [`DISCRETE_TARGET`] (`common/tile.wgsl`).
    Discrete,
}

impl GpuPlan {
    /// `auto` (or empty), `portable` or `discrete`, any case.
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => Some(GpuPlan::Auto),
            "portable" => Some(GpuPlan::Portable),
            "discrete" => Some(GpuPlan::Discrete),
            _ => None,
        }
    }

    /// `auto`, `portable` or `discrete`.
    pub fn name(self) -> &'static str {
        match self {
            GpuPlan::Auto => "auto",
            GpuPlan::Portable => "portable",
            GpuPlan::Discrete => "discrete",
        }
    }

    /// The plan `self` means on an adapter of type `ty`.
    pub fn resolve(self, ty: wgpu::DeviceType) -> Self {
        match (self, ty) {
            (GpuPlan::Auto, wgpu::DeviceType::DiscreteGpu) => GpuPlan::Discrete,
            (GpuPlan::Auto, _) => GpuPlan::Portable,
            (p, _) => p,
        }
    }
}

/// How to pick and open the device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name; `None` takes the best
    /// compute-capable adapter.
    pub adapter: Option<String>,
    /// Keep F16 weights as F16 where the adapter has `SHADER_F16`.
    pub allow_f16: bool,
    /// The launch plan.
    pub plan: GpuPlan,
}

impl Default for GpuOptions {
    fn default() -> Self {
        Self {
            adapter: None,
            allow_f16: true,
            plan: GpuPlan::Auto,
        }
    }
}

/// A read-only weight tensor on the device, in its device dtype.
#[derive(Debug)]
pub struct GpuWeight {
    /// The storage buffer.
    pub buffer: wgpu::Buffer,
    /// Element type of `buffer`.
    pub dtype: DeviceDType,
    /// Number of elements.
    pub len: usize,
}

/// The device, its queue, captured errors and the pipeline cache.
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    summary: AdapterSummary,
    f16: bool,
    timestamps: bool,
    timestamps_inside_passes: bool,
    subgroup_feature: bool,
    subgroups: bool,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    pub(crate) pipelines: PipelineCache,
    pending_writes: usize,
    pending_bytes: usize,
    poll_timeout: Duration,
    split_k_target: u32,
    plan: GpuPlan,
    tile_bytes: u32,
    f16_uploads: usize,
    submissions: u64,
    placeholders: [Option<wgpu::Buffer>; 3],
}

/// The optional features a context asks for, and the request itself.
struct DeviceFeatures {
    f16: bool,
    timestamps: bool,
    timestamps_inside_passes: bool,
    subgroups: bool,
    features: wgpu::Features,
}

impl DeviceFeatures {
    /// `SHADER_F16` (where allowed), timestamp queries (also inside
    /// passes) and subgroup operations (the selective scan's reduction; the
    /// kernels keep a fallback without), each where the adapter has it.
    fn wanted(summary: &AdapterSummary, allow_f16: bool) -> Self {
        let has = |f: wgpu::Features| summary.features.contains(f);
        let inside_passes =
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
        let f16 = allow_f16 && has(wgpu::Features::SHADER_F16);
        let timestamps = has(wgpu::Features::TIMESTAMP_QUERY);
        let timestamps_inside_passes = has(inside_passes);
        let subgroups = has(wgpu::Features::SUBGROUP);
        let mut features = wgpu::Features::empty();
        for (on, f) in [
            (f16, wgpu::Features::SHADER_F16),
            (timestamps, wgpu::Features::TIMESTAMP_QUERY),
            (timestamps_inside_passes, inside_passes),
            (subgroups, wgpu::Features::SUBGROUP),
        ] {
            if on {
                features |= f;
            }
        }
        Self {
            f16,
            timestamps,
            timestamps_inside_passes,
            subgroups,
            features,
        }
    }
}

/// The portable defaults (8 storage buffers per stage, 256 invocations,
/// 65535 workgroups per dimension), with the adapter's buffer sizes and its
/// workgroup memory where above 16 KiB (the scan stages whole sequences
/// there).
fn wanted_limits(summary: &AdapterSummary) -> wgpu::Limits {
    let portable = wgpu::Limits::default();
    wgpu::Limits {
        max_buffer_size: summary.limits.max_buffer_size,
        max_storage_buffer_binding_size: summary.limits.max_storage_buffer_binding_size,
        max_compute_workgroup_storage_size: summary
            .limits
            .max_compute_workgroup_storage_size
            .max(portable.max_compute_workgroup_storage_size),
        ..portable
    }
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.summary.describe())
            .field("f16", &self.f16)
            .field("timestamps", &self.timestamps)
            .finish()
    }
}

impl GpuContext {
    /// Open the best compute-capable adapter with the default options
    /// (F16 weights kept F16 where supported). The library reads no
    /// environment variables; see [`GpuContext::with_options`].
    pub fn new() -> Result<Self, EngineError> {
        Self::with_options(&GpuOptions::default())
    }

    /// Open the adapter chosen by `opts` with `SHADER_F16` (where allowed
    /// and supported) and `TIMESTAMP_QUERY` (where supported).
    pub fn with_options(opts: &GpuOptions) -> Result<Self, EngineError> {
        let allow_f16 = opts.allow_f16;
        let inst = instance();
        let (adapter, summary) = select_adapter(&inst, opts.adapter.as_deref())?;
        let DeviceFeatures {
            f16,
            timestamps,
            timestamps_inside_passes,
            subgroups,
            features,
        } = DeviceFeatures::wanted(&summary, allow_f16);
        let limits = wanted_limits(&summary);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("autograsp"),
            required_features: features,
            required_limits: limits,
            ..Default::default()
        }))
        .map_err(|e| {
            EngineError::DeviceUnavailable(format!("could not open {}: {e}", summary.describe()))
        })?;
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            tracing::error!("uncaptured wgpu error: {e}");
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let lost: Arc<Mutex<Option<String>>> = Arc::default();
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            if reason != wgpu::DeviceLostReason::Destroyed {
                tracing::error!("wgpu device lost ({reason:?}): {message}");
            }
            if let Ok(mut v) = lost_sink.lock() {
                *v = Some(format!("{reason:?}: {message}"));
            }
        });
        tracing::info!(
            adapter = %summary.describe(),
            f16,
            timestamps,
            timestamps_inside_passes,
            subgroups,
            "opened GPU device"
        );
        Ok(Self {
            device,
            queue,
            f16,
            timestamps,
            timestamps_inside_passes,
            subgroup_feature: subgroups,
            subgroups,
            errors,
            lost,
            pipelines: PipelineCache::default(),
            pending_writes: 0,
            pending_bytes: 0,
            poll_timeout: DEFAULT_POLL_TIMEOUT,
            split_k_target: default_split_k_target(summary.device_type),
            plan: GpuPlan::Portable,
            tile_bytes: crate::gpu::gemm::WORKGROUP_BYTES,
            f16_uploads: 0,
            submissions: 0,
            placeholders: [None, None, None],
            summary,
        })
        .map(|mut ctx: Self| {
            ctx.set_plan(opts.plan);
            ctx
        })
    }

    /// The launch plan in use for launches planned from now on
    /// ([`GpuPlan::Portable`] or [`GpuPlan::Discrete`]).
    pub fn plan(&self) -> GpuPlan {
        self.plan
    }

    /// Plan launches from now on with `plan` (resolved by adapter type
    /// where [`GpuPlan::Auto`]); resets the split-K target and the tile
    /// memory to the plan's own.
    pub fn set_plan(&mut self, plan: GpuPlan) {
        self.plan = plan.resolve(self.summary.device_type);
        if self.plan == GpuPlan::Discrete {
            self.split_k_target = DISCRETE_TARGET;
            self.tile_bytes = self.device.limits().max_compute_workgroup_storage_size;
        } else {
            self.split_k_target = default_split_k_target(self.summary.device_type);
            self.tile_bytes = crate::gpu::gemm::WORKGROUP_BYTES;
        }
    }

    /// Let the discrete plan's tiles use at most `bytes` of workgroup
    /// memory (at most the device's limit, at least the portable 16 KiB),
    /// e.g. to plan on one device as for another with less; returns the
    /// amount now used. The portable plan keeps 16 KiB.
    pub fn set_tile_memory(&mut self, bytes: u32) -> u32 {
        if self.plan == GpuPlan::Discrete {
            let most = self.device.limits().max_compute_workgroup_storage_size;
            self.tile_bytes = bytes.clamp(
                crate::gpu::gemm::WORKGROUP_BYTES,
                most.max(crate::gpu::gemm::WORKGROUP_BYTES),
            );
        }
        self.tile_bytes
    }

    /// How GEMMs and convolutions planned now are tiled.
    pub fn tile_plan(&self) -> crate::gpu::gemm::TilePlan {
        use crate::gpu::gemm::TilePlan;
        match self.plan {
            GpuPlan::Discrete => TilePlan::discrete(self.split_k_target, self.tile_bytes),
            _ => TilePlan::portable(self.split_k_target),
        }
    }

    /// The adapter in use.
    pub fn adapter(&self) -> &AdapterSummary {
        &self.summary
    }

    /// Whether F16 weights are kept as F16 on this device.
    pub fn f16_weights(&self) -> bool {
        self.f16
    }

    /// Whether per-pass timestamp queries are available.
    pub fn timestamps(&self) -> bool {
        self.timestamps
    }

    /// Whether timestamps can also be written between the launches of one
    /// pass (`TIMESTAMP_QUERY_INSIDE_PASSES`, requested where the adapter
    /// has it).
    pub fn timestamps_inside_passes(&self) -> bool {
        self.timestamps_inside_passes
    }

    /// The smallest and largest subgroup size kernels planned now may rely
    /// on, or `None` where the device has no `SUBGROUP` or
    /// [`GpuContext::set_subgroups`] turned them off.
    pub fn subgroup_sizes(&self) -> Option<(u32, u32)> {
        self.subgroups.then_some(self.summary.subgroup_sizes)
    }

    /// Let launches planned from now on use subgroup operations where the
    /// device has them (`true`, the default), or build their fallbacks
    /// (`false`, e.g. to test those on a device with subgroups).
    pub fn set_subgroups(&mut self, enabled: bool) {
        self.subgroups = enabled && self.subgroup_feature;
    }

    /// Number of weight tensors uploaded as F16 so far.
    pub fn f16_uploads(&self) -> usize {
        self.f16_uploads
    }

    /// The device's limits.
    pub fn limits(&self) -> wgpu::Limits {
        self.device.limits()
    }

    /// How many workgroups a GEMM or convolution should launch at least:
    /// below it, K is split, over groups of invocations inside each
    /// workgroup (the portable plan, reduced in workgroup memory) or over
    /// workgroups (the discrete plan); either way one launch.
    pub fn split_k_target(&self) -> u32 {
        self.split_k_target
    }

    /// Queue submissions made through this context so far (upload flushes
    /// included).
    pub fn submissions(&self) -> u64 {
        self.submissions
    }

    /// Change [`GpuContext::split_k_target`] for launches planned from now
    /// on (1 disables split-K).
    pub fn set_split_k_target(&mut self, workgroups: u32) {
        self.split_k_target = workgroups.max(1);
    }

    /// Set how long a submission may run before it is reported as hung.
    pub fn set_poll_timeout(&mut self, timeout: Duration) {
        self.poll_timeout = timeout;
    }

    /// Turn captured uncaptured errors or a lost device into an error.
    pub fn check(&self, during: &str) -> Result<(), EngineError> {
        if let Some(reason) = self.lost.lock().ok().and_then(|l| l.clone()) {
            return Err(EngineError::DeviceLost(format!("{during}: {reason}")));
        }
        let mut errs = self
            .errors
            .lock()
            .map_err(|_| EngineError::Gpu(format!("{during}: error sink poisoned")))?;
        if !errs.is_empty() {
            let all = errs.drain(..).collect::<Vec<_>>().join("; ");
            return Err(EngineError::Gpu(format!("{during}: {all}")));
        }
        Ok(())
    }

    /// An uninitialised storage buffer of `bytes` (rounded up to 4), usable
    /// as a copy source and destination.
    pub fn storage(&self, label: &str, bytes: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).next_multiple_of(4) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A 16-byte storage buffer for a binding the launch's pipeline never
    /// touches (one read-only, one writable, created once per context, so
    /// the two never alias).
    pub fn placeholder(&mut self, writable: bool) -> wgpu::Buffer {
        let slot = &mut self.placeholders[writable as usize];
        if let Some(b) = slot {
            return b.clone();
        }
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(if writable {
                "placeholder.rw"
            } else {
                "placeholder.ro"
            }),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        self.placeholders[writable as usize] = Some(b.clone());
        b
    }

    /// A 16-byte writable storage buffer for the split-K scratch binding of
    /// a launch that does not split K across workgroups (created once per
    /// context, apart from the other placeholders).
    pub fn scratch_placeholder(&mut self) -> wgpu::Buffer {
        if let Some(b) = &self.placeholders[2] {
            return b.clone();
        }
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("placeholder.split_k"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        self.placeholders[2] = Some(b.clone());
        b
    }

    /// A storage buffer of `len` f32 values.
    pub fn storage_f32(&self, label: &str, len: usize) -> wgpu::Buffer {
        self.storage(label, len * 4)
    }

    /// A uniform buffer holding `params` (created once per dispatch).
    pub fn uniform<T: bytemuck::Pod>(&mut self, label: &str, params: &T) -> wgpu::Buffer {
        let bytes = bytemuck::bytes_of(params);
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.len().next_multiple_of(16) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.write(&buf, 0, bytes);
        buf
    }

    /// Queue a write of `bytes` into `buffer`, flushing the queue every
    /// 64 writes or 64 MiB.
    pub fn write(&mut self, buffer: &wgpu::Buffer, offset: u64, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        if bytes.len().is_multiple_of(4) {
            self.queue.write_buffer(buffer, offset, bytes);
        } else {
            let mut padded = bytes.to_vec();
            padded.resize(bytes.len().next_multiple_of(4), 0);
            self.queue.write_buffer(buffer, offset, &padded);
        }
        self.pending_writes += 1;
        self.pending_bytes += bytes.len();
        if (self.pending_writes >= UPLOAD_BATCH || self.pending_bytes >= UPLOAD_BATCH_BYTES)
            && let Err(e) = self.flush_uploads()
        {
            // Surfaced by the next `check` (the decoder checks after planning).
            tracing::error!("upload flush failed: {e}");
            if let Ok(mut errs) = self.errors.lock() {
                errs.push(format!("upload flush failed: {e}"));
            }
        }
    }

    /// Submit pending queue writes and wait for them.
    pub fn flush_uploads(&mut self) -> Result<(), EngineError> {
        if self.pending_writes == 0 {
            return Ok(());
        }
        self.pending_writes = 0;
        self.pending_bytes = 0;
        self.submissions += 1;
        let index = self.queue.submit(std::iter::empty());
        self.wait(index, "upload")
    }

    /// A storage buffer initialised with `data`.
    pub fn upload_f32(&mut self, label: &str, data: &[f32]) -> wgpu::Buffer {
        let buf = self.storage_f32(label, data.len());
        self.write(&buf, 0, bytemuck::cast_slice(data));
        buf
    }

    /// A storage buffer initialised with `data`.
    pub fn upload_u32(&mut self, label: &str, data: &[u32]) -> wgpu::Buffer {
        let buf = self.storage(label, data.len() * 4);
        self.write(&buf, 0, bytemuck::cast_slice(data));
        buf
    }

    /// Upload a weight: as F16 when `stored_f16` and the device keeps F16
    /// weights (the values are then F16-exact by construction), otherwise
    /// as F32.
    pub fn upload_weight(&mut self, label: &str, data: &[f32], stored_f16: bool) -> GpuWeight {
        if stored_f16 && self.f16 {
            let halves: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
            let buffer = self.storage(label, halves.len() * 2);
            self.write(&buffer, 0, bytemuck::cast_slice(&halves));
            self.f16_uploads += 1;
            GpuWeight {
                buffer,
                dtype: DeviceDType::F16,
                len: data.len(),
            }
        } else {
            GpuWeight {
                buffer: self.upload_f32(label, data),
                dtype: DeviceDType::F32,
                len: data.len(),
            }
        }
    }

    /// A MAP_READ staging buffer of `bytes`.
    pub fn staging(&self, label: &str, bytes: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).next_multiple_of(4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Wait for `index` with the poll timeout; a timeout or error is typed.
    pub fn wait(&self, index: wgpu::SubmissionIndex, during: &str) -> Result<(), EngineError> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: Some(self.poll_timeout),
            })
            .map_err(|e| match e {
                wgpu::PollError::Timeout => EngineError::GpuTimeout {
                    during: during.to_string(),
                    seconds: self.poll_timeout.as_secs_f32(),
                },
                other => EngineError::Gpu(format!("{during}: poll failed: {other}")),
            })?;
        self.check(during)
    }

    /// Submit `encoder`, wait, then map `staging` and return its first
    /// `bytes` bytes.
    pub fn submit_and_read(
        &mut self,
        encoder: wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
        bytes: usize,
        during: &str,
    ) -> Result<Vec<u8>, EngineError> {
        let index = self.submit(encoder.finish())?;
        self.read_after(index, staging, bytes, during)
    }

    /// Submit `commands` (pending uploads first) without waiting.
    pub fn submit(
        &mut self,
        commands: wgpu::CommandBuffer,
    ) -> Result<wgpu::SubmissionIndex, EngineError> {
        self.flush_uploads()?;
        self.submissions += 1;
        Ok(self.queue.submit([commands]))
    }

    /// Wait for submission `index`, then map `staging` and return its first
    /// `bytes` bytes.
    pub fn read_after(
        &mut self,
        index: wgpu::SubmissionIndex,
        staging: &wgpu::Buffer,
        bytes: usize,
        during: &str,
    ) -> Result<Vec<u8>, EngineError> {
        let slot: Arc<Mutex<Option<Result<(), wgpu::BufferAsyncError>>>> = Arc::default();
        let s2 = slot.clone();
        let size = bytes.next_multiple_of(4) as u64;
        staging.map_async(wgpu::MapMode::Read, 0..size, move |r| {
            if let Ok(mut g) = s2.lock() {
                *g = Some(r);
            }
        });
        self.wait(index, during)?;
        // The map callback runs in the poll that saw the submission finish;
        // poll once more in case it is queued behind it.
        let mapped = slot.lock().ok().and_then(|mut g| g.take());
        let mapped = match mapped {
            Some(r) => r,
            None => {
                self.device
                    .poll(wgpu::PollType::Wait {
                        submission_index: None,
                        timeout: Some(self.poll_timeout),
                    })
                    .map_err(|e| EngineError::Gpu(format!("{during}: poll failed: {e}")))?;
                slot.lock().ok().and_then(|mut g| g.take()).ok_or_else(|| {
                    EngineError::Gpu(format!("{during}: readback was never mapped"))
                })?
            }
        };
        mapped.map_err(|e| EngineError::Gpu(format!("{during}: map failed: {e}")))?;
        let out = {
            let view = staging
                .get_mapped_range(0..size)
                .map_err(|e| EngineError::Gpu(format!("{during}: mapped range: {e}")))?;
            view[..bytes].to_vec()
        };
        staging.unmap();
        self.check(during)?;
        Ok(out)
    }

    /// Copy `buffers` (buffer, element count) into one staging buffer after
    /// the work in `encoder`, submit, and return each as f32 values. For
    /// the kernel tests (engine feature `testing`); the decoder keeps its
    /// staging buffers.
    #[cfg(any(test, feature = "testing"))]
    pub fn read_f32s(
        &mut self,
        mut encoder: wgpu::CommandEncoder,
        buffers: &[(&wgpu::Buffer, usize)],
    ) -> Result<Vec<Vec<f32>>, EngineError> {
        let total: usize = buffers.iter().map(|(_, n)| n * 4).sum();
        let staging = self.staging("read_f32s", total);
        let mut offset = 0u64;
        for (buf, n) in buffers {
            if *n > 0 {
                encoder.copy_buffer_to_buffer(buf, 0, &staging, offset, (*n * 4) as u64);
            }
            offset += (*n * 4) as u64;
        }
        let bytes = self.submit_and_read(encoder, &staging, total, "read back")?;
        let mut out = Vec::with_capacity(buffers.len());
        let mut start = 0;
        for (_, n) in buffers {
            out.push(bytemuck::pod_collect_to_vec(&bytes[start..start + n * 4]));
            start += n * 4;
        }
        Ok(out)
    }

    /// A fresh command encoder.
    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }
}
