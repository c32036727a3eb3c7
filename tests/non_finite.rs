//! Non-finite outputs are errors (issue 7, class 4): finite weights or
//! inputs near `f32::MAX` that overflow inside the model give
//! `EngineError::NonFiniteOutput` naming the first stage that overflows, on
//! the CPU and the GPU, and `autograsp infer` exits 2 with one line.

mod common;
mod gpu_support;

use autograsp_engine::{DeviceChoice, EngineError, EngineOptions, PolicyInput, load_policy};
use autograsp_loaders::{DType, ModelConfig, ModelWeights};
use common::FixtureCase;

/// A random tiny model whose head overflows: the head LayerNorm outputs
/// 3e38 everywhere (γ = 0, β = 3e38) and row 0 of the action head sums d of
/// them, which is +∞ in f32. Every stage before `actions_norm` is finite.
fn overflowing_head() -> ModelWeights {
    let cfg = ModelConfig::tiny();
    let mut w = autograsp_loaders::init::random_weights(&cfg, 7, DType::F32).unwrap();
    w.head_norm.weight.data.fill(0.0);
    w.head_norm.bias.data.fill(3e38);
    let d = cfg.d_model;
    w.action_head.weight.data[..d].fill(1.0);
    w
}

/// Finite inputs of the tiny shape; `proprio_value` fills the history.
fn inputs(cfg: &ModelConfig, proprio_value: f32) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let frame = (0..cfg.image_height * cfg.image_width * 3)
        .map(|i| (i * 7 % 256) as u8)
        .collect();
    let proprio = vec![proprio_value; cfg.history * cfg.proprio_width()];
    (frame, proprio, vec![0.0; cfg.latent_dim])
}

fn options(device: DeviceChoice) -> EngineOptions {
    EngineOptions {
        device,
        adapter: std::env::var("AUTOGRASP_ADAPTER").ok(),
        ..EngineOptions::default()
    }
}

/// `infer` and `infer_traced` both fail with the stage `want_stage`.
fn assert_non_finite(weights: &ModelWeights, device: DeviceChoice, proprio: f32, want: &str) {
    let mut policy = load_policy(weights, &options(device)).expect("policy builds");
    let (frame, proprio, latent) = inputs(&weights.config, proprio);
    let input = PolicyInput {
        frame: &frame,
        proprio: &proprio,
        latent: &latent,
    };
    for traced in [false, true] {
        let err = if traced {
            policy.infer_traced(&input).map(|_| ()).unwrap_err()
        } else {
            policy.infer(&input).map(|_| ()).unwrap_err()
        };
        match &err {
            EngineError::NonFiniteOutput { stage, .. } => {
                assert_eq!(*stage, want, "{} traced={traced}: {err}", policy.device())
            }
            other => panic!("expected NonFiniteOutput, got {other:?}"),
        }
        assert!(err.to_string().contains("non-finite output"), "{err}");
    }
}

#[test]
fn cpu_overflowing_weights_fail_at_actions_norm() {
    assert_non_finite(&overflowing_head(), DeviceChoice::Cpu, 0.5, "actions_norm");
}

/// A random tiny model whose proprio projection sums its 36 inputs (all
/// weights 1, identity normalisation): a history of 3e38 gives +∞ tokens.
fn summing_proprio() -> ModelWeights {
    let cfg = ModelConfig::tiny();
    let mut w = autograsp_loaders::init::random_weights(&cfg, 7, DType::F32).unwrap();
    w.proprio_proj.weight.data.fill(1.0);
    w.norm.proprio_mean.fill(0.0);
    w.norm.proprio_std.fill(1.0);
    w
}

#[test]
fn cpu_overflowing_proprio_fails_at_tokens() {
    assert_non_finite(&summing_proprio(), DeviceChoice::Cpu, 3e38, "tokens");
}

#[test]
fn cpu_finite_model_still_succeeds() {
    let cfg = ModelConfig::tiny();
    let w = autograsp_loaders::init::random_weights(&cfg, 7, DType::F32).unwrap();
    let mut policy = load_policy(&w, &options(DeviceChoice::Cpu)).unwrap();
    let (frame, proprio, latent) = inputs(&cfg, 0.5);
    let input = PolicyInput {
        frame: &frame,
        proprio: &proprio,
        latent: &latent,
    };
    let actions = policy.infer(&input).expect("finite model runs");
    assert!(actions.values.iter().all(|v| v.is_finite()));
}

#[test]
fn cpu_threads_bounds_the_policy_pool() {
    let cfg = ModelConfig::tiny();
    let w = autograsp_loaders::init::random_weights(&cfg, 7, DType::F32).unwrap();
    let mut opts = options(DeviceChoice::Cpu);
    opts.cpu_threads = 1;
    let policy = load_policy(&w, &opts).unwrap();
    assert!(
        policy.device().starts_with("cpu (1 threads"),
        "{}",
        policy.device()
    );
    opts.cpu_threads = autograsp_engine::MAX_CPU_THREADS + 1;
    let err = load_policy(&w, &opts).map(|_| ()).unwrap_err();
    assert!(
        matches!(
            err,
            EngineError::InvalidOption {
                name: "cpu_threads",
                ..
            }
        ),
        "{err:?}"
    );
}

/// The GPU path reports the same errors (skipped without an adapter unless
/// `AUTOGRASP_REQUIRE_GPU=1`).
#[test]
fn gpu_non_finite_outputs_are_errors() {
    if gpu_support::context("gpu_non_finite_outputs_are_errors").is_none() {
        return;
    }
    assert_non_finite(&overflowing_head(), DeviceChoice::Gpu, 0.5, "actions_norm");
    assert_non_finite(&summing_proprio(), DeviceChoice::Gpu, 3e38, "tokens");
}

#[test]
fn cli_infer_exits_2_with_one_line() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let proprio = dir.path().join("proprio.csv");
    std::fs::write(
        &proprio,
        autograsp_loaders::csv::format_matrix(&vec![3e38; 4 * 36], 36),
    )
    .unwrap();
    let frame = common::fixtures_dir().join("tiny/frame.png");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["infer", "--json", "--device", "cpu", "--checkpoint"])
        .arg(&case.checkpoint)
        .arg("--image")
        .arg(&frame)
        .arg("--proprio")
        .arg(&proprio)
        .env("AUTOGRASP_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "stderr: {err}");
    assert!(o.stdout.is_empty(), "nothing printed as a result");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(
        lines[0].starts_with("error: non-finite output: stage `"),
        "{}",
        lines[0]
    );
}

/// `bench` checks every timed step, also on its `--per-kernel` path that
/// runs the GPU decoder directly: an overflowing model is a one-line
/// error, exit 2, not a latency report.
#[test]
fn cli_bench_of_an_overflowing_model_exits_2() {
    let cfg = ModelConfig::tiny();
    let mut tensors = autograsp_loaders::init::random_tensors(&cfg, 7).unwrap();
    for t in &mut tensors {
        match t.name.as_str() {
            "head_norm.weight" => t.data.fill(0.0),
            "head_norm.bias" => t.data.fill(3e38),
            "action_head.weight" => t.data[..cfg.d_model].fill(1.0),
            _ => {}
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("overflow.safetensors");
    autograsp_loaders::init::write_checkpoint(&ckpt, &cfg, &tensors, DType::F32).unwrap();
    let mut runs = vec![vec!["--device", "cpu"]];
    if gpu_support::context("cli_bench_of_an_overflowing_model_exits_2").is_some() {
        runs.push(vec!["--device", "gpu", "--per-kernel"]);
    }
    for extra in runs {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_autograsp"))
            .args(["bench", "--steps", "1", "--checkpoint"])
            .arg(&ckpt)
            .args(&extra)
            .env("AUTOGRASP_LOG", "warn")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: stderr: {err}");
        let last = err.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
        assert!(
            last.starts_with("error: non-finite output: stage `"),
            "{extra:?}: {err}"
        );
    }
}
