//! The tools for the people who run autograsp: `verify` (CPU reference vs
//! GPU on the same inputs), `report` (a picture of a recorded trial),
//! `replay` (the policy re-run on a recording) and `bench --compare` (both
//! executors side by side).

mod common;
mod gpu_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use common::FixtureCase;

fn autograsp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(args)
        .env("AUTOGRASP_LOG", "warn")
        .output()
        .expect("autograsp runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The tiny fixture's checkpoint, frame, proprio and latent as files.
struct TinyFiles {
    _dir: tempfile::TempDir,
    checkpoint: String,
    image: String,
    proprio: String,
    latent: String,
}

fn tiny_files() -> TinyFiles {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let rows = case.proprio.len() / 36;
    let proprio = dir.path().join("proprio.csv");
    std::fs::write(
        &proprio,
        autograsp_loaders::csv::format_matrix(&case.proprio[..rows * 36], 36),
    )
    .unwrap();
    let latent = dir.path().join("latent.csv");
    std::fs::write(
        &latent,
        autograsp_loaders::csv::format_matrix(&case.latent, case.latent.len()),
    )
    .unwrap();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    TinyFiles {
        checkpoint: s(&case.checkpoint),
        image: s(&common::fixtures_dir().join("tiny/frame.png")),
        proprio: s(&proprio),
        latent: s(&latent),
        _dir: dir,
    }
}

fn verify_tiny(f: &TinyFiles, extra: &[&str]) -> Output {
    let mut args = vec![
        "verify",
        "--checkpoint",
        &f.checkpoint,
        "--image",
        &f.image,
        "--proprio",
        &f.proprio,
        "--latent",
        &f.latent,
    ];
    args.extend_from_slice(extra);
    autograsp(&args)
}

/// Whether a GPU adapter opens here (skip loudly otherwise; a failure under
/// AUTOGRASP_REQUIRE_GPU=1).
fn have_gpu(test: &str) -> bool {
    gpu_support::context(test).is_some()
}

#[test]
fn verify_passes_on_the_tiny_fixture() {
    if !have_gpu("verify_passes_on_the_tiny_fixture") {
        return;
    }
    let f = tiny_files();
    let o = verify_tiny(&f, &["--json"]);
    assert_eq!(o.status.code(), Some(0), "{}{}", stdout(&o), stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("one JSON object");
    assert_eq!(v["pass"], true);
    assert!(v["devices"]["reference"].as_str().unwrap().contains("cpu"));
    assert!(!v["devices"]["candidate"].as_str().unwrap().is_empty());
    let stages = v["stages"].as_array().unwrap();
    let names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "features",
            "tokens",
            "encoded",
            "action_tokens",
            "actions_norm",
            "actions"
        ]
    );
    for s in stages {
        let rel = s["rel"].as_f64().unwrap();
        assert!(rel <= 1e-4, "{s}");
        assert_eq!(s["tolerance"].as_f64().unwrap() as f32, 1e-4);
        assert!(!s["shape"].as_array().unwrap().is_empty());
    }
    // The table form says the same.
    let o = verify_tiny(&f, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("candidate: "), "{out}");
    assert!(out.contains("action_tokens"), "{out}");
    assert!(out.contains("PASS"), "{out}");
}

#[test]
fn verify_fails_with_exit_1_on_an_impossible_tolerance() {
    if !have_gpu("verify_fails_with_exit_1_on_an_impossible_tolerance") {
        return;
    }
    let f = tiny_files();
    // Two executors summing in different orders never agree to the last bit
    // everywhere: tolerance 0 must fail, on real numbers.
    let o = verify_tiny(&f, &["--tolerance", "0"]);
    let out = stdout(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{}", stderr(&o));
    assert!(out.contains("NO"), "{out}");
    let worst = out
        .lines()
        .find(|l| l.contains("worst element"))
        .unwrap_or_else(|| panic!("no worst-element line in {out}"));
    // "... reference A candidate B ...": two different values.
    let words: Vec<&str> = worst.split_whitespace().collect();
    let after = |key: &str| {
        let i = words.iter().position(|w| *w == key).unwrap();
        words[i + 1].parse::<f32>().unwrap()
    };
    assert_ne!(after("reference"), after("candidate"), "{worst}");
    let o = verify_tiny(&f, &["--tolerance", "1e-30", "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["pass"], false);
}

#[test]
fn verify_without_a_usable_gpu_is_a_clear_error() {
    let f = tiny_files();
    let o = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["verify", "--checkpoint", &f.checkpoint])
        .env("AUTOGRASP_LOG", "warn")
        .env("AUTOGRASP_ADAPTER", "no-such-adapter-anywhere")
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.starts_with("error: verify needs a usable GPU adapter"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn verify_rejects_a_negative_tolerance() {
    let o = autograsp(&["verify", "--tolerance=-1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--tolerance"), "{}", stderr(&o));
}

/// One `demo --record` run of the tiny model on the CPU, shared by the
/// report and replay tests.
fn demo_recording() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("trial");
        let case = FixtureCase::load("tiny");
        let o = autograsp(&[
            "demo",
            "--checkpoint",
            case.checkpoint.to_str().unwrap(),
            "--device",
            "cpu",
            "--duration",
            "2",
            "--record",
            dir.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "demo: {}", stderr(&o));
        (tmp, dir)
    })
    .1
}

fn copy_recording(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.join("frames")).unwrap();
    for name in ["meta.json", "steps.jsonl"] {
        std::fs::copy(from.join(name), to.join(name)).unwrap();
    }
    for e in std::fs::read_dir(from.join("frames")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join("frames").join(e.file_name())).unwrap();
    }
}

/// Decode a report and check its size and that it holds a picture.
fn check_png(path: &Path) -> image::RgbImage {
    let img = image::open(path).expect("the report decodes").to_rgb8();
    assert_eq!(img.dimensions(), (1800, 1750));
    let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    let total = (img.width() * img.height()) as usize;
    assert!(
        non_white * 50 > total,
        "only {non_white} of {total} pixels drawn"
    );
    let mut colors: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    colors.sort_unstable();
    colors.dedup();
    assert!(colors.len() > 200, "{} colours: blank-ish", colors.len());
    img
}

#[test]
fn report_of_a_demo_recording_is_a_picture() {
    let dir = demo_recording();
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().join("report.png");
    let o = autograsp(&[
        "report",
        dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("6 moments"), "{}", stdout(&o));
    let img = check_png(&out);
    // The wrist frames are blitted into the first grid row: the synthetic
    // scene's colours appear there, not just axes and lines.
    let frame_row = (130..290)
        .flat_map(|y| (0..1800).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            let p = img.get_pixel(x, y).0;
            p[0].abs_diff(p[1]) > 20 || p[1].abs_diff(p[2]) > 20
        })
        .count();
    assert!(
        frame_row > 10_000,
        "{frame_row} coloured pixels in the frame row"
    );
    // An existing file is not overwritten.
    let o = autograsp(&[
        "report",
        dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("must not exist yet"), "{}", stderr(&o));
    // Moments at chosen steps.
    let out2 = out_dir.path().join("at.png");
    let o = autograsp(&[
        "report",
        dir.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--at",
        "5,20,40,50",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("4 moments"), "{}", stdout(&o));
    check_png(&out2);
}

#[test]
fn report_of_a_truncated_recording_still_draws() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("crashed");
    copy_recording(demo_recording(), &dir);
    // A crash: the last line cut in the middle, a line of garbage, a few
    // frames missing, and no meta.json.
    let steps = std::fs::read_to_string(dir.join("steps.jsonl")).unwrap();
    let lines: Vec<&str> = steps.lines().collect();
    assert!(lines.len() > 20, "{} steps recorded", lines.len());
    let mut text: String = lines[..lines.len() - 1]
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 7)
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    text.push_str("{\"step\": oops\n");
    text.push_str(&lines[lines.len() - 1][..lines[lines.len() - 1].len() / 2]);
    std::fs::write(dir.join("steps.jsonl"), text).unwrap();
    std::fs::remove_file(dir.join("meta.json")).unwrap();
    for s in [3, 10, 11] {
        std::fs::remove_file(dir.join(format!("frames/{s:06}.png"))).unwrap();
    }
    let out = tmp.path().join("report.png");
    let o = autograsp(&[
        "report",
        dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--at",
        "3,10,25,30",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_png(&out);
}

#[test]
fn report_without_steps_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("r.png");
    let o = autograsp(&[
        "report",
        tmp.path().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("steps.jsonl"), "{}", stderr(&o));
}

fn replay_json(dir: &Path, checkpoint: &str) -> (Output, serde_json::Value) {
    let o = autograsp(&[
        "replay",
        dir.to_str().unwrap(),
        "--checkpoint",
        checkpoint,
        "--device",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = serde_json::from_str(stdout(&o).trim()).expect("one JSON object");
    (o, v)
}

#[test]
fn replay_of_a_cpu_recording_on_the_cpu_agrees() {
    let dir = demo_recording();
    let case = FixtureCase::load("tiny");
    let (o, v) = replay_json(dir, case.checkpoint.to_str().unwrap());
    let lines = std::fs::read_to_string(dir.join("steps.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(v["steps"].as_u64().unwrap() as usize, lines);
    let recorded_chunks = std::fs::read_to_string(dir.join("steps.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| l.contains("\"from_step\""))
        .count();
    assert!(recorded_chunks > 10, "{recorded_chunks} chunks recorded");
    assert_eq!(v["chunks"].as_u64().unwrap() as usize, recorded_chunks);
    let diff = v["max_abs_diff_deg"].as_f64().unwrap();
    assert!(diff <= 1e-3, "replay differs by {diff} degrees");
    assert!(v["worst_step"].is_u64());
    assert_eq!(v["checkpoint_matches"], true);
    assert!(!stderr(&o).contains("WARN"), "{}", stderr(&o));
}

#[test]
fn replay_with_another_checkpoint_warns_and_differs() {
    let tmp = tempfile::tempdir().unwrap();
    let other = tmp.path().join("other.safetensors");
    let o = autograsp(&[
        "init",
        "--config",
        "tiny",
        "--seed",
        "77",
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (o, v) = replay_json(demo_recording(), other.to_str().unwrap());
    let err = stderr(&o);
    assert!(
        err.contains("is not the checkpoint this recording was made with"),
        "{err}"
    );
    assert_eq!(v["checkpoint_matches"], false);
    assert!(v["max_abs_diff_deg"].as_f64().unwrap() > 1e-3, "{v}");
}

#[test]
fn replay_of_a_recording_without_its_inputs_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("old");
    copy_recording(demo_recording(), &dir);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let mut meta = meta.as_object().unwrap().clone();
    meta.remove("latent");
    std::fs::write(dir.join("meta.json"), serde_json::to_string(&meta).unwrap()).unwrap();
    let case = FixtureCase::load("tiny");
    let o = autograsp(&[
        "replay",
        dir.to_str().unwrap(),
        "--checkpoint",
        case.checkpoint.to_str().unwrap(),
        "--device",
        "cpu",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("meta.json: no `latent`"), "{err}");
}

/// `bench --compare cpu,gpu --json` on the tiny model: one usual bench
/// object per executor, in the order asked.
fn bench_compare_json() -> Vec<serde_json::Value> {
    let o = autograsp(&[
        "bench",
        "--config",
        "tiny",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--compare",
        "cpu,gpu",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("one JSON object");
    assert_eq!(v.as_object().unwrap().len(), 1, "{v}");
    v["compare"].as_array().expect("a compare array").clone()
}

#[test]
fn bench_compare_runs_both_executors_side_by_side() {
    if !have_gpu("bench_compare_runs_both_executors_side_by_side") {
        return;
    }
    let list = bench_compare_json();
    assert_eq!(list.len(), 2, "{list:?}");
    let (cpu, gpu) = (&list[0], &list[1]);
    assert!(cpu["device"].as_str().unwrap().starts_with("cpu"), "{cpu}");
    assert!(!gpu["device"].as_str().unwrap().starts_with("cpu"), "{gpu}");
    for e in &list {
        assert_eq!(e["steps"], 2, "{e}");
        let (min, med, max) = (
            e["min_ms"].as_f64().unwrap(),
            e["median_ms"].as_f64().unwrap(),
            e["max_ms"].as_f64().unwrap(),
        );
        assert!(0.0 < min && min <= med && med <= max, "{e}");
        assert!(e["gflops"]["step"].as_f64().unwrap() > 0.0, "{e}");
    }
    // The same model: the same work on both sides.
    assert_eq!(cpu["work_gflop"], gpu["work_gflop"]);
    // The GPU side counts its launches; the CPU has none to count.
    assert!(gpu["dispatches"].as_u64().unwrap() >= 1, "{gpu}");
    assert!(cpu.get("dispatches").is_none(), "{cpu}");
    // Each entry is the usual `bench --json` object, not a second format.
    let o = autograsp(&[
        "bench", "--device", "cpu", "--config", "tiny", "--steps", "1", "--warmup", "0", "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let single: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let keys = |v: &serde_json::Value| {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(keys(cpu), keys(&single));

    // The table names both devices and gives their ratio.
    let o = autograsp(&[
        "bench",
        "--config",
        "tiny",
        "--steps",
        "2",
        "--warmup",
        "0",
        "--compare",
        "cpu,gpu",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    let header = out.lines().nth(1).unwrap_or("");
    assert!(
        header.contains(cpu["device"].as_str().unwrap())
            && header.contains(gpu["device"].as_str().unwrap()),
        "{out}"
    );
    for row in ["median ms", "min ms", "max ms", "GFLOP/s", "dispatches"] {
        assert!(
            out.lines().any(|l| l.starts_with(row)),
            "no {row} row: {out}"
        );
    }
    let ratio = out
        .lines()
        .find(|l| l.starts_with("ratio:"))
        .unwrap_or_else(|| panic!("no ratio line in {out}"));
    assert!(ratio.contains("faster than"), "{ratio}");
}

#[test]
fn bench_compare_without_a_usable_gpu_is_a_clear_error() {
    let o = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["bench", "--config", "tiny", "--compare", "cpu,gpu"])
        .env("AUTOGRASP_LOG", "warn")
        .env("AUTOGRASP_ADAPTER", "no-such-adapter-anywhere")
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.starts_with("error: bench --compare needs a usable GPU adapter"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(stdout(&o).is_empty(), "nothing timed: {}", stdout(&o));
    // One executor, or the same twice, is not a comparison.
    for list in ["cpu", "gpu,gpu"] {
        let o = autograsp(&["bench", "--config", "tiny", "--compare", list]);
        assert_eq!(o.status.code(), Some(2), "{list}");
        assert!(stderr(&o).contains("--compare"), "{}", stderr(&o));
    }
}

#[test]
fn bench_per_kernel_json_lists_every_kernel() {
    let Some(ctx) = gpu_support::context("bench_per_kernel_json_lists_every_kernel") else {
        return;
    };
    let timestamps = ctx
        .adapter()
        .features
        .contains(autograsp_engine::gpu::wgpu::Features::TIMESTAMP_QUERY);
    drop(ctx);
    let o = autograsp(&[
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
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("one JSON object");
    // The usual bench object, with the kernels beside its keys.
    assert!(v["median_ms"].as_f64().is_some_and(|t| t > 0.0), "{v}");
    let dispatches = v["dispatches"].as_u64().expect("dispatches");
    if !timestamps {
        assert!(v["kernels"].is_null(), "{v}");
        eprintln!("SKIPPED the kernels checks: the adapter has no TIMESTAMP_QUERY");
        return;
    }
    let kernels = v["kernels"].as_array().expect("a kernels array");
    assert!(!kernels.is_empty(), "{v}");
    let mut names: Vec<&str> = Vec::new();
    let mut launches = 0;
    for k in kernels {
        let name = k["name"].as_str().unwrap();
        assert!(!name.is_empty() && !names.contains(&name), "{k}");
        names.push(name);
        let n = k["launches"].as_u64().unwrap();
        assert!(n >= 1, "{k}");
        launches += n;
        // serde_json writes a non-finite number as null: as_f64 is None.
        let num = |key: &str| {
            let x = k[key].as_f64().unwrap_or_else(|| panic!("{key} in {k}"));
            assert!(x.is_finite() && x >= 0.0, "{key} in {k}");
            x
        };
        let (ms, flops, bytes) = (num("gpu_ms"), num("flops"), num("bytes"));
        let (gflops, gbps) = (num("gflops"), num("gbps"));
        if ms > 0.0 {
            let rate = |x: f64| x / (ms * 1e6);
            assert!(
                (gflops - rate(flops)).abs() <= 1e-9 * rate(flops).max(1.0),
                "{k}"
            );
            assert!(
                (gbps - rate(bytes)).abs() <= 1e-9 * rate(bytes).max(1.0),
                "{k}"
            );
        }
        assert!(bytes > 0.0, "every launch moves data: {k}");
    }
    assert_eq!(launches, dispatches, "{v}");
    assert!(
        names.contains(&"conv2d") && names.contains(&"gemm"),
        "{names:?}"
    );
    // The convolutions are most of the model's work.
    let conv = kernels.iter().find(|k| k["name"] == "conv2d").unwrap();
    assert!(conv["flops"].as_f64().unwrap() > 0.0, "{conv}");
}
