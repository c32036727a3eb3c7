//! `autograsp verify`: does this GPU adapter compute this checkpoint like
//! the CPU reference? Every traced stage of one forward pass, compared.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use autograsp_engine::{PolicyInput, Trace, load_policy};
use autograsp_hand::control::DEFAULT_HZ;
use autograsp_hand::scene::SyntheticScene;
use autograsp_loaders::{ModelConfig, csv, frame};
use clap::{Args, ValueEnum};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use super::common::{ConfigArg, DeviceArg, model_weights};

/// MODEL.md's agreement between the executors: 1e-4 relative to each
/// stage's largest magnitude.
pub const DEFAULT_TOLERANCE: f32 = 1e-4;

/// The candidate executor `verify` checks against the CPU reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VerifyDevice {
    /// The best GPU adapter (AUTOGRASP_ADAPTER=<substring> picks one by name).
    Gpu,
}

/// Run the CPU reference and the GPU path on the same inputs and compare
/// every intermediate stage (features, tokens, encoded, action_tokens,
/// actions_norm, actions). Exit 0: every stage within the tolerance; 1: a
/// stage is not (the worst element is printed); 2: usage or input error, or
/// no usable GPU.
#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// The checkpoint to verify (default: a random-weight paper-size model).
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// A wrist-camera frame (PNG or JPEG) instead of the synthetic scene.
    #[arg(long, value_name = "FILE", requires = "proprio")]
    image: Option<PathBuf>,
    /// Proprioception history (p rows × 36 columns) instead of the synthetic one.
    #[arg(long, value_name = "CSV", requires = "image")]
    proprio: Option<PathBuf>,
    /// The latent z: one CSV row of Z values (default: zeros with --image,
    /// a fixed N(0, I) draw with the synthetic inputs).
    #[arg(long, value_name = "CSV")]
    latent: Option<PathBuf>,
    /// The executor to check.
    #[arg(long, value_enum, default_value = "gpu")]
    device: VerifyDevice,
    /// Largest allowed `max |gpu − cpu| / max |cpu|` per stage.
    #[arg(long, value_name = "T", default_value_t = DEFAULT_TOLERANCE)]
    tolerance: f32,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

/// Where one stage differs most.
#[derive(Debug, Clone, PartialEq)]
pub struct Worst {
    /// Index of the element in the stage's shape.
    pub index: Vec<usize>,
    /// The reference's value there.
    pub reference: f32,
    /// The candidate's value there.
    pub candidate: f32,
}

/// The comparison of one stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StageResult {
    /// Stage name (see [`Trace::NAMES`]).
    pub name: String,
    /// The reference's shape.
    pub shape: Vec<usize>,
    /// `max |candidate − reference|` (infinite when the candidate has a
    /// non-finite value or a different shape).
    pub max_abs: f32,
    /// `max_abs / max |reference|` (`max_abs` when the reference is all zeros).
    pub rel: f32,
    /// The tolerance `rel` is held to.
    pub tolerance: f32,
    /// `rel <= tolerance`.
    pub pass: bool,
    /// The worst element, when the stage has any.
    pub worst: Option<Worst>,
    /// Why the stage could not be compared element by element.
    pub problem: Option<String>,
}

/// The comparison of two traces.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// The reference executor.
    pub reference: String,
    /// The candidate executor.
    pub candidate: String,
    /// One result per stage, in pipeline order.
    pub stages: Vec<StageResult>,
}

impl Comparison {
    /// Whether every stage passes.
    pub fn pass(&self) -> bool {
        !self.stages.is_empty() && self.stages.iter().all(|s| s.pass)
    }

    /// The process exit code: 0 pass, 1 fail.
    pub fn exit_code(&self) -> u8 {
        if self.pass() { 0 } else { 1 }
    }

    /// The human-readable table, then the worst element of every failing
    /// stage.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "reference: {}", self.reference);
        let _ = writeln!(out, "candidate: {}", self.candidate);
        let _ = writeln!(
            out,
            "{:<14} {:<16} {:>12} {:>12} {:>10}  pass",
            "stage", "shape", "max abs err", "rel err", "tolerance"
        );
        for s in &self.stages {
            let _ = writeln!(
                out,
                "{:<14} {:<16} {:>12.3e} {:>12.3e} {:>10.1e}  {}",
                s.name,
                format_shape(&s.shape),
                s.max_abs,
                s.rel,
                s.tolerance,
                if s.pass { "yes" } else { "NO" }
            );
        }
        for s in self.stages.iter().filter(|s| !s.pass) {
            if let Some(p) = &s.problem {
                let _ = writeln!(out, "FAIL {}: {p}", s.name);
            }
            if let Some(w) = &s.worst {
                let _ = writeln!(
                    out,
                    "FAIL {}: worst element {} reference {:e} candidate {:e} (|diff| {:.3e}, rel {:.3e} > {:.1e})",
                    s.name,
                    format_shape(&w.index),
                    w.reference,
                    w.candidate,
                    (w.candidate - w.reference).abs(),
                    s.rel,
                    s.tolerance
                );
            }
        }
        let _ = writeln!(
            out,
            "{}",
            if self.pass() {
                "PASS: every stage within the tolerance"
            } else {
                "FAIL: the candidate does not compute this model like the CPU reference"
            }
        );
        out
    }

    /// The `--json` object.
    pub fn json(&self) -> serde_json::Value {
        let stages: Vec<serde_json::Value> = self
            .stages
            .iter()
            .map(|s| {
                serde_json::json!({
                    "name": s.name,
                    "shape": s.shape,
                    "max_abs": finite_or_null(s.max_abs),
                    "rel": finite_or_null(s.rel),
                    "tolerance": s.tolerance,
                    "pass": s.pass,
                    "worst": s.worst.as_ref().map(|w| serde_json::json!({
                        "index": w.index,
                        "reference": finite_or_null(w.reference),
                        "candidate": finite_or_null(w.candidate),
                    })),
                })
            })
            .collect();
        serde_json::json!({
            "pass": self.pass(),
            "devices": {"reference": self.reference, "candidate": self.candidate},
            "stages": stages,
        })
    }
}

fn finite_or_null(v: f32) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::Value::Null
    }
}

fn format_shape(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(", "))
}

/// Row-major flat index → index in `shape`.
fn unravel(mut flat: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for (i, d) in shape.iter().enumerate().rev() {
        if *d > 0 {
            idx[i] = flat % d;
            flat /= d;
        }
    }
    idx
}

/// Compare one stage's values.
fn compare_stage(
    name: &str,
    shape: &[usize],
    reference: &[f32],
    candidate: Option<(&[usize], &[f32])>,
    tolerance: f32,
) -> StageResult {
    let mut r = StageResult {
        name: name.to_string(),
        shape: shape.to_vec(),
        max_abs: f32::INFINITY,
        rel: f32::INFINITY,
        tolerance,
        pass: false,
        worst: None,
        problem: None,
    };
    let Some((cshape, cand)) = candidate else {
        r.problem = Some("the candidate did not trace this stage".into());
        return r;
    };
    if cshape != shape || cand.len() != reference.len() {
        r.problem = Some(format!(
            "shape {} ({} values) differs from the reference's {} ({} values)",
            format_shape(cshape),
            cand.len(),
            format_shape(shape),
            reference.len()
        ));
        return r;
    }
    let c = autograsp_loaders::compare(cand, reference);
    r.max_abs = c.max_abs;
    r.rel = c.relative;
    r.pass = c.within(tolerance);
    r.worst = c.worst.map(|i| Worst {
        index: unravel(i, shape),
        reference: reference[i],
        candidate: cand[i],
    });
    r
}

/// Compare every stage of `reference` (the stages [`Trace::NAMES`] lists)
/// with the same stage of `candidate`.
pub fn compare_traces(
    reference_device: &str,
    reference: &Trace,
    candidate_device: &str,
    candidate: &Trace,
    tolerance: f32,
) -> Comparison {
    let stages = Trace::NAMES
        .iter()
        .map(|name| match reference.get(name) {
            Some(r) => compare_stage(
                name,
                &r.shape,
                &r.data,
                candidate
                    .get(name)
                    .map(|c| (c.shape.as_slice(), c.data.as_slice())),
                tolerance,
            ),
            None => StageResult {
                name: (*name).to_string(),
                shape: Vec::new(),
                max_abs: f32::INFINITY,
                rel: f32::INFINITY,
                tolerance,
                pass: false,
                worst: None,
                problem: Some("the reference did not trace this stage".into()),
            },
        })
        .collect();
    Comparison {
        reference: reference_device.to_string(),
        candidate: candidate_device.to_string(),
        stages,
    }
}

/// The deterministic synthetic inputs: the synthetic scene mid-approach, a
/// closing hand with growing contact forces, and a fixed latent draw.
fn synthetic_inputs(cfg: &ModelConfig) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let frame = SyntheticScene::new(cfg.image_width, cfg.image_height, DEFAULT_HZ)
        .render(1.5)
        .data;
    let p = cfg.history;
    let width = cfg.proprio_width();
    let mut proprio = Vec::with_capacity(p * width);
    for r in 0..p {
        let t = r as f32 / p.max(1) as f32;
        for c in 0..width {
            let v = if c < cfg.joints {
                let closing = 10.0 + 50.0 * t + 3.0 * (c as f32 + 1.0).sin();
                if c == cfg.joints - 1 {
                    -closing
                } else {
                    closing
                }
            } else {
                let site = (c - cfg.joints) as f32;
                (t * t * 400.0 * (0.5 + 0.5 * (site * 0.7).cos())).round()
            };
            proprio.push(v);
        }
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x5eed);
    let latent = (0..cfg.latent_dim)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    (frame, proprio, latent)
}

/// Run `verify`.
pub fn run(a: VerifyArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.tolerance.is_finite() && a.tolerance >= 0.0,
        "--tolerance must be a finite number ≥ 0, got {}",
        a.tolerance
    );
    let weights = model_weights(a.checkpoint.as_ref(), ConfigArg::Paper, 0)?;
    let cfg = weights.config.clone();
    let (frame, proprio, latent) = match (&a.image, &a.proprio) {
        (Some(image), Some(proprio)) => {
            let frame = frame::load_frame(image, cfg.image_width, cfg.image_height)?.data;
            let proprio = csv::read_proprio(proprio, cfg.history, cfg.proprio_width())?;
            let latent = match &a.latent {
                Some(path) => csv::read_latent(path, cfg.latent_dim)?,
                None => vec![0.0; cfg.latent_dim],
            };
            (frame, proprio, latent)
        }
        _ => {
            let (frame, proprio, mut latent) = synthetic_inputs(&cfg);
            if let Some(path) = &a.latent {
                latent = csv::read_latent(path, cfg.latent_dim)?;
            }
            (frame, proprio, latent)
        }
    };
    let input = PolicyInput {
        frame: &frame,
        proprio: &proprio,
        latent: &latent,
    };
    input.validate(&cfg)?;
    let device = match a.device {
        VerifyDevice::Gpu => DeviceArg::Gpu,
    };
    let mut candidate = load_policy(&weights, &super::common::engine_options(device)?)
        .context("verify needs a usable GPU adapter")?;
    // Through load_policy like the candidate, so a non-finite stage on
    // either side is the same error (exit 2), not a comparison.
    let mut reference = load_policy(&weights, &super::common::engine_options(DeviceArg::Cpu)?)?;
    drop(weights);
    tracing::info!(
        "reference {} | candidate {}",
        reference.device(),
        candidate.device()
    );
    let want = reference.infer_traced(&input)?;
    let got = candidate.infer_traced(&input)?;
    let cmp = compare_traces(
        &reference.device(),
        &want,
        &candidate.device(),
        &got,
        a.tolerance,
    );
    if a.json {
        println!("{}", cmp.json());
    } else {
        print!("{}", cmp.table());
    }
    let code = cmp.exit_code();
    if code != 0 {
        // Not an error of the program: the verdict. Exit 1, not main's 2.
        let _ = std::io::stdout().flush();
        std::process::exit(i32::from(code));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(scale: f32) -> Trace {
        let mut t = Trace::default();
        for (i, name) in Trace::NAMES.iter().enumerate() {
            let data: Vec<f32> = (0..12).map(|j| scale * (i * 12 + j) as f32).collect();
            t.push(name, vec![3, 4], data);
        }
        t
    }

    #[test]
    fn identical_traces_pass_with_zero_error() {
        let a = trace(1.0);
        let c = compare_traces("cpu", &a, "gpu", &a.clone(), 1e-4);
        assert!(c.pass());
        assert_eq!(c.exit_code(), 0);
        assert_eq!(c.stages.len(), 6);
        assert!(c.stages.iter().all(|s| s.max_abs == 0.0 && s.rel == 0.0));
        assert!(c.table().contains("PASS"));
    }

    #[test]
    fn an_injected_mismatch_fails_with_the_worst_element() {
        let want = trace(1.0);
        let mut got = want.clone();
        // encoded[2, 1] off by 0.5 (max |encoded| is 35), a smaller
        // difference elsewhere in the same stage.
        let enc = got.stages.iter_mut().find(|s| s.name == "encoded").unwrap();
        enc.data[2 * 4 + 1] += 0.5;
        enc.data[0] += 0.01;
        let c = compare_traces("cpu", &want, "fake gpu", &got, 1e-4);
        assert!(!c.pass());
        assert_eq!(c.exit_code(), 1);
        let enc = c.stages.iter().find(|s| s.name == "encoded").unwrap();
        assert!(!enc.pass);
        assert!((enc.max_abs - 0.5).abs() < 1e-5, "{}", enc.max_abs);
        assert!((enc.rel - 0.5 / 35.0).abs() < 1e-5, "{}", enc.rel);
        let w = enc.worst.as_ref().unwrap();
        assert_eq!(w.index, vec![2, 1]);
        assert_eq!(w.reference, 33.0);
        assert_eq!(w.candidate, 33.5);
        // Every other stage still passes.
        assert_eq!(c.stages.iter().filter(|s| !s.pass).count(), 1);
        let table = c.table();
        assert!(table.contains("encoded"), "{table}");
        assert!(table.contains("NO"), "{table}");
        assert!(
            table.contains("FAIL encoded: worst element [2, 1] reference 3.3e1 candidate 3.35e1"),
            "{table}"
        );
        assert!(table.contains("FAIL: the candidate"), "{table}");
        let j = c.json();
        assert_eq!(j["pass"], false);
        assert_eq!(j["devices"]["candidate"], "fake gpu");
        assert_eq!(j["stages"][2]["name"], "encoded");
        assert_eq!(j["stages"][2]["pass"], false);
        assert_eq!(j["stages"][1]["pass"], true);
    }

    #[test]
    fn non_finite_missing_and_reshaped_stages_fail() {
        let want = trace(1.0);
        let mut got = want.clone();
        got.stages[0].data[5] = f32::NAN;
        got.stages[1].shape = vec![4, 3];
        got.stages.retain(|s| s.name != "actions");
        let c = compare_traces("cpu", &want, "gpu", &got, 1.0);
        let by = |n: &str| c.stages.iter().find(|s| s.name == n).unwrap().clone();
        let f = by("features");
        assert!(!f.pass && f.rel.is_infinite());
        assert_eq!(f.worst.unwrap().index, vec![1, 1]);
        assert!(!by("tokens").pass);
        assert!(by("tokens").problem.unwrap().contains("[4, 3]"));
        assert!(!by("actions").pass);
        assert!(by("encoded").pass);
        assert!(c.json()["stages"][0]["rel"].is_null());
    }
}
