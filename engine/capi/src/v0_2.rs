//! The 0.2.0 entry points, kept with their exact 0.2.0 layout so that a
//! host built against the 0.2.0 header keeps working with this library
//! (CHANGELOG.md): `ag_options_default` fills the caller's 32-byte struct,
//! `ag_policy_open` reads it. `autograsp.h` no longer declares them
//! (cbindgen.toml excludes them): a host built against the new header
//! uses the opaque options and `ag_policy_load`. The struct never grows
//! again; `tests/capi.rs` checks this layout against the 0.2.0 header
//! (`tests/capi/autograsp-0.2.0.h`) with the C compiler.

use std::ffi::c_char;

use autograsp_engine::EngineOptions;

use super::{
    AG_DEVICE_AUTO, Failure, adapter_option, ag_device, ag_policy, ag_status, device_choice, guard,
    isa_option, open, open_into, threads_option,
};

/// `ag_options` of the 0.2.0 header: 32 bytes on LP64, caller-allocated.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct ag_options_v0_2 {
    /// AG_DEVICE_*.
    pub device: ag_device,
    /// Substring of the GPU adapter's name, or NULL.
    pub adapter: *const c_char,
    /// 0 = all cores; at most AG_MAX_CPU_THREADS.
    pub cpu_threads: u32,
    /// A C `bool`, read as its byte: a value other than 0 or 1 (garbage
    /// in a struct the host did not fill) is AG_ERR_ARGUMENT, where
    /// reading it as a Rust `bool` would be undefined behaviour.
    pub force_f32: u8,
    /// The CPU path's instruction set, or NULL.
    pub cpu_isa: *const c_char,
}

/// 0.2.0: fill `options` with the defaults (writes exactly the 0.2.0
/// struct's 32 bytes). NULL is a no-op.
///
/// # Safety
/// `options` is NULL or points to a writable 0.2.0 `ag_options`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_options_default(options: *mut ag_options_v0_2) {
    // SAFETY: the caller's contract; writing plain data cannot panic.
    if let Some(o) = unsafe { options.as_mut() } {
        *o = ag_options_v0_2 {
            device: AG_DEVICE_AUTO,
            adapter: std::ptr::null(),
            cpu_threads: 0,
            force_f32: 0,
            cpu_isa: std::ptr::null(),
        };
    }
}

/// The engine options a 0.2.0 struct describes (NULL: the defaults).
///
/// # Safety
/// `options` is NULL or points to a readable 0.2.0 `ag_options` whose
/// `adapter` and `cpu_isa` are NULL or NUL-terminated strings.
pub(crate) unsafe fn engine_options(
    options: *const ag_options_v0_2,
) -> Result<EngineOptions, Failure> {
    // SAFETY: the caller's contract.
    let Some(o) = (unsafe { options.as_ref() }) else {
        return Ok(EngineOptions::default());
    };
    let force_f32 = match o.force_f32 {
        0 => false,
        1 => true,
        other => {
            return Err(Failure::argument(format!(
                "option `force_f32`: {other} is not a C bool (0 or 1); was the struct filled by ag_options_default?"
            )));
        }
    };
    Ok(EngineOptions {
        device: device_choice(o.device)?,
        // SAFETY (both): the caller's contract: NULL or NUL-terminated.
        adapter: unsafe { adapter_option(o.adapter) }?,
        force_f32,
        cpu_threads: threads_option(o.cpu_threads)?,
        cpu_isa: unsafe { isa_option(o.cpu_isa) }?,
        ..EngineOptions::default()
    })
}

/// 0.2.0: load a checkpoint with a caller-allocated 0.2.0 `ag_options`
/// (NULL: the defaults). As `ag_policy_load` otherwise.
///
/// # Safety
/// `checkpoint_path` is NULL or a NUL-terminated path; `options` is NULL or
/// a valid 0.2.0 `ag_options`; `out` is NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ag_policy_open(
    checkpoint_path: *const c_char,
    options: *const ag_options_v0_2,
    out: *mut *mut ag_policy,
) -> ag_status {
    guard(
        || {
            // SAFETY: the caller's contract (for `out`, `options` and the
            // path).
            unsafe {
                open_into(out, || {
                    let options = engine_options(options)?;
                    open(checkpoint_path, &options)
                })
            }
        },
        || {},
    )
}
