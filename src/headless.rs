//! Headless hosts: keep the Vulkan stack from printing `error:` lines when
//! nothing failed.
//!
//! On a host without a desktop session `XDG_RUNTIME_DIR` is unset, and
//! Mesa's Vulkan driver prints `error: XDG_RUNTIME_DIR is invalid or not
//! set in the environment.` each time an instance is created, although
//! compute needs no window system. Before any thread exists, `main` points
//! the variable at a private directory of ours when it is unset or not a
//! usable directory.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// A usable runtime directory: a real directory (not a symlink), owned by
/// us, that no one else may read or write.
fn usable(dir: &Path) -> bool {
    std::fs::symlink_metadata(dir).is_ok_and(|m| {
        // SAFETY: geteuid has no preconditions.
        let uid = unsafe { libc::geteuid() };
        m.is_dir() && m.uid() == uid && m.permissions().mode() & 0o077 == 0
    })
}

/// Sets `XDG_RUNTIME_DIR` to `$TMPDIR/autograsp-runtime-<uid>` (created with
/// mode 0700, never through a symlink) when it is unset or unusable; leaves
/// it alone otherwise, or when no such directory can be had. Must run before
/// any other thread starts (it changes the environment).
pub fn set_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| usable(Path::new(&d))) {
        return;
    }
    // SAFETY: geteuid has no preconditions.
    let uid = unsafe { libc::geteuid() };
    let dir: PathBuf = std::env::temp_dir().join(format!("autograsp-runtime-{uid}"));
    // mkdir does not follow a symlink at `dir`; an existing entry is only
    // used if it passes `usable`.
    let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    if usable(&dir) {
        // SAFETY: called first thing in `main`, before any thread exists.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}
