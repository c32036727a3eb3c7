//! The C ABI of autograsp: `autograsp.h` over the engine and the temporal
//! ensemble, built as `libautograsp.a` and `libautograsp.so`.
//!
//! Every entry point:
//! - checks its pointers and lengths (`AG_ERR_ARGUMENT`) before reading;
//! - catches panics (`AG_ERR_INTERNAL`), so none crosses into C;
//! - on failure, stores the message (the CLI's wording: the error chain
//!   joined by ": ") in a thread-local that [`ag_last_error`] returns, and on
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
//! The declarations below are the header's, one for one: `tests/capi.rs`
//! parses both and fails when they disagree.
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

/// A call's outcome (C `enum ag_status`).
#[repr(transparent)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ag_status(pub u32);

impl ag_status {
    /// Success.
    pub const AG_OK: ag_status = ag_status(0);
    /// A null pointer, a wrong length or a bad option.
    pub const AG_ERR_ARGUMENT: ag_status = ag_status(1);
    /// The checkpoint cannot be read or fails validation.
    pub const AG_ERR_CHECKPOINT: ag_status = ag_status(2);
    /// No usable device for the requested choice.
    pub const AG_ERR_DEVICE: ag_status = ag_status(3);
    /// Non-finite input values.
    pub const AG_ERR_INPUT: ag_status = ag_status(4);
    /// The step failed: device lost, non-finite output.
    pub const AG_ERR_INFERENCE: ag_status = ag_status(5);
    /// A bug (a caught panic); the handle must be closed.
    pub const AG_ERR_INTERNAL: ag_status = ag_status(6);
    /// The ensemble has no chunk yet.
    pub const AG_ERR_EMPTY: ag_status = ag_status(7);
    /// Not a live handle: closed or freed already, or never returned by
    /// the library.
    pub const AG_ERR_HANDLE: ag_status = ag_status(8);
    /// Another thread is using this handle right now; nothing was done.
    pub const AG_ERR_BUSY: ag_status = ag_status(9);
}

/// Where to run (C `enum ag_device`). A newtype, not a Rust enum, so that
/// any value a host writes is representable and an unknown one is refused.
#[repr(transparent)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ag_device(pub u32);

impl ag_device {
    /// The CPU reference path.
    pub const AG_DEVICE_CPU: ag_device = ag_device(0);
    /// A GPU adapter.
    pub const AG_DEVICE_GPU: ag_device = ag_device(1);
    /// A hardware GPU when usable, otherwise the CPU.
    pub const AG_DEVICE_AUTO: ag_device = ag_device(2);
}

/// Options of [`ag_policy_open`].
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct ag_options {
    /// Default `AG_DEVICE_AUTO`.
    pub device: ag_device,
    /// Substring of the GPU adapter's name, or NULL.
    pub adapter: *const c_char,
    /// 0 = all cores; at most `AG_MAX_CPU_THREADS` (1024), more is
    /// `AG_ERR_ARGUMENT`.
    pub cpu_threads: u32,
    /// Widen F16 weights on the GPU.
    pub force_f32: bool,
    /// The CPU path's instruction set (`"amx"`, `"avx512"`, `"avx2"`,
    /// `"portable"`), or NULL for the fastest this CPU has.
    pub cpu_isa: *const c_char,
}

/// The model's sizes, from [`ag_policy_config`].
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

/// An open policy (opaque to C). A handle is a registry key, never
/// dereferenced; this type only gives it a name.
pub struct ag_policy {
    _opaque: [u8; 0],
}

/// A temporal ensemble (opaque to C), a registry key like [`ag_policy`].
pub struct ag_ensemble {
    _opaque: [u8; 0],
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
/// [`ag_last_error`] instead of printing it: the library writes nothing to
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

/// The library's version, a static NUL-terminated string such as "0.2.0".
#[unsafe(no_mangle)]
pub extern "C" fn ag_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// This thread's last error message, "" if the last call succeeded or none
/// was made. Valid until the next autograsp call on this thread.
#[unsafe(no_mangle)]
pub extern "C" fn ag_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Fill `options` with the defaults: `AG_DEVICE_AUTO`, no adapter, all
/// cores, F16 weights kept, the fastest instruction set. NULL is a no-op.
///
/// # Safety
/// `options` is NULL or points to writable `ag_options`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_options_default(options: *mut ag_options) {
    // SAFETY: the caller's contract; writing plain data cannot panic.
    if let Some(o) = unsafe { options.as_mut() } {
        *o = ag_options {
            device: ag_device::AG_DEVICE_AUTO,
            adapter: std::ptr::null(),
            cpu_threads: 0,
            force_f32: false,
            cpu_isa: std::ptr::null(),
        };
    }
}

/// The engine options `options` describe (NULL: the defaults).
///
/// # Safety
/// `options` is NULL or points to a valid `ag_options` whose `adapter` and
/// `cpu_isa` are NULL or NUL-terminated strings.
unsafe fn engine_options(options: *const ag_options) -> Result<EngineOptions, Failure> {
    // SAFETY: the caller's contract.
    let Some(o) = (unsafe { options.as_ref() }) else {
        return Ok(EngineOptions::default());
    };
    let device = match o.device {
        ag_device::AG_DEVICE_CPU => DeviceChoice::Cpu,
        ag_device::AG_DEVICE_GPU => DeviceChoice::Gpu,
        ag_device::AG_DEVICE_AUTO => DeviceChoice::Auto,
        ag_device(other) => {
            return Err(Failure::argument(format!(
                "option `device`: {other} is not an ag_device (expected 0 = CPU, 1 = GPU, 2 = AUTO)"
            )));
        }
    };
    // SAFETY (both): the caller's contract: NULL or NUL-terminated.
    let adapter = unsafe { option_str(o.adapter, "adapter") }?
        .map(str::to_string)
        .filter(|s| !s.trim().is_empty());
    let cpu_isa = match unsafe { option_str(o.cpu_isa, "cpu_isa") }? {
        None => None,
        Some(name) => Some(Isa::from_name(name).ok_or_else(|| {
            Failure::argument(format!(
                "option `cpu_isa`: {name:?} is not an instruction set (expected \"amx\", \"avx512\", \"avx2\", \"portable\" or NULL)"
            ))
        })?),
    };
    let cpu_threads = usize::try_from(o.cpu_threads)
        .map_err(|_| Failure::argument("option `cpu_threads` does not fit this platform"))?;
    Ok(EngineOptions {
        device,
        adapter,
        force_f32: o.force_f32,
        cpu_threads,
        cpu_isa,
        ..EngineOptions::default()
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

fn open(path: *const c_char, options: *const ag_options) -> Result<PolicySlot, Failure> {
    if path.is_null() {
        return Err(Failure::argument("`checkpoint_path` is NULL"));
    }
    // SAFETY: the caller's contract: a NUL-terminated path.
    let path = unsafe { CStr::from_ptr(path) };
    let path = std::path::Path::new(
        <std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(path.to_bytes()),
    );
    // SAFETY: the caller's contract for `options`.
    let options = unsafe { engine_options(options) }?;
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
    let policy = autograsp_engine::load_policy(&weights, &options)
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

/// Load the checkpoint at `checkpoint_path` (safetensors, MODEL.md) and
/// build its decoder as `options` say (NULL: the defaults). On success
/// `*out` holds a handle to close with [`ag_policy_close`]; on failure
/// `*out` is NULL.
///
/// # Safety
/// `checkpoint_path` is NULL or a NUL-terminated path; `options` is NULL or
/// a valid `ag_options`; `out` is NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_open(
    checkpoint_path: *const c_char,
    options: *const ag_options,
    out: *mut *mut ag_policy,
) -> ag_status {
    guard(
        || {
            // SAFETY: the caller's contract.
            let out = unsafe { non_null_mut(out, "out") }?;
            *out = std::ptr::null_mut();
            let key = register(&POLICIES, open(checkpoint_path, options)?);
            *out = std::ptr::without_provenance_mut(key);
            Ok(())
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
/// value (as for [`ag_ensemble_push`]).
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
        // SAFETY: a valid path, options and out pointer.
        let status = unsafe { ag_policy_open(ckpt.as_ptr(), &o, &mut p) };
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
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

    #[test]
    fn bad_device_value_is_an_argument_error() {
        let mut o = ag_options {
            device: ag_device(9),
            adapter: std::ptr::null(),
            cpu_threads: 0,
            force_f32: false,
            cpu_isa: std::ptr::null(),
        };
        // SAFETY: a valid options struct.
        let err = unsafe { engine_options(&o) }.map(|_| ()).unwrap_err();
        assert_eq!(err.status, ag_status::AG_ERR_ARGUMENT);
        assert!(err.message.contains("`device`: 9"), "{}", err.message);
        o.device = ag_device::AG_DEVICE_CPU;
        // SAFETY: as above.
        let opts = unsafe { engine_options(&o) }
            .map_err(|f| f.message)
            .unwrap();
        assert_eq!(opts.device, DeviceChoice::Cpu);
    }

    #[test]
    fn cpu_isa_names_an_instruction_set_or_is_an_argument_error() {
        let mut o = ag_options {
            device: ag_device::AG_DEVICE_CPU,
            adapter: std::ptr::null(),
            cpu_threads: 0,
            force_f32: false,
            cpu_isa: std::ptr::null(),
        };
        // SAFETY (every call below): a valid options struct whose strings
        // are NULL or NUL-terminated literals.
        let opts = unsafe { engine_options(&o) }.map_err(|f| f.message);
        assert_eq!(opts.unwrap().cpu_isa, None);
        for (name, isa) in [
            (c"amx", Isa::Amx),
            (c"avx512", Isa::Avx512),
            (c"avx2", Isa::Avx2Fma),
            (c"portable", Isa::Portable),
        ] {
            o.cpu_isa = name.as_ptr();
            let opts = unsafe { engine_options(&o) }.map_err(|f| f.message);
            assert_eq!(opts.unwrap().cpu_isa, Some(isa), "{name:?}");
        }
        for bad in [c"sse9", c"", c"\xff"] {
            o.cpu_isa = bad.as_ptr();
            let err = unsafe { engine_options(&o) }.map(|_| ()).unwrap_err();
            assert_eq!(err.status, ag_status::AG_ERR_ARGUMENT, "{bad:?}");
            assert!(err.message.contains("`cpu_isa`"), "{}", err.message);
        }
        o.cpu_isa = c"sse9".as_ptr();
        let err = unsafe { engine_options(&o) }.map(|_| ()).unwrap_err();
        assert!(
            err.message.contains("\"sse9\"") && err.message.contains("\"portable\""),
            "{}",
            err.message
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

    fn cpu_options() -> ag_options {
        ag_options {
            device: ag_device::AG_DEVICE_CPU,
            adapter: std::ptr::null(),
            cpu_threads: 1,
            force_f32: false,
            cpu_isa: std::ptr::null(),
        }
    }

    /// Close twice, use after close, a made-up handle: AG_ERR_HANDLE, and
    /// a later handle never reuses a closed one's value.
    #[test]
    fn dead_policy_handles_are_detected() {
        let ckpt = tiny_checkpoint();
        let o = cpu_options();
        let mut p: *mut ag_policy = std::ptr::null_mut();
        // SAFETY: a valid path, options and out pointer.
        let status = unsafe { ag_policy_open(ckpt.as_ptr(), &o, &mut p) };
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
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
        // SAFETY: as above.
        assert_eq!(
            unsafe { ag_policy_open(ckpt.as_ptr(), &o, &mut q) },
            ag_status::AG_OK
        );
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
        // SAFETY: a valid path, options and out pointer.
        let status = unsafe { ag_policy_open(ckpt.as_ptr(), &o, &mut p) };
        assert_eq!(status, ag_status::AG_OK, "{}", last_error());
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
        let ckpt = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/fixtures/tiny/checkpoint.safetensors\0"
        );
        let o = ag_options {
            device: ag_device::AG_DEVICE_GPU,
            adapter: std::ptr::null(),
            cpu_threads: 0,
            force_f32: false,
            cpu_isa: std::ptr::null(),
        };
        let mut p: *mut ag_policy = std::ptr::dangling_mut();
        // SAFETY: valid path, options and out pointer.
        let status = unsafe { ag_policy_open(ckpt.as_ptr().cast(), &o, &mut p) };
        assert_eq!(status, ag_status::AG_ERR_DEVICE, "{}", last_error());
        assert!(p.is_null());
        assert!(
            last_error().contains("without the `gpu` feature"),
            "{}",
            last_error()
        );
    }
}
