//! `autograsp eval`: the study's success rates in simulation, the policy
//! beside the scripted demonstrator (upper bound) and random weights
//! (lower bound).

use std::path::PathBuf;

use anyhow::Context;
use autograsp_engine::load_policy;
use autograsp_hand::eval::{Controller, EvalConfig, Rates, TrialResult, run_trials, trial_json};
use clap::Args;

use super::common::{ConfigArg, DeviceArg, model_weights};

/// The study's success rates (Shi et al., IEEE TNSRE 2025), for the table.
const STUDY: (f64, f64, f64) = (0.98, 0.95, 0.99);

/// Closed-loop success rates in simulation, in simulated time: N
/// randomised trials (object size, weight and colour, approach speed and
/// offset, hold time; every third trial with settings held out from the
/// training demonstrations), each a scripted arm trajectory (reach, wait,
/// lift, hold, lower, withdraw) with the simulated hand's physics stepped
/// once a control period and the wrist view rendered from the scene.
/// Grasped, held, dropped and released are decided from the contact forces
/// against the object's weight. Reports SR_r-g (held when the lift starts,
/// over all trials), SR_l-h-l (kept until it is back on the table, over
/// the grasped), SR_r-r (let go before the hand withdraws, over the kept),
/// SR_trial (all three, over all trials) and the mean times to grasp and to
/// release, for the policy, the scripted demonstrator of `collect` (upper
/// bound) and the same model with random weights (lower bound).
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The policy to evaluate (default: the shipped policy,
    /// train/policies/sim-grasp.safetensors).
    #[arg(long, value_name = "FILE", conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Evaluate a random-weight model of --config's sizes instead.
    #[arg(long)]
    random: bool,
    /// Sizes of the --random model.
    #[arg(long, value_enum, default_value = "tiny", requires = "random")]
    config: ConfigArg,
    /// Trials, 1 to 100000.
    #[arg(long, default_value_t = 100)]
    trials: u64,
    /// Seed of the trials (objects and trajectories).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where to run the decoder.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceArg,
    /// Skip the scripted and random-weight bounds.
    #[arg(long)]
    no_bounds: bool,
    /// Print one JSON object: {"trials", "sr_rg", "sr_lhl", "sr_rr",
    /// "sr_trial", "per_trial": [...], ...} (the bounds under
    /// "upper_bound" and "lower_bound").
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    realtime: super::realtime::RealtimeArgs,
}

fn fmt_rate(v: Option<f64>) -> String {
    v.map_or_else(|| "   -".into(), |v| format!("{v:.2}"))
}

fn fmt_s(v: Option<f64>) -> String {
    v.map_or_else(|| "    -".into(), |v| format!("{v:.2} s"))
}

fn rates_json(r: &Rates) -> serde_json::Value {
    serde_json::json!({
        "trials": r.trials,
        "sr_rg": r.sr_rg,
        "sr_lhl": r.sr_lhl,
        "sr_rr": r.sr_rr,
        "sr_trial": r.sr_trial,
        "mean_time_to_grasp_s": r.mean_time_to_grasp_s,
        "mean_time_to_release_s": r.mean_time_to_release_s,
    })
}

fn row(name: &str, r: &Rates) -> String {
    format!(
        "{name:<22} {:>6} {:>8} {:>6} {:>8}   {:>7}   {:>7}",
        format!("{:.2}", r.sr_rg),
        fmt_rate(r.sr_lhl),
        fmt_rate(r.sr_rr),
        format!("{:.2}", r.sr_trial),
        fmt_s(r.mean_time_to_grasp_s),
        fmt_s(r.mean_time_to_release_s),
    )
}

/// Run `eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let cfg = EvalConfig::default();
    cfg.validate()?;
    if !(1..=autograsp_hand::eval::MAX_TRIALS).contains(&a.trials) {
        anyhow::bail!("--trials {}: expected 1 to 100000", a.trials);
    }
    let path = match (&a.checkpoint, a.random) {
        (Some(p), _) => Some(p.clone()),
        (None, true) => None,
        (None, false) => Some(super::shipped::shipped_policy()?),
    };
    let weights = model_weights(path.as_ref(), a.config, 0)?;
    let model = weights.config.clone();
    let options = a.realtime.engine(super::common::engine_options(a.device)?);
    let mut policy = load_policy(&weights, &options)?;
    let name = match (&path, a.checkpoint.is_none()) {
        (Some(p), true) => format!("shipped policy {}", p.display()),
        (Some(p), false) => format!("checkpoint {}", p.display()),
        (None, _) => format!("random weights ({:?} sizes)", a.config),
    };
    if !a.json {
        println!(
            "evaluating {name} on {} ({}×{} frames, history {}, chunk {})",
            policy.device(),
            model.image_width,
            model.image_height,
            model.history,
            model.chunk
        );
        if path.is_some() && a.checkpoint.is_none() {
            println!("the shipped policy: {}", super::shipped::SHIPPED_NOTE);
        }
        println!(
            "{} trials from seed {} ({} with settings held out from training), {} Hz, simulated time",
            a.trials,
            a.seed,
            (0..a.trials).filter(|i| i % 3 == 2).count(),
            cfg.hz
        );
    }
    let progress = !a.json && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut on_trial = |r: &TrialResult| {
        if progress {
            eprint!(
                "\rtrial {:>4}: {}",
                r.spec.index + 1,
                if r.success() { "ok  " } else { "fail" }
            );
        }
    };
    let results = run_trials(
        &mut Controller::Policy(policy.as_mut()),
        a.seed,
        a.trials,
        &cfg,
        &mut on_trial,
    )
    .context("evaluating the policy")?;
    if progress {
        eprintln!();
    }
    let rates = Rates::of(&results);
    let held_out = Rates::of(results.iter().filter(|r| r.spec.held_out));
    let (upper, lower) = if a.no_bounds {
        (None, None)
    } else {
        let upper = run_trials(
            &mut Controller::Scripted,
            a.seed,
            a.trials,
            &cfg,
            &mut |_| {},
        )
        .context("evaluating the scripted demonstrator")?;
        let lower = if a.random {
            None
        } else {
            let w =
                autograsp_loaders::init::random_weights(&model, 0, autograsp_loaders::DType::F32)
                    .context("random-weight model")?;
            let mut random = load_policy(&w, &options)?;
            Some(
                run_trials(
                    &mut Controller::Policy(random.as_mut()),
                    a.seed,
                    a.trials,
                    &cfg,
                    &mut |_| {},
                )
                .context("evaluating random weights")?,
            )
        };
        (Some(upper), lower)
    };
    let infer_mean = results.iter().map(|r| r.mean_infer_ms).sum::<f64>() / results.len() as f64;
    let infer_max = results.iter().map(|r| r.max_infer_ms).fold(0.0, f64::max);
    let failures: u64 = results.iter().map(|r| r.inference_failures).sum();
    if a.json {
        let mut doc = serde_json::json!({
            "policy": name,
            "device": policy.device(),
            "seed": a.seed,
            "trials": rates.trials,
            "sr_rg": rates.sr_rg,
            "sr_lhl": rates.sr_lhl,
            "sr_rr": rates.sr_rr,
            "sr_trial": rates.sr_trial,
            "mean_time_to_grasp_s": rates.mean_time_to_grasp_s,
            "mean_time_to_release_s": rates.mean_time_to_release_s,
            "held_out": rates_json(&held_out),
            "infer_mean_ms": infer_mean,
            "infer_max_ms": infer_max,
            "inference_failures": failures,
            "per_trial": results.iter().map(trial_json).collect::<Vec<_>>(),
        });
        if let Some(u) = &upper {
            doc["upper_bound"] = rates_json(&Rates::of(u));
        }
        if let Some(l) = &lower {
            doc["lower_bound"] = rates_json(&Rates::of(l));
        }
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "{:<22} {:>6} {:>8} {:>6} {:>8}   {:>7}   {:>7}",
        "", "SR_r-g", "SR_l-h-l", "SR_r-r", "SR_trial", "t_grasp", "t_release"
    );
    println!("{}", row("policy", &rates));
    println!("{}", row("  held-out trials", &held_out));
    if let Some(u) = &upper {
        println!("{}", row("scripted (upper bound)", &Rates::of(u)));
    }
    if let Some(l) = &lower {
        println!("{}", row("random (lower bound)", &Rates::of(l)));
    }
    println!(
        "{:<22} {:>6.2} {:>8.2} {:>6.2} {:>8}",
        "study (Shi et al.)", STUDY.0, STUDY.1, STUDY.2, "-"
    );
    println!(
        "policy step: mean {infer_mean:.1} ms, max {infer_max:.1} ms (period {:.1} ms); {failures} failed steps",
        1e3 / cfg.hz
    );
    Ok(())
}
