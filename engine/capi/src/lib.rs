//! The C ABI of autograsp: `autograsp.h` over the engine and the temporal
//! ensemble, built as `libautograsp.a` and `libautograsp.so`.
//!
//! `autograsp.h` is generated from this file by cbindgen (`cbindgen.toml`;
//! `tests/header.rs` fails when the checked-in header differs, and
//! `AUTOGRASP_WRITE_HEADER=1` rewrites it), so the doc comments of the
//! exported items are the header's comments: they are written for C.
//!
//! Every entry point:
//! - checks its pointers and lengths (`AG_ERR_ARGUMENT`) before reading;
//! - catches panics (`AG_ERR_INTERNAL`), so none crosses into C;
//! - on failure, stores the message (the CLI's wording: the error chain
//!   joined by ": ") in a thread-local that `ag_last_error` returns, and on
//!   success clears it;
//! - leaves its handle as it was when it refuses a call;
//! - finds its handle in a registry of live handles before using it: a
//!   handle C holds is a key (never reused) into that registry, not a
//!   pointer the library dereferences, so a closed, freed or made-up
//!   handle is `AG_ERR_HANDLE`, not undefined behaviour;
//! - takes its handle's lock without waiting: a second thread on the same
//!   handle at the same time gets `AG_ERR_BUSY`, never a result computed
//!   on a half-updated decoder.
//!
//! The 0.2.0 entry points (`ag_options_default`, `ag_policy_open` and
//! their caller-allocated `ag_options` struct) stay, with their 0.2.0
//! layout, in [`v0_2`]; the header no longer declares them.
#![allow(non_camel_case_types)]

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, LazyLock, Mutex, MutexGuard, TryLockError};

use autograsp_engine::ops::isa::Isa;
use autograsp_engine::{
    DeviceChoice, EngineError, EngineOptions, Policy, PolicyInput, TemporalEnsemble,
};
use autograsp_loaders::ModelWeights;

pub mod v0_2;

/// The version of the ABI this header declares. A host passes it to
/// ag_policy_load; a library older than the header (ag_abi_version() less
/// than the host's AG_ABI_VERSION) refuses with AG_ERR_VERSION. It grows by
/// one with each release that adds to the ABI; a release that changed or
/// removed anything would change the soname (libautograsp.so.0) instead.
pub const AG_ABI_VERSION: u32 = 1;

/// The largest CPU worker count (ag_options_set_cpu_threads); more is
/// AG_ERR_ARGUMENT.
pub const AG_MAX_CPU_THREADS: u32 = 1024;

const _: () = assert!(AG_MAX_CPU_THREADS as usize == autograsp_engine::MAX_CPU_THREADS);

/// The nice levels ag_options_set_cpu_nice takes (not in the header: a
/// negative literal in a macro is a trap for C).
const CPU_NICE: std::ops::RangeInclusive<i32> = -20..=19;

/// A call's outcome. The library only returns these values; a host may
/// switch on them (AG_ERR_VERSION is new in ABI version 1).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ag_status {
    /// Success.
    AG_OK = 0,
    /// A null pointer, a wrong length or a bad option value.
    AG_ERR_ARGUMENT = 1,
    /// The checkpoint cannot be read or fails validation.
    AG_ERR_CHECKPOINT = 2,
    /// No usable device for the requested choice.
    AG_ERR_DEVICE = 3,
    /// Non-finite input values.
    AG_ERR_INPUT = 4,
    /// The step failed: device lost, non-finite output.
    AG_ERR_INFERENCE = 5,
    /// A bug (a caught panic); the handle must be closed.
    AG_ERR_INTERNAL = 6,
    /// The ensemble has no chunk yet.
    AG_ERR_EMPTY = 7,
    /// Not a live handle: closed or freed already, or not from this library.
    AG_ERR_HANDLE = 8,
    /// Another thread is using this handle right now; nothing was done.
    AG_ERR_BUSY = 9,
    /// The host was built against a newer autograsp.h than this library
    /// implements (or passed an ABI version no header defined): link a
    /// library at least as new as the header.
    AG_ERR_VERSION = 10,
}

/// Where to run (AG_DEVICE_*). An integer, not a C enum, so that any value
/// a host passes is representable and an unknown one is AG_ERR_ARGUMENT.
pub type ag_device = u32;

/// The CPU path.
pub const AG_DEVICE_CPU: ag_device = 0;
/// A GPU adapter.
pub const AG_DEVICE_GPU: ag_device = 1;
/// A hardware GPU when usable, otherwise the CPU (the default).
pub const AG_DEVICE_AUTO: ag_device = 2;

/// The model's sizes, from ag_policy_config. Caller-allocated and frozen:
/// it never gains a field (a new size gets a getter of its own).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ag_config {
    /// Frame height H.
    pub image_height: u32,
    /// Frame width W.
    pub image_width: u32,
    /// Proprio rows p.
    pub history: u32,
    /// Actions per step k.
    pub chunk: u32,
    /// Latent size Z.
    pub latent_dim: u32,
    /// Joints J.
    pub joints: u32,
    /// Force readings F.
    pub forces: u32,
}

/// Options of ag_policy_load, opaque: made by ag_options_new, changed by
/// the ag_options_set_* setters, freed by ag_options_free. A handle like
/// the others (a registry key, never dereferenced).
pub struct ag_options {
    _opaque: [u8; 0],
}

/// An open policy (opaque). A handle is a registry key, never
/// dereferenced; this type only gives it a name.
pub struct ag_policy {
    _opaque: [u8; 0],
}

/// A temporal ensemble (opaque), a registry key like ag_policy.
pub struct ag_ensemble {
    _opaque: [u8; 0],
}

/// What a live options handle holds.
struct OptionsSlot {
    options: Mutex<EngineOptions>,
}

/// What a live policy handle holds.
struct PolicySlot {
    config: ag_config,
    frame_len: usize,
    proprio_len: usize,
    latent_len: usize,
    actions_len: usize,
    /// What it runs on, read once at open.
    device: String,
    /// The decoder; a step holds the lock, a second thread is refused
    /// instead of waiting. Poisoned by a caught panic: the decoder may be
    /// half-updated, so further steps are refused.
    policy: Mutex<Box<dyn Policy>>,
}

/// What a live ensemble handle holds.
struct EnsembleSlot {
    chunk_len: usize,
    ensemble: Mutex<TemporalEnsemble>,
}

/// The live handles of one kind, by key.
type Registry<T> = LazyLock<Mutex<HashMap<usize, Arc<T>>>>;

static POLICIES: Registry<PolicySlot> = LazyLock::new(|| Mutex::new(HashMap::new()));
static ENSEMBLES: Registry<EnsembleSlot> = LazyLock::new(|| Mutex::new(HashMap::new()));
static OPTIONS: Registry<OptionsSlot> = LazyLock::new(|| Mutex::new(HashMap::new()));

/// The next handle key: 16-byte steps from 16, never reused, so a stale
/// handle never names a newer one (2^60 handles before it would wrap).
static NEXT_KEY: AtomicUsize = AtomicUsize::new(1);

fn registry<T>(r: &'static Registry<T>) -> MutexGuard<'static, HashMap<usize, Arc<T>>> {
    // Nothing panics while the registry is locked; should it have, the
    // map itself is still consistent.
    r.lock().unwrap_or_else(|e| e.into_inner())
}

/// Register `slot` and return its key.
fn register<T>(r: &'static Registry<T>, slot: T) -> usize {
    let key = NEXT_KEY.fetch_add(1, Ordering::Relaxed).wrapping_mul(16);
    registry(r).insert(key, Arc::new(slot));
    key
}

/// The live slot behind `handle` (`what` names the argument), or
/// `AG_ERR_ARGUMENT` for NULL and `AG_ERR_HANDLE` for anything not live.
fn lookup<T>(r: &'static Registry<T>, handle: usize, what: &str) -> Result<Arc<T>, Failure> {
    if handle == 0 {
        return Err(Failure::argument(format!("`{what}` is NULL")));
    }
    registry(r)
        .get(&handle)
        .cloned()
        .ok_or_else(|| not_live(handle, what))
}

fn not_live(handle: usize, what: &str) -> Failure {
    Failure::new(
        ag_status::AG_ERR_HANDLE,
        format!(
            "`{what}` ({handle:#x}) is not a live handle: closed or freed already, or not from this library"
        ),
    )
}

fn busy(what: &str) -> Failure {
    Failure::new(
        ag_status::AG_ERR_BUSY,
        format!(
            "`{what}` is in use by another thread right now; nothing was done (use one handle from one thread at a time)"
        ),
    )
}

/// Remove `handle` from `r` unless another thread holds its lock
/// (`AG_ERR_BUSY`); NULL is a no-op. The slot is dropped after the
/// registry is unlocked.
fn unregister<T>(
    r: &'static Registry<T>,
    handle: usize,
    what: &str,
    in_use: impl Fn(&T) -> bool,
) -> Result<(), Failure> {
    if handle == 0 {
        return Ok(());
    }
    let removed = {
        let mut live = registry(r);
        let slot = live.get(&handle).ok_or_else(|| not_live(handle, what))?;
        if in_use(slot) {
            return Err(busy(what));
        }
        live.remove(&handle)
    };
    drop(removed);
    Ok(())
}

/// Whether another thread holds `m` right now.
fn locked<T: ?Sized>(m: &Mutex<T>) -> bool {
    matches!(m.try_lock(), Err(TryLockError::WouldBlock))
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
    /// The message of a panic caught on this thread, set by the hook.
    static PANIC_MESSAGE: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// A refused or failed call: its status and message.
struct Failure {
    status: ag_status,
    message: String,
}

impl Failure {
    fn new(status: ag_status, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }

    fn argument(message: impl Into<String>) -> Self {
        Self::new(ag_status::AG_ERR_ARGUMENT, message)
    }
}

// The error and its causes joined by ": ", as the CLI prints them.
use autograsp_loaders::error_chain as chain;

fn set_last_error(message: &str) {
    // One line whatever a path or a key holds: control characters (an
    // interior NUL among them, which C could not see past) are escaped.
    let text = CString::new(autograsp_loaders::escape_controls(message)).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
}

fn clear_last_error() {
    LAST_ERROR.with(|e| *e.borrow_mut() = CString::default());
}

/// Install, once per process, a panic hook that records the message for
/// `ag_last_error` instead of printing it: the library writes nothing to
/// stdout or stderr.
fn quiet_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        std::panic::set_hook(Box::new(|info| {
            let what = info
                .payload()
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| info.payload().downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            let at = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            // The unit tests' own failed assertions are panics too: shown
            // there, never in the library.
            #[cfg(test)]
            eprintln!("panic: {what}{at}");
            PANIC_MESSAGE.with(|m| *m.borrow_mut() = Some(format!("{what}{at}")));
        }));
    });
}

/// Run one entry point's body: catch a panic, record the message, return
/// the status. `on_panic` runs after a caught panic (to mark a handle).
fn guard(body: impl FnOnce() -> Result<(), Failure>, on_panic: impl FnOnce()) -> ag_status {
    quiet_panics();
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => {
            clear_last_error();
            ag_status::AG_OK
        }
        Ok(Err(f)) => {
            set_last_error(&f.message);
            f.status
        }
        Err(_) => {
            on_panic();
            let what = PANIC_MESSAGE
                .with(|m| m.borrow_mut().take())
                .unwrap_or_else(|| "unknown panic".to_string());
            set_last_error(&format!(
                "internal error (a bug in autograsp; close the handle): {what}"
            ));
            ag_status::AG_ERR_INTERNAL
        }
    }
}

/// `ptr` as an exclusive reference, or `AG_ERR_ARGUMENT` naming `what`.
///
/// # Safety
/// A non-null `ptr` must point to a live, aligned `T` no one else uses.
unsafe fn non_null_mut<'a, T>(ptr: *mut T, what: &str) -> Result<&'a mut T, Failure> {
    // SAFETY: the caller's contract; null is refused here.
    unsafe { ptr.as_mut() }.ok_or_else(|| Failure::argument(format!("`{what}` is NULL")))
}

/// Check a buffer argument: non-null, aligned, exactly `expected` elements.
fn check_buffer<T>(ptr: *const T, len: usize, expected: usize, what: &str) -> Result<(), Failure> {
    if ptr.is_null() {
        return Err(Failure::argument(format!("`{what}` is NULL")));
    }
    if !ptr.is_aligned() {
        return Err(Failure::argument(format!(
            "`{what}` is not aligned to {} bytes",
            std::mem::align_of::<T>()
        )));
    }
    if len != expected {
        return Err(Failure::argument(format!(
            "`{what}`: expected {expected} values, got {len}"
        )));
    }
    Ok(())
}

/// The library's version, a static NUL-terminated string such as "0.3.0".
#[unsafe(no_mangle)]
pub extern "C" fn ag_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The ABI version this library implements: the AG_ABI_VERSION of the
/// header it was built with. A host may compare it with its own
/// AG_ABI_VERSION; ag_policy_load does.
#[unsafe(no_mangle)]
pub extern "C" fn ag_abi_version() -> u32 {
    AG_ABI_VERSION
}

/// This thread's last error message, "" if the last call succeeded or none
/// was made. Valid until the next autograsp call on this thread.
#[unsafe(no_mangle)]
pub extern "C" fn ag_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// New options with the defaults: AG_DEVICE_AUTO, no adapter, one worker
/// per core, F16 weights kept, the fastest instruction set, spinning
/// workers, nice level unchanged. On success *out holds a handle to free
/// with ag_options_free; on failure *out is NULL.
///
/// # Safety
/// `out` is NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_options_new(out: *mut *mut ag_options) -> ag_status {
    guard(
        || {
            // SAFETY: the caller's contract.
            let out = unsafe { non_null_mut(out, "out") }?;
            *out = std::ptr::null_mut();
            let key = register(
                &OPTIONS,
                OptionsSlot {
                    options: Mutex::new(EngineOptions::default()),
                },
            );
            *out = std::ptr::without_provenance_mut(key);
            Ok(())
        },
        || {},
    )
}

/// Free options. NULL is a no-op (AG_OK); freed already: AG_ERR_HANDLE; in
/// use by another thread: AG_ERR_BUSY (kept). A policy loaded with them
/// keeps its own copy: they may be freed right after ag_policy_load.
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_free(options: *mut ag_options) -> ag_status {
    guard(
        || unregister(&OPTIONS, options.addr(), "options", |o| locked(&o.options)),
        || {},
    )
}

/// Change the options behind `options` with `set` (which may refuse).
fn with_options(
    options: *mut ag_options,
    set: impl FnOnce(&mut EngineOptions) -> Result<(), Failure>,
) -> ag_status {
    guard(
        || {
            let slot = lookup(&OPTIONS, options.addr(), "options")?;
            let mut o = lock_options(&slot)?;
            // A refused value leaves the options as they were.
            let mut changed = o.clone();
            set(&mut changed)?;
            *o = changed;
            Ok(())
        },
        || {},
    )
}

/// The options' lock, without waiting (`AG_ERR_BUSY`). Nothing panics
/// while it is held; should something have, the options are still whole.
fn lock_options(slot: &OptionsSlot) -> Result<MutexGuard<'_, EngineOptions>, Failure> {
    match slot.options.try_lock() {
        Ok(g) => Ok(g),
        Err(TryLockError::WouldBlock) => Err(busy("options")),
        Err(TryLockError::Poisoned(p)) => Ok(p.into_inner()),
    }
}

/// The engine's device choice for an `ag_device` value.
fn device_choice(device: ag_device) -> Result<DeviceChoice, Failure> {
    match device {
        AG_DEVICE_CPU => Ok(DeviceChoice::Cpu),
        AG_DEVICE_GPU => Ok(DeviceChoice::Gpu),
        AG_DEVICE_AUTO => Ok(DeviceChoice::Auto),
        other => Err(Failure::argument(format!(
            "option `device`: {other} is not an ag_device (expected 0 = AG_DEVICE_CPU, 1 = AG_DEVICE_GPU, 2 = AG_DEVICE_AUTO)"
        ))),
    }
}

/// The adapter option for a C string: NULL or blank is none.
///
/// # Safety
/// `adapter` is NULL or NUL-terminated.
unsafe fn adapter_option(adapter: *const c_char) -> Result<Option<String>, Failure> {
    // SAFETY: the caller's contract.
    Ok(unsafe { option_str(adapter, "adapter") }?
        .filter(|s| !s.trim().is_empty())
        .map(str::to_string))
}

/// The instruction set a C string names: NULL is none (the fastest).
///
/// # Safety
/// `name` is NULL or NUL-terminated.
unsafe fn isa_option(name: *const c_char) -> Result<Option<Isa>, Failure> {
    // SAFETY: the caller's contract.
    let Some(name) = unsafe { option_str(name, "cpu_isa") }? else {
        return Ok(None);
    };
    Isa::from_name(name).map(Some).ok_or_else(|| {
        Failure::argument(format!(
            "option `cpu_isa`: {name:?} is not an instruction set (expected \"amx\", \"avx512\", \"avx2\", \"neon\", \"portable\" or NULL)"
        ))
    })
}

/// The worker count option: at most AG_MAX_CPU_THREADS.
fn threads_option(cpu_threads: u32) -> Result<usize, Failure> {
    if cpu_threads > AG_MAX_CPU_THREADS {
        return Err(Failure::argument(format!(
            "option `cpu_threads`: {cpu_threads} is out of range (expected 0 (all cores) to {AG_MAX_CPU_THREADS})"
        )));
    }
    usize::try_from(cpu_threads)
        .map_err(|_| Failure::argument("option `cpu_threads` does not fit this platform"))
}

/// Where to run: AG_DEVICE_CPU, AG_DEVICE_GPU or AG_DEVICE_AUTO (the
/// default); any other value is AG_ERR_ARGUMENT.
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_set_device(options: *mut ag_options, device: ag_device) -> ag_status {
    with_options(options, |o| {
        o.device = device_choice(device)?;
        Ok(())
    })
}

/// A case-insensitive substring of the GPU adapter's name; NULL or "" (the
/// default) takes the best compute-capable adapter. The string is copied.
///
/// # Safety
/// `adapter` is NULL or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_options_set_adapter(
    options: *mut ag_options,
    adapter: *const c_char,
) -> ag_status {
    with_options(options, |o| {
        // SAFETY: the caller's contract.
        o.adapter = unsafe { adapter_option(adapter) }?;
        Ok(())
    })
}

/// Worker threads of the CPU path for a policy loaded with these options
/// (its own pool): 0 (the default) is one per core, at most
/// AG_MAX_CPU_THREADS.
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_set_cpu_threads(
    options: *mut ag_options,
    cpu_threads: u32,
) -> ag_status {
    with_options(options, |o| {
        o.cpu_threads = threads_option(cpu_threads)?;
        Ok(())
    })
}

/// Widen F16 weights to F32 on the GPU even where the adapter has
/// SHADER_F16 (default false).
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_set_force_f32(options: *mut ag_options, force_f32: bool) -> ag_status {
    with_options(options, |o| {
        o.force_f32 = force_f32;
        Ok(())
    })
}

/// The CPU path's instruction set: "amx", "avx512", "avx2", "neon" or
/// "portable" (as AUTOGRASP_CPU_ISA for the CLI); NULL (the default) is the
/// fastest this CPU has. An unknown name is AG_ERR_ARGUMENT here; one this
/// CPU cannot run is AG_ERR_ARGUMENT from ag_policy_load, whose message
/// names the sets it can.
///
/// # Safety
/// `cpu_isa` is NULL or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_options_set_cpu_isa(
    options: *mut ag_options,
    cpu_isa: *const c_char,
) -> ag_status {
    with_options(options, |o| {
        // SAFETY: the caller's contract.
        o.cpu_isa = unsafe { isa_option(cpu_isa) }?;
        Ok(())
    })
}

/// Whether the CPU path's workers sleep between a step's parallel regions
/// (true) instead of spinning for the step's length (false, the default):
/// slower steps, but the cores are left to other work sooner. For small
/// hosts shared with other work (the CLI's --cpu-yield).
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_set_cpu_yield(options: *mut ag_options, cpu_yield: bool) -> ag_status {
    with_options(options, |o| {
        o.cpu_yield = cpu_yield;
        Ok(())
    })
}

/// Nice level of the CPU path's worker threads, -20 to 19; 0 (the default) leaves them at the host's. A
/// negative level (above normal priority, the CLI's --inference-nice) needs
/// CAP_SYS_NICE or an RLIMIT_NICE allowance; where the host refuses it the
/// workers run at normal priority and the load still succeeds. A value out
/// of range is AG_ERR_ARGUMENT.
#[unsafe(no_mangle)]
pub extern "C" fn ag_options_set_cpu_nice(options: *mut ag_options, cpu_nice: i32) -> ag_status {
    with_options(options, |o| {
        if !CPU_NICE.contains(&cpu_nice) {
            return Err(Failure::argument(format!(
                "option `cpu_nice`: {cpu_nice} is out of range (expected {} to {})",
                CPU_NICE.start(),
                CPU_NICE.end()
            )));
        }
        o.cpu_nice = cpu_nice;
        Ok(())
    })
}

/// The string option `what` at `ptr`: None for NULL, an argument error if
/// it is not UTF-8.
///
/// # Safety
/// `ptr` is NULL or a NUL-terminated string that outlives the result.
unsafe fn option_str<'a>(ptr: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if ptr.is_null() {
        return Ok(None);
    }
    // SAFETY: the caller's contract.
    let s = unsafe { CStr::from_ptr(ptr) };
    s.to_str()
        .map(Some)
        .map_err(|_| Failure::argument(format!("option `{what}` is not valid UTF-8")))
}

/// The `ag_config` of a loaded model: every size must fit `uint32_t`.
fn config_of(cfg: &autograsp_loaders::ModelConfig) -> Result<ag_config, Failure> {
    let field = |name: &str, v: usize| {
        u32::try_from(v).map_err(|_| {
            Failure::new(
                ag_status::AG_ERR_CHECKPOINT,
                format!("checkpoint `{name}` = {v} does not fit the C ABI's uint32_t"),
            )
        })
    };
    Ok(ag_config {
        image_height: field("image_height", cfg.image_height)?,
        image_width: field("image_width", cfg.image_width)?,
        history: field("history", cfg.history)?,
        chunk: field("chunk", cfg.chunk)?,
        latent_dim: field("latent_dim", cfg.latent_dim)?,
        joints: field("joints", cfg.joints)?,
        forces: field("forces", cfg.forces)?,
    })
}

/// The status a policy-building error maps to.
fn open_status(err: &EngineError) -> ag_status {
    match err {
        EngineError::InvalidOption { .. } => ag_status::AG_ERR_ARGUMENT,
        _ => ag_status::AG_ERR_DEVICE,
    }
}

/// The status a step's error maps to.
fn infer_status(err: &EngineError) -> ag_status {
    match err {
        EngineError::InputShape { .. } => ag_status::AG_ERR_ARGUMENT,
        EngineError::NonFiniteInput { .. } => ag_status::AG_ERR_INPUT,
        _ => ag_status::AG_ERR_INFERENCE,
    }
}

/// Refuse a host built against a newer header than this library.
fn check_abi_version(host: u32) -> Result<(), Failure> {
    if host == 0 {
        return Err(Failure::new(
            ag_status::AG_ERR_VERSION,
            "ABI version 0 is not one autograsp.h ever declared (pass AG_ABI_VERSION)",
        ));
    }
    if host > AG_ABI_VERSION {
        return Err(Failure::new(
            ag_status::AG_ERR_VERSION,
            format!(
                "this host was built against autograsp.h ABI version {host}, but this library (autograsp {}) implements ABI version {AG_ABI_VERSION}: link the library that came with that header, or a newer one",
                env!("CARGO_PKG_VERSION")
            ),
        ));
    }
    Ok(())
}

/// Load and build a policy: the checkpoint at `path` (NUL-terminated, not
/// NULL-checked here) with these engine options.
fn open(path: *const c_char, options: &EngineOptions) -> Result<PolicySlot, Failure> {
    if path.is_null() {
        return Err(Failure::argument("`checkpoint_path` is NULL"));
    }
    // SAFETY: the caller's contract: a NUL-terminated path.
    let path = unsafe { CStr::from_ptr(path) };
    let path = std::path::Path::new(
        <std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(path.to_bytes()),
    );
    let weights = ModelWeights::load(path)
        .map_err(|e| Failure::new(ag_status::AG_ERR_CHECKPOINT, chain(&e)))?;
    let cfg = &weights.config;
    let config = config_of(cfg)?;
    let sizes = (|| {
        Some((
            cfg.image_height
                .checked_mul(cfg.image_width)?
                .checked_mul(3)?,
            cfg.history.checked_mul(cfg.proprio_width())?,
            cfg.chunk.checked_mul(cfg.joints)?,
        ))
    })();
    let Some((frame_len, proprio_len, actions_len)) = sizes else {
        return Err(Failure::new(
            ag_status::AG_ERR_CHECKPOINT,
            "checkpoint sizes overflow the address space",
        ));
    };
    let policy = autograsp_engine::load_policy(&weights, options)
        .map_err(|e| Failure::new(open_status(&e), chain(&e)))?;
    Ok(PolicySlot {
        config,
        frame_len,
        proprio_len,
        latent_len: weights.config.latent_dim,
        actions_len,
        device: policy.device(),
        policy: Mutex::new(policy),
    })
}

/// Store a new policy handle in `*out` (NULL first, the handle on success).
///
/// # Safety
/// `out` is NULL or writable.
unsafe fn open_into(
    out: *mut *mut ag_policy,
    build: impl FnOnce() -> Result<PolicySlot, Failure>,
) -> Result<(), Failure> {
    // SAFETY: the caller's contract.
    let out = unsafe { non_null_mut(out, "out") }?;
    *out = std::ptr::null_mut();
    let key = register(&POLICIES, build()?);
    *out = std::ptr::without_provenance_mut(key);
    Ok(())
}

/// Load the checkpoint at `checkpoint_path` (safetensors, MODEL.md) and
/// build its decoder as `options` say (NULL: the defaults; the options may
/// be freed afterwards). Pass AG_ABI_VERSION as `abi_version`: a library
/// older than the host's header refuses with AG_ERR_VERSION before reading
/// anything else. On success *out holds a handle to close with
/// ag_policy_close; on failure *out is NULL.
///
/// # Safety
/// `checkpoint_path` is NULL or a NUL-terminated path; `out` is NULL or
/// writable; `options` may be any value (a dead handle is AG_ERR_HANDLE).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_load(
    abi_version: u32,
    checkpoint_path: *const c_char,
    options: *const ag_options,
    out: *mut *mut ag_policy,
) -> ag_status {
    guard(
        || {
            // SAFETY: the caller's contract: NULL or writable.
            if let Some(out) = unsafe { out.as_mut() } {
                *out = std::ptr::null_mut();
            }
            check_abi_version(abi_version)?;
            let engine = if options.is_null() {
                EngineOptions::default()
            } else {
                let slot = lookup(&OPTIONS, options.addr(), "options")?;
                let o = lock_options(&slot)?;
                o.clone()
            };
            // SAFETY: the caller's contract.
            unsafe { open_into(out, || open(checkpoint_path, &engine)) }
        },
        || {},
    )
}

/// The model's sizes.
///
/// # Safety
/// `out` is NULL or writable; `policy` may be any value (a dead handle is
/// `AG_ERR_HANDLE`).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_config(
    policy: *const ag_policy,
    out: *mut ag_config,
) -> ag_status {
    guard(
        || {
            let p = lookup(&POLICIES, policy.addr(), "policy")?;
            // SAFETY: the caller's contract.
            let out = unsafe { non_null_mut(out, "out") }?;
            *out = p.config;
            Ok(())
        },
        || {},
    )
}

/// What the policy runs on, e.g. "cpu (2 threads)", written like
/// `snprintf`: at most `buf_len - 1` bytes and a NUL into `buf`. Returns
/// the full length (without the NUL); 0 with the message set when `policy`
/// is NULL, or `buf` is NULL while `buf_len` is not 0.
///
/// # Safety
/// `buf` is NULL or `buf_len` writable bytes; `policy` may be any value.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_device(
    policy: *const ag_policy,
    buf: *mut c_char,
    buf_len: usize,
) -> usize {
    let mut full = 0usize;
    guard(
        || {
            let p = lookup(&POLICIES, policy.addr(), "policy")?;
            if buf.is_null() && buf_len != 0 {
                return Err(Failure::argument("`buf` is NULL but `buf_len` is not 0"));
            }
            let bytes = p.device.as_bytes();
            let bytes = &bytes[..bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len())];
            full = bytes.len();
            if buf_len > 0 {
                let n = full.min(buf_len - 1);
                // SAFETY: `buf` has `buf_len > n` writable bytes.
                unsafe {
                    std::ptr::copy_nonoverlapping(bytes.as_ptr(), buf.cast::<u8>(), n);
                    *buf.add(n) = 0;
                }
            }
            Ok(())
        },
        || {},
    );
    full
}

/// One step: the frame (H×W×3 RGB8, row-major, at the model's size), the
/// proprio history (`history×(joints+forces)`, oldest row first), the latent
/// (`latent_dim`) in; `chunk×joints` joint targets in degrees out, exactly
/// as `autograsp infer --json` prints them. `actions` is written only on
/// success.
///
/// One thread at a time per handle: a call while another thread's call on
/// the same handle runs is `AG_ERR_BUSY` and does nothing.
///
/// # Safety
/// Each non-NULL buffer holds its `*_len` elements; `policy` may be any
/// value (a dead handle is `AG_ERR_HANDLE`).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_infer(
    policy: *mut ag_policy,
    frame_rgb8: *const u8,
    frame_len: usize,
    proprio: *const f32,
    proprio_len: usize,
    latent: *const f32,
    latent_len: usize,
    actions: *mut f32,
    actions_len: usize,
) -> ag_status {
    guard(
        || {
            let p = lookup(&POLICIES, policy.addr(), "policy")?;
            let mut decoder = match p.policy.try_lock() {
                Ok(d) => d,
                Err(TryLockError::WouldBlock) => return Err(busy("policy")),
                Err(TryLockError::Poisoned(_)) => {
                    return Err(Failure::new(
                        ag_status::AG_ERR_INTERNAL,
                        "this handle hit an internal error earlier; close it and open a new one",
                    ));
                }
            };
            check_buffer(frame_rgb8, frame_len, p.frame_len, "frame_rgb8")?;
            check_buffer(proprio, proprio_len, p.proprio_len, "proprio")?;
            check_buffer(latent, latent_len, p.latent_len, "latent")?;
            check_buffer(actions.cast_const(), actions_len, p.actions_len, "actions")?;
            // SAFETY: checked non-null, aligned and of these lengths above;
            // the caller's contract makes them readable.
            let input = unsafe {
                PolicyInput {
                    frame: std::slice::from_raw_parts(frame_rgb8, frame_len),
                    proprio: std::slice::from_raw_parts(proprio, proprio_len),
                    latent: std::slice::from_raw_parts(latent, latent_len),
                }
            };
            let out = decoder
                .infer(&input)
                .map_err(|e| Failure::new(infer_status(&e), chain(&e)))?;
            if out.values.len() != actions_len {
                return Err(Failure::new(
                    ag_status::AG_ERR_INFERENCE,
                    format!(
                        "output `actions`: expected {actions_len} values, got {}",
                        out.values.len()
                    ),
                ));
            }
            // SAFETY: `actions` holds `actions_len` writable floats (checked
            // above and the caller's contract).
            unsafe { std::slice::from_raw_parts_mut(actions, actions_len) }
                .copy_from_slice(&out.values);
            Ok(())
        },
        // A panic during the step poisons the handle's lock: later steps
        // are refused (see above).
        || {},
    )
}

/// Close a policy handle. NULL is a no-op (`AG_OK`); a handle closed
/// already (or never opened) is `AG_ERR_HANDLE`; one that another thread
/// is using right now is `AG_ERR_BUSY` and stays open.
#[unsafe(no_mangle)]
pub extern "C" fn ag_policy_close(policy: *mut ag_policy) -> ag_status {
    guard(
        || unregister(&POLICIES, policy.addr(), "policy", |p| locked(&p.policy)),
        || {},
    )
}

/// A temporal ensemble for chunks of `chunk` actions of `joints` values with
/// weight decay `m` (MODEL.md: 0.01): the control loop's code. `m` must be
/// finite and ≥ 0; `chunk` and `joints` in 1..=4096.
///
/// # Safety
/// `out` is NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_ensemble_new(
    m: f32,
    chunk: u32,
    joints: u32,
    out: *mut *mut ag_ensemble,
) -> ag_status {
    guard(
        || {
            // SAFETY: the caller's contract.
            let out = unsafe { non_null_mut(out, "out") }?;
            *out = std::ptr::null_mut();
            let too_big = || Failure::argument("`chunk` × `joints` does not fit this platform");
            let (k, j) = (
                usize::try_from(chunk).map_err(|_| too_big())?,
                usize::try_from(joints).map_err(|_| too_big())?,
            );
            let inner = TemporalEnsemble::new(m, k, j).map_err(|e| Failure::argument(chain(&e)))?;
            let chunk_len = k.checked_mul(j).ok_or_else(too_big)?;
            let key = register(
                &ENSEMBLES,
                EnsembleSlot {
                    chunk_len,
                    ensemble: Mutex::new(inner),
                },
            );
            *out = std::ptr::without_provenance_mut(key);
            Ok(())
        },
        || {},
    )
}

/// Add the chunk predicted from the observation of `step` (`chunk×joints`
/// values, row 0 for `step`). A refused chunk changes nothing.
///
/// # Safety
/// `chunk` is NULL or holds `chunk_len` floats; `ensemble` may be any value
/// (a dead handle is `AG_ERR_HANDLE`, one in use by another thread
/// `AG_ERR_BUSY`).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_ensemble_push(
    ensemble: *mut ag_ensemble,
    step: u64,
    chunk: *const f32,
    chunk_len: usize,
) -> ag_status {
    guard(
        || {
            let e = lookup(&ENSEMBLES, ensemble.addr(), "ensemble")?;
            let mut inner = lock_ensemble(&e)?;
            check_buffer(chunk, chunk_len, e.chunk_len, "chunk")?;
            // SAFETY: checked above; the caller's contract.
            let values = unsafe { std::slice::from_raw_parts(chunk, chunk_len) };
            inner
                .push(step, values)
                .map_err(|err| Failure::argument(chain(&err)))
        },
        || {},
    )
}

/// The command for `step` (`joints` values): every held chunk covering it,
/// weighted `exp(−m·rank)` with the oldest at rank 0; when none covers it,
/// the newest chunk's last action; `AG_ERR_EMPTY` before any push. Ask
/// steps in non-decreasing order.
///
/// # Safety
/// `out` is NULL or holds `out_len` writable floats; `ensemble` may be any
/// value (as for ag_ensemble_push).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_ensemble_command(
    ensemble: *mut ag_ensemble,
    step: u64,
    out: *mut f32,
    out_len: usize,
) -> ag_status {
    guard(
        || {
            let e = lookup(&ENSEMBLES, ensemble.addr(), "ensemble")?;
            let mut inner = lock_ensemble(&e)?;
            check_buffer(out.cast_const(), out_len, inner.joints(), "out")?;
            let command = match inner.command(step) {
                Some(c) => c,
                None => match inner.last_target() {
                    Some(last) => last.to_vec(),
                    None => {
                        return Err(Failure::new(
                            ag_status::AG_ERR_EMPTY,
                            "the ensemble has no chunk yet (push one first)",
                        ));
                    }
                },
            };
            // SAFETY: checked above; the caller's contract.
            unsafe { std::slice::from_raw_parts_mut(out, out_len) }.copy_from_slice(&command);
            Ok(())
        },
        || {},
    )
}

/// Free an ensemble. NULL is a no-op (`AG_OK`); one freed already is
/// `AG_ERR_HANDLE`; one in use by another thread is `AG_ERR_BUSY` and is
/// kept.
#[unsafe(no_mangle)]
pub extern "C" fn ag_ensemble_free(ensemble: *mut ag_ensemble) -> ag_status {
    guard(
        || {
            unregister(&ENSEMBLES, ensemble.addr(), "ensemble", |e| {
                locked(&e.ensemble)
            })
        },
        || {},
    )
}

/// The ensemble's lock, without waiting (`AG_ERR_BUSY`); poisoned by a
/// caught panic, it is `AG_ERR_INTERNAL` from then on, like a policy's.
fn lock_ensemble(e: &EnsembleSlot) -> Result<MutexGuard<'_, TemporalEnsemble>, Failure> {
    match e.ensemble.try_lock() {
        Ok(g) => Ok(g),
        Err(TryLockError::WouldBlock) => Err(busy("ensemble")),
        Err(TryLockError::Poisoned(_)) => Err(Failure::new(
            ag_status::AG_ERR_INTERNAL,
            "this ensemble hit an internal error earlier; free it and make a new one",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        // SAFETY: ag_last_error returns a valid NUL-terminated string.
        unsafe { CStr::from_ptr(ag_last_error()) }
            .to_string_lossy()
            .into_owned()
    }

    #[test]
    fn a_panic_is_internal_silent_and_named() {
        let status = guard(|| panic!("boom in a test"), || {});
        assert_eq!(status, ag_status::AG_ERR_INTERNAL);
        let msg = last_error();
        assert!(
            msg.contains("internal error") && msg.contains("boom in a test"),
            "{msg}"
        );
        assert!(msg.contains("lib.rs:"), "names the location: {msg}");
        // The next successful call clears it.
        assert_eq!(guard(|| Ok(()), || {}), ag_status::AG_OK);
        assert_eq!(last_error(), "");
    }

    /// A panic while a step holds the handle (poisoning its lock) makes
    /// every later step AG_ERR_INTERNAL; the handle still closes.
    #[test]
    fn a_panic_mid_step_retires_the_handle() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        let mut p: *mut ag_policy = std::ptr::null_mut();
        let status = load(&ckpt, o, &mut p);
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
        let key = p.addr();
        let slot = lookup(&POLICIES, key, "policy")
            .map_err(|f| f.message)
            .unwrap();
        let status = guard(
            || {
                let _step = slot.policy.lock();
                panic!("mid-step")
            },
            || {},
        );
        assert_eq!(status, ag_status::AG_ERR_INTERNAL);
        assert!(slot.policy.is_poisoned());
        let (frame, proprio, latent) = (
            vec![0u8; slot.frame_len],
            vec![0f32; slot.proprio_len],
            vec![0f32; slot.latent_len],
        );
        let mut actions = vec![0f32; slot.actions_len];
        drop(slot);
        let status = step_on(key, &frame, &proprio, &latent, &mut actions);
        assert_eq!(status, ag_status::AG_ERR_INTERNAL);
        assert!(last_error().contains("close it"), "{}", last_error());
        assert_eq!(ag_policy_close(p), ag_status::AG_OK);
    }

    /// Each setter stores its value, and a refused value is
    /// AG_ERR_ARGUMENT naming the option, leaving the options unchanged.
    #[test]
    fn setters_store_or_refuse_their_option() {
        let o = cpu_options();
        let before = engine_of(o);
        assert_eq!(before.device, DeviceChoice::Cpu);
        assert_eq!(before.cpu_threads, 1);
        type Setter = Box<dyn Fn(*mut ag_options) -> ag_status>;
        let refused: [(Setter, &str); 5] = [
            (Box::new(|o| ag_options_set_device(o, 9)), "`device`: 9"),
            (
                Box::new(|o| ag_options_set_cpu_threads(o, AG_MAX_CPU_THREADS + 1)),
                "`cpu_threads`: 1025",
            ),
            (
                Box::new(|o| ag_options_set_cpu_nice(o, -21)),
                "`cpu_nice`: -21",
            ),
            (
                Box::new(|o| ag_options_set_cpu_nice(o, 20)),
                "`cpu_nice`: 20",
            ),
            (
                // SAFETY: a NUL-terminated literal.
                Box::new(|o| unsafe { ag_options_set_cpu_isa(o, c"sse9".as_ptr()) }),
                "\"sse9\"",
            ),
        ];
        for (set, part) in refused {
            assert_eq!(set(o), ag_status::AG_ERR_ARGUMENT, "{part}");
            assert!(last_error().contains(part), "{part}: {}", last_error());
            assert_eq!(engine_of(o), before, "unchanged after {part}");
        }
        // SAFETY (the string setters): NUL-terminated literals.
        unsafe {
            assert_eq!(
                ag_options_set_adapter(o, c"\xff".as_ptr()),
                ag_status::AG_ERR_ARGUMENT
            );
            assert_eq!(
                ag_options_set_cpu_isa(o, c"".as_ptr()),
                ag_status::AG_ERR_ARGUMENT
            );
        }
        assert_eq!(engine_of(o), before);
        assert_eq!(ag_options_set_device(o, AG_DEVICE_AUTO), ag_status::AG_OK);
        assert_eq!(
            ag_options_set_cpu_threads(o, AG_MAX_CPU_THREADS),
            ag_status::AG_OK
        );
        assert_eq!(ag_options_set_force_f32(o, true), ag_status::AG_OK);
        assert_eq!(ag_options_set_cpu_yield(o, true), ag_status::AG_OK);
        assert_eq!(ag_options_set_cpu_nice(o, -20), ag_status::AG_OK);
        // SAFETY: NUL-terminated literals.
        unsafe {
            assert_eq!(
                ag_options_set_adapter(o, c"llvm".as_ptr()),
                ag_status::AG_OK
            );
            assert_eq!(
                ag_options_set_cpu_isa(o, c"avx2".as_ptr()),
                ag_status::AG_OK
            );
        }
        let set = engine_of(o);
        assert_eq!(
            set,
            EngineOptions {
                device: DeviceChoice::Auto,
                adapter: Some("llvm".into()),
                force_f32: true,
                cpu_threads: 1024,
                cpu_isa: Some(Isa::Avx2Fma),
                cpu_yield: true,
                cpu_nice: -20,
                ..EngineOptions::default()
            }
        );
        // NULL strings (and a blank adapter) go back to the defaults.
        // SAFETY: NULL and a literal.
        unsafe {
            assert_eq!(ag_options_set_adapter(o, c"  ".as_ptr()), ag_status::AG_OK);
            assert_eq!(
                ag_options_set_cpu_isa(o, std::ptr::null()),
                ag_status::AG_OK
            );
        }
        let cleared = engine_of(o);
        assert_eq!((cleared.adapter, cleared.cpu_isa), (None, None));
        for (name, isa) in [
            (c"amx", Isa::Amx),
            (c"AVX512", Isa::Avx512),
            (c"neon", Isa::Neon),
            (c"portable", Isa::Portable),
        ] {
            // SAFETY: a NUL-terminated literal.
            assert_eq!(
                unsafe { ag_options_set_cpu_isa(o, name.as_ptr()) },
                ag_status::AG_OK
            );
            assert_eq!(engine_of(o).cpu_isa, Some(isa), "{name:?}");
        }
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
        assert_eq!(ag_options_free(o), ag_status::AG_ERR_HANDLE);
        assert_eq!(ag_options_set_cpu_yield(o, false), ag_status::AG_ERR_HANDLE);
        assert!(last_error().contains("`options`"), "{}", last_error());
        assert_eq!(
            ag_options_set_cpu_yield(std::ptr::null_mut(), false),
            ag_status::AG_ERR_ARGUMENT
        );
        assert_eq!(ag_options_free(std::ptr::null_mut()), ag_status::AG_OK);
        // SAFETY: NULL out pointer is refused.
        assert_eq!(
            unsafe { ag_options_new(std::ptr::null_mut()) },
            ag_status::AG_ERR_ARGUMENT
        );
    }

    /// Options in use by another thread: setters, free and a load with
    /// them are AG_ERR_BUSY and change nothing.
    #[test]
    fn options_in_use_are_busy() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        let key = o.addr();
        let slot = lookup(&OPTIONS, key, "options")
            .map_err(|f| f.message)
            .unwrap();
        let held = slot.options.lock().unwrap();
        let (set, free, loaded) = std::thread::scope(|s| {
            s.spawn(|| {
                let o: *mut ag_options = std::ptr::without_provenance_mut(key);
                let mut p: *mut ag_policy = std::ptr::dangling_mut();
                let loaded = load(&ckpt, o, &mut p);
                assert!(p.is_null());
                (ag_options_set_cpu_threads(o, 2), ag_options_free(o), loaded)
            })
            .join()
            .unwrap()
        });
        assert_eq!(
            (set, free, loaded),
            (
                ag_status::AG_ERR_BUSY,
                ag_status::AG_ERR_BUSY,
                ag_status::AG_ERR_BUSY
            )
        );
        assert_eq!(held.cpu_threads, 1);
        drop(held);
        drop(slot);
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
    }

    /// A host built against a newer header (a larger AG_ABI_VERSION), or
    /// one passing 0, is refused with AG_ERR_VERSION before anything is
    /// read; this header's version and older ones load.
    #[test]
    fn a_newer_headers_abi_version_is_refused() {
        assert_eq!(ag_abi_version(), AG_ABI_VERSION);
        let ckpt = tiny_checkpoint();
        for version in [AG_ABI_VERSION + 1, u32::MAX, 0] {
            let mut p: *mut ag_policy = std::ptr::dangling_mut();
            // SAFETY: valid path and out pointer; options NULL.
            let status =
                unsafe { ag_policy_load(version, ckpt.as_ptr(), std::ptr::null(), &mut p) };
            assert_eq!(status, ag_status::AG_ERR_VERSION, "{version}");
            assert!(p.is_null(), "{version}: no handle");
            assert!(
                last_error().contains(&format!("ABI version {version}")),
                "{version}: {}",
                last_error()
            );
        }
        // The version is checked before the path and the options.
        let mut p: *mut ag_policy = std::ptr::null_mut();
        // SAFETY: NULL path and a made-up options handle: refused.
        let status = unsafe {
            ag_policy_load(
                AG_ABI_VERSION + 1,
                std::ptr::null(),
                std::ptr::without_provenance(0xdead_bee0),
                &mut p,
            )
        };
        assert_eq!(status, ag_status::AG_ERR_VERSION);
        let o = cpu_options();
        assert_eq!(load(&ckpt, o, &mut p), ag_status::AG_OK, "{}", last_error());
        assert_eq!(ag_policy_close(p), ag_status::AG_OK);
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
    }

    /// The 0.2.0 struct: ag_options_default writes its 32 bytes and no
    /// more; a field the host left as garbage is refused, not read as UB.
    #[test]
    fn the_0_2_0_struct_is_filled_and_checked() {
        use v0_2::{ag_options_default, ag_options_v0_2, engine_options};
        assert_eq!(std::mem::size_of::<ag_options_v0_2>(), 32);
        let mut buf = [0xabu8; 48];
        // SAFETY: `buf` is 48 bytes, aligned below for the struct.
        let at = buf.as_mut_ptr().align_offset(8);
        let base = buf[at..].as_mut_ptr().cast::<ag_options_v0_2>();
        // SAFETY: at least 40 bytes remain after `at` (at < 8).
        unsafe { ag_options_default(base) };
        assert!(
            buf[at + 32..].iter().all(|&b| b == 0xab),
            "nothing past 32 bytes"
        );
        // SAFETY: `base` was just filled.
        let o = unsafe { *base };
        assert_eq!(
            (o.device, o.cpu_threads, o.force_f32),
            (AG_DEVICE_AUTO, 0, 0)
        );
        assert!(o.adapter.is_null() && o.cpu_isa.is_null());
        let bad = ag_options_v0_2 {
            force_f32: 0xab,
            ..o
        };
        // SAFETY: a valid struct with NULL strings.
        let err = unsafe { engine_options(&bad) }.map(|_| ()).unwrap_err();
        assert_eq!(err.status, ag_status::AG_ERR_ARGUMENT);
        assert!(err.message.contains("`force_f32`: 171"), "{}", err.message);
        let bad = ag_options_v0_2 { device: 7, ..o };
        // SAFETY: as above.
        let err = unsafe { engine_options(&bad) }.map(|_| ()).unwrap_err();
        assert!(err.message.contains("`device`: 7"), "{}", err.message);
        let cpu = ag_options_v0_2 {
            device: AG_DEVICE_CPU,
            cpu_threads: 3,
            force_f32: 1,
            cpu_isa: c"portable".as_ptr(),
            ..o
        };
        // SAFETY: as above, `cpu_isa` a literal.
        let got = unsafe { engine_options(&cpu) }
            .map_err(|f| f.message)
            .unwrap();
        assert_eq!(
            got,
            EngineOptions {
                device: DeviceChoice::Cpu,
                cpu_threads: 3,
                force_f32: true,
                cpu_isa: Some(Isa::Portable),
                ..EngineOptions::default()
            }
        );
    }

    /// The tiny fixture checkpoint, NUL-terminated (AUTOGRASP_FIXTURES
    /// overrides the fixtures folder).
    fn tiny_checkpoint() -> CString {
        let dir = std::env::var_os("AUTOGRASP_FIXTURES")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| {
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures")
            });
        let path = dir.join("tiny/checkpoint.safetensors");
        CString::new(path.into_os_string().into_encoded_bytes()).unwrap()
    }

    /// New options: the CPU with one worker.
    fn cpu_options() -> *mut ag_options {
        let mut o: *mut ag_options = std::ptr::null_mut();
        // SAFETY: `o` is writable.
        assert_eq!(unsafe { ag_options_new(&mut o) }, ag_status::AG_OK);
        assert_eq!(ag_options_set_device(o, AG_DEVICE_CPU), ag_status::AG_OK);
        assert_eq!(ag_options_set_cpu_threads(o, 1), ag_status::AG_OK);
        o
    }

    /// Load `ckpt` with `o` at this header's ABI version.
    fn load(ckpt: &CStr, o: *mut ag_options, p: &mut *mut ag_policy) -> ag_status {
        // SAFETY: a valid path and out pointer; `o` is any value.
        unsafe { ag_policy_load(AG_ABI_VERSION, ckpt.as_ptr(), o, p) }
    }

    /// The engine options behind a live options handle.
    fn engine_of(o: *mut ag_options) -> EngineOptions {
        let slot = lookup(&OPTIONS, o.addr(), "options")
            .map_err(|f| f.message)
            .unwrap();
        slot.options.lock().unwrap().clone()
    }

    /// Close twice, use after close, a made-up handle: AG_ERR_HANDLE, and
    /// a later handle never reuses a closed one's value.
    #[test]
    fn dead_policy_handles_are_detected() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        let mut p: *mut ag_policy = std::ptr::null_mut();
        let status = load(&ckpt, o, &mut p);
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
        let mut c = ag_config::default();
        // SAFETY: `c` is writable.
        assert_eq!(unsafe { ag_policy_config(p, &mut c) }, ag_status::AG_OK);
        assert_eq!(ag_policy_close(p), ag_status::AG_OK);
        assert_eq!(ag_policy_close(p), ag_status::AG_ERR_HANDLE);
        assert!(
            last_error().contains("not a live handle"),
            "{}",
            last_error()
        );
        // SAFETY: `c` is writable; the handle is dead.
        assert_eq!(
            unsafe { ag_policy_config(p, &mut c) },
            ag_status::AG_ERR_HANDLE
        );
        let mut buf = [0 as c_char; 8];
        // SAFETY: `buf` has 8 writable bytes.
        assert_eq!(unsafe { ag_policy_device(p, buf.as_mut_ptr(), 8) }, 0);
        let mut actions = vec![0f32; 4];
        // SAFETY: the handle is dead; nothing is read.
        let status = unsafe {
            ag_policy_infer(
                p,
                [0u8].as_ptr(),
                1,
                [0f32].as_ptr(),
                1,
                [0f32].as_ptr(),
                1,
                actions.as_mut_ptr(),
                actions.len(),
            )
        };
        assert_eq!(status, ag_status::AG_ERR_HANDLE);
        // A value the library never returned.
        let made_up: *mut ag_policy = std::ptr::without_provenance_mut(0xdead_bee0);
        assert_eq!(ag_policy_close(made_up), ag_status::AG_ERR_HANDLE);
        // An ensemble's handle is not a policy's.
        let mut e: *mut ag_ensemble = std::ptr::null_mut();
        // SAFETY: `e` is writable.
        assert_eq!(
            unsafe { ag_ensemble_new(0.01, 2, 2, &mut e) },
            ag_status::AG_OK
        );
        assert_eq!(ag_policy_close(e.cast()), ag_status::AG_ERR_HANDLE);
        assert_eq!(ag_ensemble_free(e), ag_status::AG_OK);
        // A new handle gets a new value.
        let mut q: *mut ag_policy = std::ptr::null_mut();
        let o = cpu_options();
        assert_eq!(load(&ckpt, o, &mut q), ag_status::AG_OK);
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
        assert_ne!(p, q);
        assert_eq!(ag_policy_close(p), ag_status::AG_ERR_HANDLE);
        assert_eq!(ag_policy_close(q), ag_status::AG_OK);
        assert_eq!(ag_policy_close(std::ptr::null_mut()), ag_status::AG_OK);
    }

    /// One step on `key`'s policy with these buffers.
    fn step_on(
        key: usize,
        frame: &[u8],
        proprio: &[f32],
        latent: &[f32],
        actions: &mut [f32],
    ) -> ag_status {
        // SAFETY: every buffer holds its length; the handle is a key.
        unsafe {
            ag_policy_infer(
                std::ptr::without_provenance_mut(key),
                frame.as_ptr(),
                frame.len(),
                proprio.as_ptr(),
                proprio.len(),
                latent.as_ptr(),
                latent.len(),
                actions.as_mut_ptr(),
                actions.len(),
            )
        }
    }

    /// While one thread holds a policy (its step's lock), another call on
    /// it is AG_ERR_BUSY and changes nothing; close is refused too.
    #[test]
    fn a_policy_in_use_is_busy() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        let mut p: *mut ag_policy = std::ptr::null_mut();
        let status = load(&ckpt, o, &mut p);
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
        let key = p.addr();
        let slot = lookup(&POLICIES, key, "policy")
            .map_err(|f| f.message)
            .unwrap();
        let frame = vec![0u8; slot.frame_len];
        let proprio = vec![0f32; slot.proprio_len];
        let latent = vec![0f32; slot.latent_len];
        let mut actions = vec![-7f32; slot.actions_len];
        let held = slot.policy.lock().unwrap();
        let (status, message, written, close) = std::thread::scope(|s| {
            s.spawn(|| {
                let mut a = vec![-7f32; slot.actions_len];
                let st = step_on(key, &frame, &proprio, &latent, &mut a);
                let message = last_error();
                let close = ag_policy_close(std::ptr::without_provenance_mut(key));
                (st, message, a, close)
            })
            .join()
            .unwrap()
        });
        assert_eq!(status, ag_status::AG_ERR_BUSY);
        assert!(message.contains("in use by another thread"), "{message}");
        assert!(written.iter().all(|&v| v == -7.0), "nothing written");
        assert_eq!(close, ag_status::AG_ERR_BUSY, "close refused while in use");
        // Its sizes stay readable meanwhile.
        let mut c = ag_config::default();
        // SAFETY: `c` is writable.
        assert_eq!(unsafe { ag_policy_config(p, &mut c) }, ag_status::AG_OK);
        drop(held);
        drop(slot);
        let status = step_on(key, &frame, &proprio, &latent, &mut actions);
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
        assert_eq!(ag_policy_close(p), ag_status::AG_OK);
    }

    #[test]
    fn dead_and_busy_ensembles_are_detected() {
        let mut e: *mut ag_ensemble = std::ptr::null_mut();
        // SAFETY: `e` is writable.
        assert_eq!(
            unsafe { ag_ensemble_new(0.01, 2, 1, &mut e) },
            ag_status::AG_OK
        );
        let key = e.addr();
        let chunk = [1f32, 2.0];
        let slot = lookup(&ENSEMBLES, key, "ensemble")
            .map_err(|f| f.message)
            .unwrap();
        let held = slot.ensemble.lock().unwrap();
        let (push, free) = std::thread::scope(|s| {
            s.spawn(|| {
                let e: *mut ag_ensemble = std::ptr::without_provenance_mut(key);
                // SAFETY: `chunk` holds 2 floats.
                let push = unsafe { ag_ensemble_push(e, 0, chunk.as_ptr(), 2) };
                (push, ag_ensemble_free(e))
            })
            .join()
            .unwrap()
        });
        assert_eq!(
            (push, free),
            (ag_status::AG_ERR_BUSY, ag_status::AG_ERR_BUSY)
        );
        drop(held);
        drop(slot);
        // SAFETY: as above.
        assert_eq!(
            unsafe { ag_ensemble_push(e, 0, chunk.as_ptr(), 2) },
            ag_status::AG_OK
        );
        assert_eq!(ag_ensemble_free(e), ag_status::AG_OK);
        assert_eq!(ag_ensemble_free(e), ag_status::AG_ERR_HANDLE);
        let mut out = [0f32];
        // SAFETY: `out` holds 1 float; the handle is dead.
        assert_eq!(
            unsafe { ag_ensemble_command(e, 0, out.as_mut_ptr(), 1) },
            ag_status::AG_ERR_HANDLE
        );
        assert!(last_error().contains("`ensemble`"), "{}", last_error());
    }

    #[test]
    fn the_last_error_is_one_line() {
        set_last_error("bad\npath\x1b[2J\0tail");
        assert_eq!(last_error(), "bad\\npath\\x1b[2J\\x00tail");
    }

    /// Without the `gpu` feature, AG_DEVICE_GPU is AG_ERR_DEVICE with a
    /// message saying the library has no GPU support
    /// (`cargo test -p autograsp-capi --no-default-features`).
    #[cfg(not(feature = "gpu"))]
    #[test]
    fn gpu_without_the_feature_is_a_device_error() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        assert_eq!(ag_options_set_device(o, AG_DEVICE_GPU), ag_status::AG_OK);
        let mut p: *mut ag_policy = std::ptr::dangling_mut();
        assert_eq!(
            load(&ckpt, o, &mut p),
            ag_status::AG_ERR_DEVICE,
            "{}",
            last_error()
        );
        assert!(p.is_null());
        assert!(
            last_error().contains("without the `gpu` feature"),
            "{}",
            last_error()
        );
        assert_eq!(ag_options_free(o), ag_status::AG_OK);
    }
}
