//! Helpers shared by the integration tests: fixture paths, fixture cases and
//! the tolerance object every numeric comparison goes through.
#![allow(dead_code)]

use std::path::PathBuf;

use autograsp_loaders::Checkpoint;
use autograsp_loaders::checkpoint::decode_f32;

/// `../shared/fixtures` beside the repository (or `$AUTOGRASP_FIXTURES`).
pub fn fixtures_dir() -> PathBuf {
    std::env::var_os("AUTOGRASP_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures"))
}

/// One fixture: its checkpoint path and the case file's tensors.
pub struct FixtureCase {
    /// `<name>/checkpoint.safetensors`.
    pub checkpoint: PathBuf,
    /// `image` input, `H×W×3` bytes.
    pub image: Vec<u8>,
    /// `proprio` input.
    pub proprio: Vec<f32>,
    /// `latent` input.
    pub latent: Vec<f32>,
    case: Checkpoint,
}

impl FixtureCase {
    /// Load fixture `name` (`tiny` or `paper256`).
    pub fn load(name: &str) -> Self {
        let dir = fixtures_dir().join(name);
        assert!(
            dir.is_dir(),
            "fixture directory {} is missing",
            dir.display()
        );
        let case = Checkpoint::open(dir.join("case.safetensors")).expect("case.safetensors opens");
        let image = case.raw("image").expect("case has `image`").bytes.to_vec();
        let f = |k: &str| {
            case.read_f32(k)
                .expect("readable")
                .unwrap_or_else(|| panic!("case has `{k}`"))
                .0
        };
        Self {
            checkpoint: dir.join("checkpoint.safetensors"),
            proprio: f("proprio"),
            latent: f("latent"),
            image,
            case,
        }
    }

    /// The expected stage `name` and its shape.
    pub fn expected(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let raw = self
            .case
            .raw(name)
            .unwrap_or_else(|| panic!("case has no `{name}`"));
        let dtype = match raw.dtype {
            safetensors::Dtype::F32 => autograsp_loaders::DType::F32,
            other => panic!("stage `{name}` is {other:?}"),
        };
        (raw.shape.to_vec(), decode_f32(dtype, raw.bytes))
    }

    /// The case's `scan_order` metadata as `(row, col)` pairs.
    pub fn scan_order(&self) -> Vec<(usize, usize)> {
        let text = self
            .case
            .metadata()
            .and_then(|m| m.get("scan_order"))
            .expect("scan_order metadata");
        let pairs: Vec<[usize; 2]> = serde_json::from_str(text).expect("scan_order is JSON");
        pairs.into_iter().map(|[r, c]| (r, c)).collect()
    }
}

/// A comparison rule: the largest absolute error relative to the reference
/// tensor's largest magnitude must not exceed `rel_to_max`.
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    /// Bound on `max|actual - expected| / max|expected|`.
    pub rel_to_max: f32,
}

impl Tolerance {
    /// The fixtures' F32 target.
    pub const FIXTURE: Tolerance = Tolerance { rel_to_max: 1e-4 };

    /// The achieved error `max|a - e| / max|e|` (the plain max error when
    /// `e` is all zeros), by the workspace's one comparison
    /// ([`autograsp_loaders::compare`]). Panics on a length mismatch or a
    /// non-finite value.
    pub fn error(actual: &[f32], expected: &[f32]) -> f32 {
        assert_eq!(actual.len(), expected.len(), "length mismatch");
        if let Some(i) = actual.iter().position(|a| !a.is_finite()) {
            panic!("non-finite value {} at index {i}", actual[i]);
        }
        autograsp_loaders::compare(actual, expected).relative
    }

    /// Assert `actual ≈ expected`, printing the achieved error under `label`.
    pub fn check(&self, label: &str, actual: &[f32], expected: &[f32]) -> f32 {
        let err = Self::error(actual, expected);
        println!(
            "{label}: max error / max |expected| = {err:.3e} (limit {:.1e})",
            self.rel_to_max
        );
        assert!(
            err <= self.rel_to_max,
            "{label}: error {err:.3e} exceeds {:.1e}",
            self.rel_to_max
        );
        err
    }
}

/// The `autograsp` binary of this build, logging at `warn`.
pub fn cli() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_autograsp"));
    c.env("AUTOGRASP_LOG", "warn");
    c
}

/// A tiny random-weight checkpoint in `dir` (`autograsp init --config tiny`).
pub fn tiny_checkpoint(dir: &std::path::Path) -> PathBuf {
    let ckpt = dir.join("tiny.safetensors");
    let out = cli()
        .args(["init", "--config", "tiny", "--out"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    ckpt
}

/// Sends `sig` to `child` (not yet reaped).
pub fn signal(child: &std::process::Child, sig: libc::c_int) {
    // SAFETY: kill(2) on a child of this test that has not been reaped.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, sig) };
    assert_eq!(rc, 0, "kill");
}
