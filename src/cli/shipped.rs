//! The trained policy that ships with autograsp (`train/policies/`), found
//! at run time beside the installation or in the source tree: `demo` and
//! `eval` use it unless told otherwise.

use std::path::{Path, PathBuf};

use anyhow::bail;

/// The shipped policy's file name.
pub const SHIPPED_POLICY: &str = "sim-grasp.safetensors";
/// Overrides where the shipped policy is looked for.
pub const POLICY_ENV: &str = "AUTOGRASP_POLICY";

/// What `demo` and `eval` say when they run the shipped policy.
pub const SHIPPED_NOTE: &str = "it was trained on scripted demonstrations in the simulated scene only: \
     it knows that scene, not the real world; a real hand needs real demonstrations";

/// The places the shipped policy is looked for, in order: `$AUTOGRASP_POLICY`;
/// beside the executable and above it (`<dir>/train/policies/` of a
/// checkout holding `target/…/autograsp`, `<prefix>/share/autograsp/` of
/// an installation in `<prefix>/bin`); the source tree it was built from.
pub fn candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os(POLICY_ENV).filter(|p| !p.is_empty()) {
        out.push(PathBuf::from(p));
        return out;
    }
    if let Ok(exe) = std::env::current_exe() {
        for dir in exe.ancestors().skip(1) {
            out.push(dir.join("train/policies").join(SHIPPED_POLICY));
            out.push(dir.join("share/autograsp").join(SHIPPED_POLICY));
        }
    }
    out.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("train/policies")
            .join(SHIPPED_POLICY),
    );
    out
}

/// The shipped policy's path, or an error that says where it was looked
/// for and what to do instead.
pub fn shipped_policy() -> anyhow::Result<PathBuf> {
    let places = candidates();
    if let Some(p) = places.iter().find(|p| p.is_file()) {
        return Ok(p.clone());
    }
    if std::env::var_os(POLICY_ENV).is_some_and(|p| !p.is_empty()) {
        bail!(
            "{POLICY_ENV}={}: no such file (the shipped policy {SHIPPED_POLICY}); \
             unset it, pass --checkpoint FILE, or --random for random weights",
            places[0].display()
        );
    }
    let mut seen = Vec::new();
    for p in &places {
        if let Some(d) = p.parent()
            && !seen.contains(&d)
        {
            seen.push(d);
        }
    }
    bail!(
        "the shipped policy {SHIPPED_POLICY} was not found (looked in {}); \
         pass --checkpoint FILE, set {POLICY_ENV}, or --random for random weights",
        seen.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    )
}
