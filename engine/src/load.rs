//! Building a policy: where to run ([`DeviceChoice`], [`EngineOptions`]),
//! the CPU decoder on its own thread pool, the GPU decoder, the `auto`
//! fallback, and the checks every step of either passes through. Apart
//! from the [`Policy`] trait, so the executors and this factory do not
//! import each other.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use autograsp_loaders::{ModelConfig, ModelWeights};

use crate::error::EngineError;
use crate::ops::isa::Isa;
use crate::policy::{Actions, Policy, PolicyInput, StepLaunches, StepTiming};
use crate::trace::Trace;

/// Where to run the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The CPU reference path.
    Cpu,
    /// A GPU adapter; an error when none is usable (always, in a build
    /// without the `gpu` feature).
    Gpu,
    /// A hardware GPU when one is usable, otherwise the CPU (the reason is
    /// logged); a software adapter only when [`EngineOptions::adapter`]
    /// names it.
    #[default]
    Auto,
}

/// The most CPU worker threads one policy may ask for.
pub const MAX_CPU_THREADS: usize = 1024;

/// How [`load_policy`] builds a decoder. The library reads no environment
/// variables: the CLI maps its flags and `AUTOGRASP_*` variables onto this.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct EngineOptions {
    /// Where to run.
    pub device: DeviceChoice,
    /// Case-insensitive substring of the GPU adapter's name; `None` takes
    /// the best compute-capable adapter.
    pub adapter: Option<String>,
    /// Widen F16 weights to F32 on the GPU even where the adapter has
    /// `SHADER_F16`.
    pub force_f32: bool,
    /// The GPU launch plan (by adapter type unless forced).
    #[cfg(feature = "gpu")]
    pub gpu_plan: crate::gpu::context::GpuPlan,
    /// Worker threads of the CPU path for this policy (its own pool); 0 =
    /// all cores (rayon's default count). At most [`MAX_CPU_THREADS`].
    pub cpu_threads: usize,
    /// The CPU path's instruction set; `None` takes the fastest this CPU
    /// has ([`Isa::detect`]). One this CPU cannot run is an
    /// [`EngineError::InvalidOption`].
    pub cpu_isa: Option<Isa>,
    /// The CPU path's workers sleep between the step's parallel regions
    /// (rayon's own idling) instead of spinning for the step's length:
    /// slower steps, but the cores are left to other work sooner. For small
    /// shared hosts; the default (false) spins.
    pub cpu_yield: bool,
    /// Nice level of the CPU path's worker threads, -20 to 19; 0 leaves
    /// them as they are. Negative levels need `CAP_SYS_NICE` (or an
    /// `RLIMIT_NICE` allowance); a refusal is one warning, not an error.
    pub cpu_nice: i32,
}

#[cfg(feature = "gpu")]
impl EngineOptions {
    /// The GPU context options these engine options select.
    pub fn gpu_options(&self) -> crate::gpu::GpuOptions {
        crate::gpu::GpuOptions {
            adapter: self.adapter.clone(),
            allow_f16: !self.force_f32,
            plan: self.gpu_plan,
        }
    }
}

/// Build the decoder for `weights` as `options` say. The returned policy
/// checks every step: inputs are validated and a NaN or infinite output is
/// [`EngineError::NonFiniteOutput`], never a success.
pub fn load_policy(
    weights: &ModelWeights,
    options: &EngineOptions,
) -> Result<Box<dyn Policy>, EngineError> {
    let inner: Box<dyn Policy> = match options.device {
        DeviceChoice::Cpu => Box::new(CpuPolicy::new(weights, options)?),
        DeviceChoice::Gpu => gpu_policy(weights, options)?,
        DeviceChoice::Auto => match auto_gpu(weights, options) {
            Ok(gpu) => gpu,
            Err(reason) => {
                tracing::warn!("{reason}; running on the CPU");
                Box::new(CpuPolicy::new(weights, options)?)
            }
        },
    };
    Ok(Box::new(CheckedPolicy { inner }))
}

#[cfg(feature = "gpu")]
fn gpu_policy(
    weights: &ModelWeights,
    options: &EngineOptions,
) -> Result<Box<dyn Policy>, EngineError> {
    let ctx = crate::gpu::GpuContext::with_options(&options.gpu_options())?;
    Ok(Box::new(crate::gpu::GpuDecoder::with_context(
        ctx, weights,
    )?))
}

#[cfg(not(feature = "gpu"))]
fn gpu_policy(
    _weights: &ModelWeights,
    _options: &EngineOptions,
) -> Result<Box<dyn Policy>, EngineError> {
    Err(EngineError::DeviceUnavailable(NO_GPU_SUPPORT.to_string()))
}

/// Why a build without the `gpu` feature cannot run on a GPU.
#[cfg(not(feature = "gpu"))]
const NO_GPU_SUPPORT: &str =
    "no GPU support: autograsp-engine was built without the `gpu` feature (CPU only)";

/// The GPU decoder `auto` takes: a hardware adapter, or a software one
/// (lavapipe) only when [`EngineOptions::adapter`] names it, since on the
/// same CPU the CPU path is many times faster. The error is the reason to
/// fall back.
#[cfg(feature = "gpu")]
fn auto_gpu(weights: &ModelWeights, options: &EngineOptions) -> Result<Box<dyn Policy>, String> {
    // Decided from the adapters' descriptions: no device is opened (and no
    // instance kept) for an adapter that will not be used.
    let adapter = crate::gpu::context::preferred_adapter(&options.gpu_options())
        .map_err(|e| format!("no usable GPU ({e})"))?;
    if adapter.device_type == crate::gpu::wgpu::DeviceType::Cpu && options.adapter.is_none() {
        return Err(format!(
            "the best GPU adapter is the software renderer {:?}, slower than the CPU path (name it as the adapter, e.g. {}=<name>, or use --device gpu to run on it anyway)",
            adapter.name,
            crate::gpu::context::ADAPTER_ENV
        ));
    }
    let ctx = crate::gpu::GpuContext::with_options(&options.gpu_options())
        .map_err(|e| format!("no usable GPU ({e})"))?;
    match crate::gpu::GpuDecoder::with_context(ctx, weights) {
        Ok(gpu) => Ok(Box::new(gpu)),
        Err(e) => Err(format!("GPU decoder failed to load ({e})")),
    }
}

#[cfg(not(feature = "gpu"))]
fn auto_gpu(_weights: &ModelWeights, _options: &EngineOptions) -> Result<Box<dyn Policy>, String> {
    Err(NO_GPU_SUPPORT.to_string())
}

/// The CPU decoder on its own rayon pool, so `cpu_threads` bounds this
/// policy's workers whatever else the process runs, and each step runs as
/// one job inside the pool.
struct CpuPolicy {
    pool: rayon::ThreadPool,
    decoder: crate::cpu::CpuDecoder,
    /// Keep the other workers awake for the step's length ([`keep_awake`]).
    spin: bool,
}

/// Sets the calling worker's nice level (Linux: per thread); the first
/// refusal among the pool's workers is logged once.
fn set_thread_nice(nice: i32, refused: &AtomicBool) {
    if nice == 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid has no preconditions; setpriority on this thread.
        let rc = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, nice)
        };
        if rc != 0 && !refused.swap(true, Ordering::Relaxed) {
            tracing::warn!(
                "CPU workers: nice {nice} refused ({}); they run at normal priority",
                std::io::Error::last_os_error()
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    if !refused.swap(true, Ordering::Relaxed) {
        tracing::warn!("CPU workers: nice levels are set on Linux only");
    }
}

impl CpuPolicy {
    fn new(weights: &ModelWeights, options: &EngineOptions) -> Result<Self, EngineError> {
        let threads = options.cpu_threads;
        let isa = options.cpu_isa.unwrap_or_else(Isa::detect);
        if !isa.is_available() {
            let names: Vec<&str> = Isa::available().into_iter().map(Isa::name).collect();
            return Err(EngineError::InvalidOption {
                name: "cpu_isa",
                value: isa.name().to_string(),
                expected: format!("one this CPU runs: {}", names.join(", ")),
            });
        }
        if threads > MAX_CPU_THREADS {
            return Err(EngineError::InvalidOption {
                name: "cpu_threads",
                value: threads.to_string(),
                expected: format!("0 (all cores) to {MAX_CPU_THREADS}"),
            });
        }
        // 0 is every core (rayon's default count, which RAYON_NUM_THREADS
        // sets). The step still runs inside a pool of its own: the calling
        // thread then works as one of its workers, where work injected
        // into the global pool from outside woke a worker and put the
        // caller to sleep at each of the step's ~80 parallel regions.
        let threads = match threads {
            0 => rayon::current_num_threads(),
            n => n,
        };
        if !(-20..=19).contains(&options.cpu_nice) {
            return Err(EngineError::InvalidOption {
                name: "cpu_nice",
                value: options.cpu_nice.to_string(),
                expected: "-20 to 19".to_string(),
            });
        }
        let nice = options.cpu_nice;
        let refused = std::sync::Arc::new(AtomicBool::new(false));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("autograsp-cpu-{i}"))
            .start_handler(move |_| set_thread_nice(nice, &refused))
            .build()
            .map_err(|e| EngineError::CpuThreads {
                threads,
                message: e.to_string(),
            })?;
        // Built inside the pool, so anything sized by the thread count sees
        // this pool's.
        let decoder = pool.install(|| crate::cpu::CpuDecoder::with_isa(weights, isa))?;
        Ok(Self {
            pool,
            decoder,
            spin: !options.cpu_yield,
        })
    }

    /// Run `f` as one job inside the pool, with the pool's other workers
    /// kept awake for its whole length ([`keep_awake`]).
    fn run<R: Send>(&mut self, f: impl FnOnce(&mut crate::cpu::CpuDecoder) -> R + Send) -> R {
        let decoder = &mut self.decoder;
        if !self.spin {
            return self.pool.install(|| f(decoder));
        }
        self.pool.install(|| {
            let owner = rayon::current_thread_index();
            let done = AtomicBool::new(false);
            rayon::scope(|s| {
                for _ in 1..rayon::current_num_threads() {
                    s.spawn(|_| keep_awake(&done, owner));
                }
                let r = f(decoder);
                done.store(true, Ordering::Release);
                r
            })
        })
    }
}

/// Keep this worker looking for the step's work until `done`: the step's
/// ~80 parallel regions are a few hundred µs apart, and a rayon worker
/// that finds nothing to do soon sleeps, to be woken (a futex call and a
/// wake-up, slow in a VM) at the next region. Does nothing on `owner`, the
/// thread that runs the step (which runs this job itself only once the step
/// is over, or while no other worker has taken it), and gives up after
/// [`KEEP_AWAKE_MAX`], so it can never hold a worker or the step.
/// Whole step, `autograsp bench --device cpu --config paper` on 2 threads,
/// 3 rounds alternating: 34.5-35.2 against 36.1-38.3 ms.
fn keep_awake(done: &AtomicBool, owner: Option<usize>) {
    if rayon::current_thread_index() == owner {
        return;
    }
    let start = Instant::now();
    let mut idle = 0u32;
    while !done.load(Ordering::Acquire) {
        if rayon::yield_now() == Some(rayon::Yield::Executed) {
            idle = 0;
            continue;
        }
        idle = idle.saturating_add(1);
        if idle < SPIN_POLLS {
            std::hint::spin_loop();
        } else {
            // Idle for a while: let any other runnable thread on this core
            // (a host's control tick) run first; a no-op when there is none.
            std::thread::yield_now();
        }
        if start.elapsed() > KEEP_AWAKE_MAX {
            break;
        }
    }
}

/// Idle polls [`keep_awake`] spins through before it yields the core to
/// the OS between polls (tens of µs: longer than most gaps between the
/// step's regions).
const SPIN_POLLS: u32 = 256;

/// The longest a worker spins for one step ([`keep_awake`]).
const KEEP_AWAKE_MAX: Duration = Duration::from_secs(1);

impl Policy for CpuPolicy {
    fn config(&self) -> &ModelConfig {
        self.decoder.config()
    }

    fn device(&self) -> String {
        self.pool.install(|| self.decoder.device())
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        self.run(|d| d.infer(input))
    }

    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        self.run(|d| d.infer_traced(input))
    }

    fn last_timing(&self) -> Option<StepTiming> {
        self.decoder.last_timing()
    }

    fn last_launches(&self) -> Option<StepLaunches> {
        self.decoder.last_launches()
    }
}

/// The one place both executors' steps are checked: inputs validated before
/// the step, every output value after it.
struct CheckedPolicy {
    inner: Box<dyn Policy>,
}

impl CheckedPolicy {
    /// The first traced stage holding a non-finite value, re-running the
    /// step traced; `fallback` (the position in the actions) when the
    /// re-run does not reproduce it.
    fn locate_non_finite(&mut self, input: &PolicyInput<'_>, fallback: usize) -> EngineError {
        match self.inner.infer_traced(input) {
            Ok(trace) => first_non_finite(&trace).unwrap_or(EngineError::NonFiniteOutput {
                stage: "actions",
                index: fallback,
            }),
            Err(_) => EngineError::NonFiniteOutput {
                stage: "actions",
                index: fallback,
            },
        }
    }
}

/// [`EngineError::NonFiniteOutput`] for the first stage of `trace` that
/// holds a NaN or infinity.
fn first_non_finite(trace: &Trace) -> Option<EngineError> {
    trace.stages.iter().find_map(|stage| {
        stage
            .data
            .iter()
            .position(|v| !v.is_finite())
            .map(|index| EngineError::NonFiniteOutput {
                stage: stage.name,
                index,
            })
    })
}

impl Policy for CheckedPolicy {
    fn config(&self) -> &ModelConfig {
        self.inner.config()
    }

    fn device(&self) -> String {
        self.inner.device()
    }

    fn infer(&mut self, input: &PolicyInput<'_>) -> Result<Actions, EngineError> {
        input.validate(self.inner.config())?;
        let actions = self.inner.infer(input)?;
        let expected = self.inner.config().chunk * self.inner.config().joints;
        if actions.values.len() != expected {
            return Err(EngineError::OutputShape {
                expected,
                actual: actions.values.len(),
            });
        }
        match actions.values.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(self.locate_non_finite(input, index)),
            None => Ok(actions),
        }
    }

    fn infer_traced(&mut self, input: &PolicyInput<'_>) -> Result<Trace, EngineError> {
        input.validate(self.inner.config())?;
        let trace = self.inner.infer_traced(input)?;
        match first_non_finite(&trace) {
            Some(e) => Err(e),
            None => Ok(trace),
        }
    }

    fn last_timing(&self) -> Option<StepTiming> {
        self.inner.last_timing()
    }

    fn last_launches(&self) -> Option<StepLaunches> {
        self.inner.last_launches()
    }
}
