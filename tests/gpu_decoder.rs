//! The whole GPU decoder: every traced stage against the PyTorch fixtures
//! (`tiny`, `paper256`) and against the CPU path, F16 weights kept F16 on
//! the device and widened to F32; GPU = CPU on random `init` models of
//! several configurations (odd `n_encoder_layers` included); adapter
//! selection, input errors and profiling.
//!
//! Run one at a time: `cargo test --test gpu_decoder -- --test-threads=1`.
//! Without an adapter every test prints why it is skipped; with
//! `AUTOGRASP_REQUIRE_GPU=1` it fails instead.

mod gpu_support;

use std::path::PathBuf;

use autograsp_engine::gpu::context::{GpuOptions, GpuPlan};
use autograsp_engine::gpu::{GpuDecoder, ProfileMode};
use autograsp_engine::{CpuDecoder, EngineError, Policy, PolicyInput, Trace};
use autograsp_loaders::{DType, ModelConfig, ModelWeights};
use gpu_support::{check, context_with, rel_err};
use safetensors::SafeTensors;

/// Per-stage bound, relative to each tensor's max magnitude: the F32 target
/// of MODEL.md (1e-4) with headroom for the order of f32 sums on a GPU.
const STAGE_TOL: f32 = 5e-5;

/// `../shared/fixtures/<name>` beside the repository, or
/// `$AUTOGRASP_FIXTURES/<name>` (the device kit carries its own copy).
fn fixture_dir(name: &str) -> PathBuf {
    std::env::var_os("AUTOGRASP_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures"))
        .join(name)
}

/// A fixture's inputs and expected stages.
struct Case {
    image: Vec<u8>,
    proprio: Vec<f32>,
    latent: Vec<f32>,
    expected: Vec<(String, Vec<f32>)>,
}

fn load_case(name: &str) -> Option<(ModelWeights, Case)> {
    let dir = fixture_dir(name);
    if !dir.join("case.safetensors").exists() {
        panic!("fixture {} is missing", dir.display());
    }
    let weights = ModelWeights::load(dir.join("checkpoint.safetensors")).unwrap();
    let bytes = std::fs::read(dir.join("case.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let f32s = |key: &str| -> Vec<f32> {
        let t = st.tensor(key).unwrap();
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let case = Case {
        image: st.tensor("image").unwrap().data().to_vec(),
        proprio: f32s("proprio"),
        latent: f32s("latent"),
        expected: Trace::NAMES
            .iter()
            .map(|n| (n.to_string(), f32s(n)))
            .collect(),
    };
    Some((weights, case))
}

fn gpu_decoder(test: &str, w: &ModelWeights, allow_f16: bool) -> Option<GpuDecoder> {
    let ctx = context_with(test, &gpu_support::options(allow_f16))?;
    Some(GpuDecoder::with_context(ctx, w).unwrap())
}

/// Compare every stage of `got` with `want`; returns the worst error.
fn compare(label: &str, got: &Trace, want: &[(String, Vec<f32>)], tol: f32) -> f32 {
    let mut worst = 0f32;
    for (name, values) in want {
        let stage = got
            .get(name)
            .unwrap_or_else(|| panic!("{label}: stage {name} missing"));
        worst = worst.max(check(&format!("{label}: {name}"), &stage.data, values, tol));
    }
    worst
}

fn cpu_trace(w: &ModelWeights, input: &PolicyInput<'_>) -> Vec<(String, Vec<f32>)> {
    let mut cpu = CpuDecoder::new(w).expect("cpu decoder");
    cpu.infer_traced(input)
        .unwrap()
        .stages
        .into_iter()
        .map(|s| (s.name.to_string(), s.data))
        .collect()
}

/// Every stage of the fixture `name` on the GPU against the fixture and the
/// CPU: with the plan `AUTOGRASP_GPU_PLAN` names (the adapter's own when
/// unset), F16 weights kept and widened, then, unless that was already
/// the discrete plan, once more with the discrete plan forced (its max pool
/// folded into layer1.0's reads and its tokens assembled in image_proj's
/// epilogue: the `features` and `tokens` stages check both fusions).
fn fixture_test(test: &str, name: &str) {
    let Some((w, case)) = load_case(name) else {
        return;
    };
    let input = PolicyInput {
        frame: &case.image,
        proprio: &case.proprio,
        latent: &case.latent,
    };
    let cpu = cpu_trace(&w, &input);
    eprintln!("{name}: CPU vs fixture (for reference)");
    for (stage, values) in &cpu {
        let (_, want) = case.expected.iter().find(|(n, _)| n == stage).unwrap();
        eprintln!("  cpu {stage:<52} {:.2e}", rel_err(values, want));
    }
    let env = gpu_support::options(true);
    let mut runs: Vec<GpuOptions> = [true, false]
        .into_iter()
        .map(|allow_f16| GpuOptions {
            allow_f16,
            ..env.clone()
        })
        .collect();
    if env.plan != GpuPlan::Discrete {
        runs.push(GpuOptions {
            plan: GpuPlan::Discrete,
            ..env.clone()
        });
    }
    for (i, opts) in runs.into_iter().enumerate() {
        let Some(ctx) = context_with(test, &opts) else {
            return;
        };
        if i == 1 && !ctx.f16_weights() {
            continue; // the adapter has no SHADER_F16: run 0 was F32 already
        }
        let plan = ctx.plan();
        let mut gpu = GpuDecoder::with_context(ctx, &w).unwrap();
        let mode = if gpu.f16_tensors() > 0 {
            format!("F16 weights on device ({} tensors)", gpu.f16_tensors())
        } else {
            "F32 weights on device".to_string()
        };
        eprintln!(
            "{name}: {} — {} plan, {mode}, {} launches",
            gpu.device(),
            plan.name(),
            gpu.dispatch_count()
        );
        if plan == GpuPlan::Discrete {
            assert_fused(&gpu, name);
        }
        let started = std::time::Instant::now();
        let trace = gpu.infer_traced(&input).unwrap();
        eprintln!("  traced step {:.3} s", started.elapsed().as_secs_f64());
        let label = format!("{name} {} plan", plan.name());
        compare(
            &format!("{label} gpu vs fixture"),
            &trace,
            &case.expected,
            STAGE_TOL,
        );
        compare(&format!("{label} gpu vs cpu"), &trace, &cpu, STAGE_TOL);
        let actions = gpu.infer(&input).unwrap();
        assert_eq!(
            actions.values,
            trace.get("actions").unwrap().data,
            "infer and infer_traced disagree"
        );
    }
}

/// The discrete plan's fusions are in `gpu`'s launches: no max-pool and no
/// token-assembly launch, layer1.0's convolutions reading the stem's output
/// through the pool, image_proj assembling the tokens.
fn assert_fused(gpu: &GpuDecoder, what: &str) {
    let kernels: Vec<&str> = gpu.dispatches().map(|d| d.kernel.name()).collect();
    assert!(
        !kernels.contains(&"maxpool") && !kernels.contains(&"tokens"),
        "{what}: the discrete plan launches {kernels:?}"
    );
    let flagged = |name: &str| {
        gpu.dispatches()
            .filter(|d| d.constant(name) == Some(1.0))
            .map(|d| d.label.as_str())
            .collect::<Vec<_>>()
    };
    assert_eq!(
        flagged("POOL_A"),
        ["backbone.layer1.0.maxpool+conv1"],
        "{what}"
    );
    assert_eq!(
        flagged("POOL_RES"),
        ["backbone.layer1.0.conv2+maxpool"],
        "{what}"
    );
    assert_eq!(flagged("TOKENS"), ["image_proj+tokens"], "{what}");
}

#[test]
fn tiny_fixture_every_stage_matches_fixture_and_cpu() {
    fixture_test("tiny_fixture_every_stage_matches_fixture_and_cpu", "tiny");
}

#[test]
fn paper256_fixture_every_stage_matches_fixture_and_cpu() {
    fixture_test(
        "paper256_fixture_every_stage_matches_fixture_and_cpu",
        "paper256",
    );
}

fn random_input(cfg: &ModelConfig, seed: u64) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let frame: Vec<u8> = (0..cfg.image_height * cfg.image_width * 3)
        .map(|i| ((i as u64 * 2654435761 + seed) >> 7) as u8)
        .collect();
    let proprio: Vec<f32> = gpu_support::random(seed, cfg.history * cfg.proprio_width(), 80.0)
        .iter()
        .map(|v| v + 40.0)
        .collect();
    let latent = gpu_support::random(seed + 1, cfg.latent_dim, 1.0);
    (frame, proprio, latent)
}

#[test]
fn random_models_of_several_configs_gpu_equals_cpu() {
    let test = "random_models_of_several_configs_gpu_equals_cpu";
    let configs = [
        (
            "tiny, N1 = 3 (odd: the decoder sees the reversed order), N2 = 1",
            ModelConfig {
                n_encoder_layers: 3,
                n_decoder_layers: 1,
                ..ModelConfig::tiny()
            },
            DType::F32,
        ),
        (
            "d 36 (not a multiple of 4), N 5, 50x71 frame (H·W·3 not a multiple of 4), N1 = 1, F16",
            ModelConfig {
                image_height: 50,
                image_width: 71,
                d_state: 5,
                d_conv: 3,
                history: 3,
                chunk: 4,
                latent_dim: 5,
                n_encoder_layers: 1,
                n_decoder_layers: 2,
                ..ModelConfig::tiny().with_d_model(36)
            },
            DType::F16,
        ),
        (
            "d 64, N 16, 96x128 frame, N1 = 2, N2 = 3, BF16 (widened)",
            ModelConfig {
                image_height: 96,
                image_width: 128,
                d_state: 16,
                history: 6,
                chunk: 7,
                latent_dim: 16,
                n_encoder_layers: 2,
                n_decoder_layers: 3,
                ..ModelConfig::tiny().with_d_model(64)
            },
            DType::BF16,
        ),
        (
            "d 17, d_inner 34 (not multiples of 4: the norm and conv1d run unfused), N1 = 1, N2 = 1",
            ModelConfig {
                n_encoder_layers: 1,
                n_decoder_layers: 1,
                ..ModelConfig::tiny().with_d_model(17)
            },
            DType::F32,
        ),
    ];
    for (i, (what, cfg, dtype)) in configs.into_iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        autograsp_loaders::init::write_random_checkpoint(&path, &cfg, 7 + i as u64, dtype).unwrap();
        let w = ModelWeights::load(&path).unwrap();
        let (frame, proprio, latent) = random_input(&cfg, 11 + i as u64);
        let input = PolicyInput {
            frame: &frame,
            proprio: &proprio,
            latent: &latent,
        };
        let cpu = cpu_trace(&w, &input);
        let Some(mut gpu) = gpu_decoder(test, &w, true) else {
            return;
        };
        eprintln!("{what}: {} F16 tensors on device", gpu.f16_tensors());
        // Fused prologues where widths are multiples of 4, own launches
        // otherwise.
        let unfused = gpu
            .dispatches()
            .filter(|d| ["layer_norm", "conv1d"].contains(&d.kernel.name()))
            .count();
        let layers = cfg.n_encoder_layers + cfg.n_decoder_layers;
        let unaligned = |width: usize| usize::from(!width.is_multiple_of(4));
        let expect = layers * (unaligned(cfg.d_model) + unaligned(cfg.d_inner()));
        assert_eq!(unfused, expect, "{what}: unfused norm/conv1d launches");
        let trace = gpu.infer_traced(&input).unwrap();
        compare(&format!("init #{i} gpu vs cpu"), &trace, &cpu, STAGE_TOL);
        // The same model planned as a discrete GPU got it before (split-K
        // k-groups; the third model) and as it gets it now (split-K across
        // workgroups, the max pool and the tokens fused; every model: the
        // second one's 25x36 stem output puts the pool's padding on the
        // last row and column).
        let mut plans = vec![(GpuPlan::Discrete, "SPLITS")];
        if i == 2 {
            plans.insert(0, (GpuPlan::Portable, "SK"));
        }
        for (plan, constant) in plans {
            let mut ctx = context_with(test, &GpuOptions::default()).unwrap();
            ctx.set_plan(plan);
            if plan == GpuPlan::Portable {
                ctx.set_split_k_target(256);
            }
            let mut gpu = GpuDecoder::with_context(ctx, &w).unwrap();
            let splits = gpu
                .dispatches()
                .filter(|d| d.constant(constant).is_some_and(|s| s > 1.0))
                .count();
            eprintln!("{what}, {} plan: {splits} split launches", plan.name());
            if i == 2 {
                assert!(splits > 0);
            }
            if plan == GpuPlan::Discrete {
                assert_fused(&gpu, what);
            }
            let trace = gpu.infer_traced(&input).unwrap();
            compare(
                &format!("init #{i} {} plan gpu vs cpu", plan.name()),
                &trace,
                &cpu,
                STAGE_TOL,
            );
        }
    }
}

/// The paper-size step as planned for a discrete GPU (split-K where grids
/// are small) and for lavapipe: the same launches (the discrete plan two
/// fewer: the max pool and the tokens fused into their neighbours), each
/// one dispatch, all in one submission, and the counts `bench --json`
/// reports are the ones recorded.
#[test]
fn paper_step_is_one_submission_and_split_k_adds_no_launches() {
    let test = "paper_step_is_one_submission_and_split_k_adds_no_launches";
    let cfg = ModelConfig::paper();
    let w = autograsp_loaders::init::random_weights(&cfg, 0, DType::F32).unwrap();
    let (frame, proprio, latent) = random_input(&cfg, 5);
    let input = PolicyInput {
        frame: &frame,
        proprio: &proprio,
        latent: &latent,
    };
    let mut counts = Vec::new();
    for (plan, target) in [
        (GpuPlan::Portable, None),
        (GpuPlan::Portable, Some(256)),
        (GpuPlan::Discrete, None),
    ] {
        let Some(mut ctx) = context_with(test, &GpuOptions::default()) else {
            return;
        };
        ctx.set_plan(plan);
        if let Some(t) = target {
            ctx.set_split_k_target(t);
        }
        let mut gpu = GpuDecoder::with_context(ctx, &w).unwrap();
        assert_eq!(gpu.dispatches_per_step(), 0, "no step yet");
        // the register prefetch is the discrete plan's alone
        let prefetching = gpu
            .dispatches()
            .filter(|d| d.constant("PREFETCH").is_some_and(|p| p != 0.0))
            .count();
        assert_eq!(prefetching > 0, plan == GpuPlan::Discrete, "{prefetching}");
        let split: Vec<String> = gpu
            .dispatches()
            .filter(|d| {
                d.constant("SK").is_some_and(|sk| sk > 1.0)
                    || d.constant("SPLITS").is_some_and(|s| s > 1.0)
            })
            .map(|d| d.label.clone())
            .collect();
        gpu.infer(&input).unwrap();
        eprintln!(
            "paper step, {} plan, split-K target {target:?}: {} dispatches, {} submissions, {} with split-K: {split:?}",
            plan.name(),
            gpu.dispatches_per_step(),
            gpu.submissions_per_step(),
            split.len()
        );
        assert_eq!(gpu.dispatches_per_step(), gpu.dispatch_count());
        assert_eq!(gpu.submissions_per_step(), 1);
        if target.is_some() || plan == GpuPlan::Discrete {
            assert!(!split.is_empty(), "discrete planning splits small grids");
        }
        if plan == GpuPlan::Discrete {
            assert_fused(&gpu, "paper step");
        }
        counts.push(gpu.dispatches_per_step());
    }
    assert_eq!(
        counts[0], counts[1],
        "split-K must not add launches: {counts:?}"
    );
    // The discrete plan has neither the max-pool launch nor the tokens one.
    assert_eq!(counts[2] + 2, counts[0], "{counts:?}");
    assert!(counts[0] <= 61, "{} launches", counts[0]);
}

/// The discrete plan (tiles sized from the device's workgroup memory, K
/// split across workgroups where grids are small, the max pool and the
/// tokens fused), forced on this adapter: the paper-size step in one
/// submission of at most 59 launches, every
/// stage as the CPU computes it, the small grids (x_proj, out_proj, layer 4)
/// split, and a second step on new inputs right too (the split counters
/// are back at 0 after every step).
#[test]
fn paper_step_in_the_discrete_plan_matches_cpu_at_every_stage() {
    let test = "paper_step_in_the_discrete_plan_matches_cpu_at_every_stage";
    let cfg = ModelConfig::paper();
    let w = autograsp_loaders::init::random_weights(&cfg, 3, DType::F32).unwrap();
    let Some(mut ctx) = context_with(test, &GpuOptions::default()) else {
        return;
    };
    ctx.set_plan(GpuPlan::Discrete);
    // A paper step on lavapipe takes seconds, and much longer on a loaded
    // CI host (the discrete plan's many small workgroups suit a CPU
    // adapter least): room beyond the default 120 s before "hung".
    ctx.set_poll_timeout(std::time::Duration::from_secs(600));
    let mut gpu = GpuDecoder::with_context(ctx, &w).unwrap();
    assert_fused(&gpu, "paper, discrete plan");
    for needle in ["x_proj", "out_proj", "layer4"] {
        let split = gpu
            .dispatches()
            .filter(|d| d.label.contains(needle))
            .all(|d| d.constant("SPLITS").is_some_and(|s| s > 1.0));
        assert!(split, "every {needle} launch splits K across workgroups");
    }
    // Every vec4 GEMM and convolution fetches its next K tile into
    // registers, so the stages below check the prefetching kernels.
    let vec4: Vec<_> = gpu
        .dispatches()
        .filter(|d| matches!(d.entry, "gemm_vec4" | "conv_vec4"))
        .collect();
    assert!(vec4.len() > 40, "{} vec4 launches", vec4.len());
    for d in vec4 {
        assert_eq!(d.constant("PREFETCH"), Some(1.0), "{} prefetches", d.label);
    }
    for seed in [21, 22] {
        let (frame, proprio, latent) = random_input(&cfg, seed);
        let input = PolicyInput {
            frame: &frame,
            proprio: &proprio,
            latent: &latent,
        };
        let cpu = cpu_trace(&w, &input);
        let trace = gpu.infer_traced(&input).unwrap();
        compare(
            &format!("paper, discrete plan, input {seed}"),
            &trace,
            &cpu,
            STAGE_TOL,
        );
        gpu.infer(&input).unwrap();
        assert_eq!(gpu.submissions_per_step(), 1);
        assert!(
            gpu.dispatches_per_step() <= 59,
            "{}",
            gpu.dispatches_per_step()
        );
    }
}

#[test]
fn weights_that_disagree_with_the_plan_get_the_cpu_decoders_typed_error() {
    let test = "weights_that_disagree_with_the_plan_get_the_cpu_decoders_typed_error";
    let w = autograsp_loaders::init::random_weights(&ModelConfig::tiny(), 3, DType::F32).unwrap();
    let Some(ctx) = context_with(test, &GpuOptions::default()) else {
        return;
    };
    let mut bad = w.clone();
    bad.backbone.blocks[2].conv1.stride = 1;
    let Err(cpu) = CpuDecoder::new(&bad) else {
        panic!("the CPU decoder accepted weights that disagree with the plan");
    };
    let gpu = GpuDecoder::with_context(ctx, &bad).unwrap_err();
    match (&cpu, &gpu) {
        (EngineError::Weights(c), EngineError::Weights(g)) => {
            assert_eq!(g.tensor, "backbone.layer2.0.conv1.weight");
            assert_eq!(c.to_string(), g.to_string());
        }
        _ => panic!("expected the same weights error, got CPU {cpu:?} and GPU {gpu:?}"),
    }
    let Some(ctx) = context_with(test, &GpuOptions::default()) else {
        return;
    };
    let mut bad = w;
    bad.config.n_encoder_layers = 0;
    let gpu = GpuDecoder::with_context(ctx, &bad).unwrap_err();
    assert!(matches!(gpu, EngineError::Config(_)), "{gpu:?}");
}

#[test]
fn repeated_steps_are_deterministic_and_bad_inputs_are_errors() {
    let test = "repeated_steps_are_deterministic_and_bad_inputs_are_errors";
    let Some((w, case)) = load_case("tiny") else {
        return;
    };
    let Some(mut gpu) = gpu_decoder(test, &w, true) else {
        return;
    };
    let input = PolicyInput {
        frame: &case.image,
        proprio: &case.proprio,
        latent: &case.latent,
    };
    let first = gpu.infer(&input).unwrap();
    // A different input in between must not leak into the next step.
    let other_latent = vec![0.5; case.latent.len()];
    let other = gpu
        .infer(&PolicyInput {
            latent: &other_latent,
            ..input
        })
        .unwrap();
    assert_ne!(first.values, other.values, "the latent has no effect");
    // Steps after the first run the commands encoded during the one before.
    let again = gpu.infer(&input).unwrap();
    assert_eq!(first.values, again.values, "steps are not repeatable");
    assert_eq!(gpu.dispatches_per_step(), gpu.dispatch_count());
    assert_eq!(gpu.submissions_per_step(), 1);
    assert_eq!(
        (first.chunk, first.joints),
        (w.config.chunk, w.config.joints)
    );

    let short = &case.image[..case.image.len() - 3];
    let err = gpu
        .infer(&PolicyInput {
            frame: short,
            ..input
        })
        .unwrap_err();
    assert!(
        matches!(err, EngineError::InputShape { name: "frame", .. }),
        "{err}"
    );
    let mut nan = case.proprio.clone();
    nan[5] = f32::NAN;
    let err = gpu
        .infer(&PolicyInput {
            proprio: &nan,
            ..input
        })
        .unwrap_err();
    assert!(
        matches!(
            err,
            EngineError::NonFiniteInput {
                name: "proprio",
                index: 5
            }
        ),
        "{err}"
    );
    // The decoder still works after rejected inputs.
    assert_eq!(gpu.infer(&input).unwrap().values, first.values);
}

#[test]
fn adapter_selection_by_name_and_error_listing_adapters() {
    let test = "adapter_selection_by_name_and_error_listing_adapters";
    let Some(ctx) = context_with(test, &GpuOptions::default()) else {
        return;
    };
    let name = ctx.adapter().name.clone();
    drop(ctx);
    // A case-insensitive substring of the name selects that adapter.
    let part: String = name.chars().take(4).collect::<String>().to_uppercase();
    let again = autograsp_engine::gpu::GpuContext::with_options(&GpuOptions {
        adapter: Some(part.clone()),
        allow_f16: true,
        ..GpuOptions::default()
    })
    .unwrap();
    assert!(again.adapter().name.to_uppercase().contains(&part));
    drop(again);
    let err = autograsp_engine::gpu::GpuContext::with_options(&GpuOptions {
        adapter: Some("no-such-adapter-xyz".into()),
        allow_f16: true,
        ..GpuOptions::default()
    })
    .unwrap_err();
    let msg = err.to_string();
    eprintln!("  error for an unknown adapter: {msg}");
    assert!(matches!(err, EngineError::DeviceUnavailable(_)));
    assert!(
        msg.contains("adapters seen") && msg.contains(&name),
        "{msg}"
    );
    assert!(!autograsp_engine::gpu::list_adapters().is_empty());
}

#[test]
fn profile_times_every_launch() {
    let test = "profile_times_every_launch";
    let Some((w, case)) = load_case("tiny") else {
        return;
    };
    let Some(mut gpu) = gpu_decoder(test, &w, true) else {
        return;
    };
    let input = PolicyInput {
        frame: &case.image,
        proprio: &case.proprio,
        latent: &case.latent,
    };
    if !gpu.can_profile() {
        let err = gpu.profile(&input).unwrap_err();
        eprintln!("SKIPPED {test}: {err}");
        assert!(!gpu_support::gpu_required() || !gpu.context().timestamps());
        return;
    }
    let p = gpu.profile(&input).unwrap();
    assert_eq!(p.kernels.len(), gpu.dispatch_count());
    assert!(
        p.kernels
            .iter()
            .all(|k| k.nanos.is_finite() && k.nanos >= 0.0)
    );
    // Every launch carries the work and traffic its planner estimated.
    assert!(
        p.kernels.iter().all(|k| k.flops > 0.0 && k.bytes > 0.0),
        "{:?}",
        p.kernels
    );
    let cfg = w.config.clone();
    let ip = p.kernels.iter().find(|k| k.label.starts_with("image_proj"));
    let ip = ip.expect("an image_proj launch");
    let kk = autograsp_loaders::layout::FEATURE_CHANNELS as f64;
    let (m, n) = (cfg.image_tokens() as f64, cfg.d_model as f64);
    let gemm = 2.0 * m * n * kk + m * n;
    if ip.label == "image_proj+tokens" {
        // the discrete plan: token assembly's work in the same launch
        let tokens = autograsp_engine::gpu::tokens::tokens_cost(&cfg).flops;
        assert_eq!(ip.flops, gemm + tokens, "GEMM with bias, then the tokens");
    } else {
        assert_eq!(ip.flops, gemm, "GEMM with bias");
    }
    let summed: f64 = p.by_kernel().iter().map(|s| s.flops).sum();
    assert_eq!(summed, p.total_cost().flops);
    for s in p.by_kernel() {
        eprintln!(
            "  {:<16} {:>3} launches {:>10.1} us {:>9.3} GFLOP {:>9.3} MB",
            s.kernel,
            s.launches,
            s.nanos / 1e3,
            s.flops / 1e9,
            s.bytes / 1e6
        );
    }
    // Timestamps go inside the step's own passes where the adapter allows
    // it; otherwise (or when chosen) one pass per launch. Either way every
    // launch gets one time, in the same order.
    let inside = gpu.context().timestamps_inside_passes();
    eprintln!("  profile mode {:?}", gpu.profile_mode());
    if inside {
        assert_eq!(gpu.profile_mode(), Some(ProfileMode::InsidePasses));
    } else {
        assert_eq!(gpu.profile_mode(), Some(ProfileMode::PassPerDispatch));
        assert!(gpu.set_profile_mode(ProfileMode::InsidePasses).is_err());
    }
    gpu.set_profile_mode(ProfileMode::PassPerDispatch).unwrap();
    let apart = gpu.profile(&input).unwrap();
    let labels = |p: &autograsp_engine::gpu::Profile| -> Vec<String> {
        p.kernels.iter().map(|k| k.label.clone()).collect()
    };
    assert_eq!(labels(&apart), labels(&p));
    assert!(
        apart
            .kernels
            .iter()
            .all(|k| k.nanos.is_finite() && k.nanos >= 0.0)
    );
    if inside {
        gpu.set_profile_mode(ProfileMode::InsidePasses).unwrap();
    }
    // Profiling does not disturb the results of normal steps.
    let a = gpu.infer(&input).unwrap();
    let (_, want) = case.expected.iter().find(|(n, _)| n == "actions").unwrap();
    assert!(rel_err(&a.values, want) < STAGE_TOL);
}

/// The `autograsp` binary: this build's, or `$AUTOGRASP_BIN` where the test
/// binary runs away from its build (the device kit).
fn autograsp(args: &[&str]) -> std::process::Output {
    autograsp_command()
        .args(args)
        .output()
        .expect("the autograsp binary runs")
}

/// The CLI under test (`AUTOGRASP_BIN` where the device kit carries it).
fn autograsp_command() -> std::process::Command {
    let bin = std::env::var_os("AUTOGRASP_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_autograsp")));
    std::process::Command::new(bin)
}

#[test]
fn cli_devices_infer_and_bench_on_the_gpu() {
    let test = "cli_devices_infer_and_bench_on_the_gpu";
    let Some(ctx) = context_with(test, &GpuOptions::default()) else {
        return;
    };
    let adapter = ctx.adapter().name.clone();
    drop(ctx);

    let out = autograsp(&["devices", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = list.as_array().unwrap();
    assert!(
        list.iter()
            .any(|a| a["name"] == adapter.as_str() && a["default"] == true)
    );
    assert!(
        list.iter()
            .all(|a| a["limits"]["max_compute_workgroups_per_dimension"].is_u64())
    );

    // infer --device gpu --json on the tiny fixture reports the adapter.
    let Some((_, case)) = load_case("tiny") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("proprio.csv");
    let rows: Vec<String> = case
        .proprio
        .chunks(36)
        .map(|r| {
            r.iter()
                .map(|v| format!("{v:e}"))
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect();
    std::fs::write(&csv, rows.join("\n")).unwrap();
    let fx = fixture_dir("tiny");
    let out = autograsp(&[
        "infer",
        "--checkpoint",
        fx.join("checkpoint.safetensors").to_str().unwrap(),
        "--image",
        fx.join("frame.png").to_str().unwrap(),
        "--proprio",
        csv.to_str().unwrap(),
        "--device",
        "gpu",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let device = v["device"].as_str().unwrap();
    assert!(device.contains(&adapter), "{device}");
    let got: Vec<f32> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect();
    let (_, want) = case.expected.iter().find(|(n, _)| n == "actions").unwrap();
    check("cli infer --device gpu: actions", &got, want, STAGE_TOL);

    let out = autograsp(&[
        "bench",
        "--device",
        "gpu",
        "--config",
        "tiny",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--per-kernel",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains(&adapter), "{stdout}");
    assert!(
        stdout.contains("per-kernel GPU time") || stdout.contains("per-kernel: unavailable"),
        "{stdout}"
    );
    eprintln!("{stdout}");

    // bench --json on the GPU counts the step's launches (within the
    // issue's 64) and its one submission.
    let out = autograsp(&[
        "bench", "--device", "gpu", "--config", "tiny", "--steps", "1", "--warmup", "0", "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let dispatches = v["dispatches"].as_u64().expect("dispatches");
    assert!((1..=64).contains(&dispatches), "{v}");
    assert_eq!(v["submissions"], 1, "{v}");
    assert!(v["median_ms"].as_f64().is_some_and(|t| t > 0.0), "{v}");

    // bench --explain=h100 models the discrete plan: the fused launches
    // and what they fuse, two launches fewer than the portable plan.
    let explain = |plan: &str| {
        let out = autograsp_command()
            .args([
                "bench",
                "--device",
                "gpu",
                "--config",
                "tiny",
                "--explain=h100",
            ])
            .env(autograsp_engine::gpu::context::PLAN_ENV, plan)
            .output()
            .expect("the autograsp binary runs");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let (discrete, portable) = (explain("discrete"), explain("portable"));
    for needle in [
        "discrete plan",
        "backbone.layer1.0.maxpool+conv1",
        "backbone.layer1.0.conv2+maxpool",
        "image_proj+tokens",
        "maxpool residual",
        "fused: ",
    ] {
        assert!(discrete.contains(needle), "{needle}: {discrete}");
    }
    assert!(!discrete.contains("maxpool:main") && !discrete.contains("tokens:main"));
    assert!(portable.contains("maxpool:main") && portable.contains("tokens:main"));
    let launches = |text: &str| -> usize {
        // the summary line: "<n> launches, <x> GFLOP; ..."
        let word = |l: &str| l.split_whitespace().next().and_then(|w| w.parse().ok());
        let summary = text.lines().filter(|l| l.contains(" launches, "));
        summary.filter_map(word).next().expect("a launch count")
    };
    assert_eq!(launches(&discrete) + 2, launches(&portable), "{discrete}");
}
