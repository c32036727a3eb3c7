//! `autograsp replay`: re-run the policy on a recording's observations and
//! compare every recomputed chunk with the recorded one.

use std::path::PathBuf;

use anyhow::Context;
use autograsp_engine::{PolicyInput, load_policy};
use autograsp_loaders::ModelWeights;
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

/// Run `replay`.
pub fn run(a: ReplayArgs) -> anyhow::Result<()> {
    let rec = Recording::open(&a.dir)?;
    if let Some(p) = &rec.meta_problem {
        anyhow::bail!("replay needs the recording's meta.json: {p}");
    }
    let meta = &rec.meta;
    let digest = sha256_file(&a.checkpoint)?;
    let checkpoint_matches = match meta.checkpoint_sha256.as_deref() {
        Some(d) if d.eq_ignore_ascii_case(&digest) => Some(true),
        Some(d) => {
            tracing::warn!(
                "{} (sha256 {digest}) is not the checkpoint this recording was made with (sha256 {d}): expect large differences",
                a.checkpoint.display()
            );
            Some(false)
        }
        None => {
            tracing::warn!(
                "meta.json names no checkpoint digest: cannot tell whether {} is the recorded model",
                a.checkpoint.display()
            );
            None
        }
    };
    let weights = ModelWeights::load(&a.checkpoint)?;
    let cfg = weights.config.clone();
    let meta_path = a.dir.join("meta.json");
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
    let mut policy = load_policy(&weights, &super::common::engine_options(a.device))?;
    drop(weights);
    let (w, h) = (cfg.image_width, cfg.image_height);
    let mut worst: Option<Worst> = None;
    let mut chunks = 0usize;
    let mut skipped = 0usize;
    for line in &rec.steps {
        let Some(chunk) = &line.chunk else { continue };
        let from = chunk.from_step;
        if chunk.values.len() != cfg.chunk {
            tracing::warn!(
                "step {}: recorded chunk has {} rows, expected {}; skipped",
                line.step,
                chunk.values.len(),
                cfg.chunk
            );
            skipped += 1;
            continue;
        }
        let window = match rec.policy_window(from, cfg.history) {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!(
                    "chunk from step {from}: cannot rebuild its proprio window ({e}); skipped"
                );
                skipped += 1;
                continue;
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
            skipped += 1;
            continue;
        };
        let proprio: Vec<f32> = window.iter().flatten().copied().collect();
        let actions = policy.infer(&PolicyInput {
            frame: frame.as_raw(),
            proprio: &proprio,
            latent: &latent,
        })?;
        for (row, want) in chunk.values.iter().enumerate() {
            for (joint, (got, want)) in actions.row(row).iter().zip(want).enumerate() {
                let diff = if got.is_finite() {
                    (got - want).abs()
                } else {
                    f32::INFINITY
                };
                if worst.is_none_or(|w| diff > w.diff) {
                    worst = Some(Worst {
                        diff,
                        step: from,
                        row,
                        joint,
                    });
                }
            }
        }
        chunks += 1;
    }
    let Some(worst) = worst else {
        anyhow::bail!(
            "{}: no recorded chunk could be replayed ({} steps, {skipped} chunks skipped)",
            a.dir.display(),
            rec.steps.len()
        );
    };
    anyhow::ensure!(
        worst.diff.is_finite(),
        "the policy produced a non-finite action at step {}",
        worst.step
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "steps": rec.steps.len(),
                "chunks": chunks,
                "skipped_chunks": skipped,
                "max_abs_diff_deg": worst.diff,
                "worst_step": worst.step,
                "device": policy.device(),
                "recorded_device": meta.device,
                "checkpoint_matches": checkpoint_matches,
            })
        );
    } else {
        println!(
            "replayed {chunks} chunks of {} steps on {} (recorded on {}){}",
            rec.steps.len(),
            policy.device(),
            meta.device.as_deref().unwrap_or("?"),
            if skipped > 0 {
                format!(", {skipped} chunks skipped")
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
    Ok(())
}
