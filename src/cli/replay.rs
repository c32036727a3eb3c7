//! `autograsp replay`: re-run the policy on a recording's observations and
//! compare every recomputed chunk with the recorded one.

use std::path::{Path, PathBuf};

use anyhow::Context;
use autograsp_engine::{Policy, PolicyInput, load_policy};
use autograsp_loaders::{ModelConfig, ModelWeights};
use clap::Args;

use super::common::DeviceArg;
use super::recording::{JOINTS, PROPRIO_WIDTH, Recording, load_frame, sha256_file};

/// Re-run the policy on a recording's frames and proprio history, step by
/// step, and compare every recomputed chunk with the recorded one (the
/// largest difference in degrees, and where). On the device and checkpoint
/// of the recording it is ~0; across devices it shows their agreement on
/// real trial data.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording directory (`run --record` / `demo --record`).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// The checkpoint the recording was made with.
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// Where to re-run the policy.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Print one JSON object `{"steps", "chunks", "max_abs_diff_deg", "worst_step"}`.
    #[arg(long)]
    json: bool,
}

/// The largest difference found.
#[derive(Debug, Clone, Copy, Default)]
struct Worst {
    diff: f32,
    step: u64,
    row: usize,
    joint: usize,
}

/// What the replay of every recorded chunk found.
#[derive(Debug, Default)]
struct Replayed {
    /// The largest difference (None: no chunk replayed).
    worst: Option<Worst>,
    /// Chunks replayed.
    chunks: usize,
    /// Chunks that could not be replayed (their inputs are missing).
    skipped: usize,
}

/// Run `replay`.
pub fn run(a: ReplayArgs) -> anyhow::Result<()> {
    let rec = Recording::open(&a.dir)?;
    if let Some(p) = &rec.meta_problem {
        anyhow::bail!("replay needs the recording's meta.json: {p}");
    }
    let checkpoint_matches = checkpoint_matches(&rec, &a.checkpoint)?;
    let weights = ModelWeights::load(&a.checkpoint)?;
    let cfg = weights.config.clone();
    let latent = recorded_latent(&rec, &cfg)?;
    let mut policy = load_policy(&weights, &super::common::engine_options(a.device)?)?;
    drop(weights);
    let r = replay_chunks(&rec, policy.as_mut(), &cfg, &latent)?;
    let Some(worst) = r.worst else {
        anyhow::bail!(
            "{}: no recorded chunk could be replayed ({} steps, {} chunks skipped)",
            a.dir.display(),
            rec.steps.len(),
            r.skipped
        );
    };
    anyhow::ensure!(
        worst.diff.is_finite(),
        "the policy produced a non-finite action at step {}",
        worst.step
    );
    let device = policy.device();
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "steps": rec.steps.len(),
                "chunks": r.chunks,
                "skipped_chunks": r.skipped,
                "max_abs_diff_deg": worst.diff,
                "worst_step": worst.step,
                "device": device,
                "recorded_device": rec.meta.device,
                "checkpoint_matches": checkpoint_matches,
            })
        );
    } else {
        print_report(&rec, &device, &r, &worst, checkpoint_matches);
    }
    Ok(())
}

/// Whether `checkpoint` is the one the recording names (None: it names
/// none); a mismatch or a missing digest is a warning.
fn checkpoint_matches(rec: &Recording, checkpoint: &Path) -> anyhow::Result<Option<bool>> {
    let digest = sha256_file(checkpoint)?;
    Ok(match rec.meta.checkpoint_sha256.as_deref() {
        Some(d) if d.eq_ignore_ascii_case(&digest) => Some(true),
        Some(d) => {
            tracing::warn!(
                "{} (sha256 {digest}) is not the checkpoint this recording was made with (sha256 {d}): expect large differences",
                checkpoint.display()
            );
            Some(false)
        }
        None => {
            tracing::warn!(
                "meta.json names no checkpoint digest: cannot tell whether {} is the recorded model",
                checkpoint.display()
            );
            None
        }
    })
}

/// Checks that the recording's sizes are the model's, and returns the
/// latent z it recorded.
fn recorded_latent(rec: &Recording, cfg: &ModelConfig) -> anyhow::Result<Vec<f32>> {
    let meta = &rec.meta;
    let meta_path = rec.dir.join("meta.json");
    for (key, recorded, model) in [
        ("history", meta.history, cfg.history),
        ("chunk", meta.chunk, cfg.chunk),
        ("image_width", meta.image_width, cfg.image_width),
        ("image_height", meta.image_height, cfg.image_height),
    ] {
        anyhow::ensure!(
            recorded == Some(model),
            "{}: `{key}` is {}, the checkpoint's model has {model}",
            meta_path.display(),
            recorded.map_or("missing".to_string(), |v| v.to_string())
        );
    }
    anyhow::ensure!(
        cfg.joints == JOINTS && cfg.proprio_width() == PROPRIO_WIDTH,
        "the checkpoint's model has {} joints and {} proprio columns, recordings {JOINTS} and {PROPRIO_WIDTH}",
        cfg.joints,
        cfg.proprio_width()
    );
    let latent = meta.latent.clone().with_context(|| {
        format!(
            "{}: no `latent` (recorded by an older autograsp; replay needs it)",
            meta_path.display()
        )
    })?;
    anyhow::ensure!(
        latent.len() == cfg.latent_dim && latent.iter().all(|v| v.is_finite()),
        "{}: `latent` has {} values, expected {} finite ones",
        meta_path.display(),
        latent.len(),
        cfg.latent_dim
    );
    Ok(latent)
}

/// Re-runs `policy` on the inputs of every recorded chunk and compares.
fn replay_chunks(
    rec: &Recording,
    policy: &mut dyn Policy,
    cfg: &ModelConfig,
    latent: &[f32],
) -> anyhow::Result<Replayed> {
    let mut r = Replayed::default();
    for line in &rec.steps {
        let Some(chunk) = &line.chunk else { continue };
        if chunk.values.len() != cfg.chunk {
            tracing::warn!(
                "step {}: recorded chunk has {} rows, expected {}; skipped",
                line.step,
                chunk.values.len(),
                cfg.chunk
            );
            r.skipped += 1;
            continue;
        }
        let Some((frame, proprio)) = chunk_inputs(rec, chunk.from_step, cfg) else {
            r.skipped += 1;
            continue;
        };
        let actions = policy.infer(&PolicyInput {
            frame: frame.as_raw(),
            proprio: &proprio,
            latent,
        })?;
        for (row, want) in chunk.values.iter().enumerate() {
            for (joint, (got, want)) in actions.row(row).iter().zip(want).enumerate() {
                let diff = if got.is_finite() {
                    (got - want).abs()
                } else {
                    f32::INFINITY
                };
                if r.worst.is_none_or(|w| diff > w.diff) {
                    r.worst = Some(Worst {
                        diff,
                        step: chunk.from_step,
                        row,
                        joint,
                    });
                }
            }
        }
        r.chunks += 1;
    }
    Ok(r)
}

/// The frame and the proprio window the chunk from step `from` was
/// computed on, rebuilt from the recording (None, with a warning, when
/// they cannot be).
fn chunk_inputs(
    rec: &Recording,
    from: u64,
    cfg: &ModelConfig,
) -> Option<(image::RgbImage, Vec<f32>)> {
    let (w, h) = (cfg.image_width, cfg.image_height);
    let window = match rec.policy_window(from, cfg.history) {
        Ok(w) => w,
        Err(e) => {
            tracing::warn!(
                "chunk from step {from}: cannot rebuild its proprio window ({e}); skipped"
            );
            return None;
        }
    };
    let Some(frame) = rec
        .step(from)
        .and_then(|s| load_frame(&rec.frame_path(s), w as u32, h as u32))
        .filter(|f| f.dimensions() == (w as u32, h as u32))
    else {
        tracing::warn!(
            "chunk from step {from}: its {w}×{h} frame is missing or unreadable; skipped"
        );
        return None;
    };
    Some((frame, window.iter().flatten().copied().collect()))
}

/// The text report.
fn print_report(
    rec: &Recording,
    device: &str,
    r: &Replayed,
    worst: &Worst,
    checkpoint_matches: Option<bool>,
) {
    println!(
        "replayed {} chunks of {} steps on {} (recorded on {}){}",
        r.chunks,
        rec.steps.len(),
        device,
        rec.meta.device.as_deref().unwrap_or("?"),
        if r.skipped > 0 {
            format!(", {} chunks skipped", r.skipped)
        } else {
            String::new()
        }
    );
    println!(
        "largest difference: {:.6} degrees, chunk from step {}, row {} ({} steps ahead), joint {}",
        worst.diff,
        worst.step,
        worst.row,
        worst.row,
        autograsp_hand::protocol::JOINT_NAMES[worst.joint]
    );
    if checkpoint_matches == Some(false) {
        println!("WARNING: a different checkpoint than the recorded one");
    }
}
