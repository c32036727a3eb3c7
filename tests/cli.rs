//! The `autograsp` binary end to end: outputs, JSON shape, and that every
//! error is one line on stderr with exit code 2.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{FixtureCase, Tolerance};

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

/// Assert a clean failure: exit code 2, one `error:` line naming `parts`.
fn assert_fails(o: &Output, parts: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "exit code; stderr: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one error line, got {lines:?}");
    assert!(lines[0].starts_with("error: "), "{}", lines[0]);
    for p in parts {
        assert!(lines[0].contains(p), "{:?} lacks {p:?}", lines[0]);
    }
    assert!(!err.contains("panicked"), "{err}");
}

fn write_proprio(dir: &Path, case: &FixtureCase, rows: usize) -> String {
    let path = dir.join("proprio.csv");
    let text = autograsp_loaders::csv::format_matrix(&case.proprio[..rows * 36], 36);
    std::fs::write(&path, text).unwrap();
    path.to_string_lossy().into_owned()
}

/// `autograsp infer --checkpoint CKPT --image FRAME --proprio PROPRIO --device cpu EXTRA...`.
fn infer_cpu(ckpt: &str, frame: &str, proprio: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "infer",
        "--checkpoint",
        ckpt,
        "--image",
        frame,
        "--proprio",
        proprio,
        "--device",
        "cpu",
    ];
    args.extend_from_slice(extra);
    autograsp(&args)
}

#[test]
fn infer_json_matches_the_fixture() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let proprio = write_proprio(dir.path(), &case, 4);
    let frame = common::fixtures_dir().join("tiny/frame.png");
    let ckpt = case.checkpoint.to_string_lossy().into_owned();
    let frame = frame.to_str().unwrap();
    let o = infer_cpu(&ckpt, frame, &proprio, &["--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert_eq!(
        out.trim().lines().count(),
        1,
        "exactly one JSON object: {out}"
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    let rows = v["actions"].as_array().expect("actions array");
    assert_eq!(rows.len(), 5);
    let got: Vec<f32> = rows
        .iter()
        .flat_map(|r| {
            let r = r.as_array().expect("row");
            assert_eq!(r.len(), 6);
            r.iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    let (_, expected) = case.expected("actions");
    Tolerance::FIXTURE.check("cli infer tiny", &got, &expected);
    assert!(v["device"].as_str().unwrap().starts_with("cpu"));
    assert!(v["elapsed_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(v.as_object().unwrap().len(), 3);

    // The table form prints k rows.
    let o = infer_cpu(&ckpt, frame, &proprio, &[]);
    assert!(o.status.success());
    assert_eq!(
        stdout(&o)
            .lines()
            .filter(|l| l.trim_start().starts_with(char::is_numeric))
            .count(),
        5
    );

    // A sampled latent changes the answer, deterministically.
    let sampled = |seed: &str| {
        stdout(&infer_cpu(
            &ckpt,
            frame,
            &proprio,
            &["--json", "--sample-latent", seed],
        ))
    };
    let a: serde_json::Value = serde_json::from_str(sampled("3").trim()).unwrap();
    let b: serde_json::Value = serde_json::from_str(sampled("3").trim()).unwrap();
    assert_eq!(a["actions"], b["actions"]);
    assert_ne!(a["actions"], v["actions"]);
}

#[test]
fn infer_errors_are_one_line_exit_2() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let frame = common::fixtures_dir().join("tiny/frame.png");
    let frame = frame.to_str().unwrap();
    let ckpt = case.checkpoint.to_string_lossy().into_owned();
    let short = write_proprio(dir.path(), &case, 3);
    assert_fails(
        &infer_cpu(&ckpt, frame, &short, &[]),
        &["proprio.csv", "expected 4 rows"],
    );
    let bogus = dir.path().join("bogus.safetensors");
    std::fs::write(&bogus, b"nope").unwrap();
    assert_fails(
        &autograsp(&[
            "infer",
            "--checkpoint",
            bogus.to_str().unwrap(),
            "--image",
            frame,
            "--proprio",
            &short,
        ]),
        &["bogus.safetensors", "not a safetensors file"],
    );
    let good = write_proprio(dir.path(), &case, 4);
    assert_fails(
        &infer_cpu(&ckpt, "/nonexistent.png", &good, &[]),
        &["/nonexistent.png"],
    );
    let latent = dir.path().join("z.csv");
    std::fs::write(&latent, "1,2,3\n").unwrap();
    assert_fails(
        &infer_cpu(&ckpt, frame, &good, &["--latent", latent.to_str().unwrap()]),
        &["z.csv", "expected 8 columns, found 3"],
    );
}

#[test]
fn init_then_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny16.safetensors");
    let o = autograsp(&[
        "init",
        "--config",
        "tiny",
        "--d-model",
        "48",
        "--dtype",
        "f16",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = autograsp(&["inspect", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    for part in [
        "validation: OK",
        "d_model         48",
        "dt_rank 3",
        "backbone",
        "encoder",
        "decoder",
        "F16 ×",
        "F32 × 4",
        "L1 = 11, L2 = 16",
    ] {
        assert!(
            text.contains(part),
            "inspect output lacks {part:?}:\n{text}"
        );
    }
    // The same seed writes the same file.
    let again = dir.path().join("again.safetensors");
    autograsp(&[
        "init",
        "--config",
        "tiny",
        "--d-model",
        "48",
        "--dtype",
        "f16",
        "--seed",
        "3",
        "--out",
        again.to_str().unwrap(),
    ]);
    let (a, b) = (
        autograsp_loaders::Checkpoint::open(&out).unwrap(),
        autograsp_loaders::Checkpoint::open(&again).unwrap(),
    );
    assert_eq!(a.names(), b.names());
    for name in a.names() {
        assert!(
            a.raw(&name).unwrap().bytes == b.raw(&name).unwrap().bytes,
            "`{name}` differs between runs"
        );
    }
    // A damaged file fails validation with exit code 2.
    let bytes = std::fs::read(&out).unwrap();
    std::fs::write(&out, &bytes[..bytes.len() / 2]).unwrap();
    assert_fails(
        &autograsp(&["inspect", out.to_str().unwrap()]),
        &["tiny16.safetensors", "truncated"],
    );
}

#[test]
fn inspect_reads_the_fixtures() {
    let o = autograsp(&[
        "inspect",
        common::fixtures_dir()
            .join("paper256/checkpoint.safetensors")
            .to_str()
            .unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("validation: OK")
            && text.contains("240×320")
            && text.contains("d_model         256"),
        "{text}"
    );
}

#[test]
fn bench_reports_latency_and_stage_split() {
    let o = autograsp(&[
        "bench", "--device", "cpu", "--config", "tiny", "--steps", "3", "--warmup", "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("median") && text.contains("min") && text.contains("max"),
        "{text}"
    );
    assert!(
        text.contains("backbone") && text.contains("encoder") && text.contains("decoder"),
        "{text}"
    );
    assert_fails(
        &autograsp(&[
            "bench", "--device", "cpu", "--config", "tiny", "--steps", "0",
        ]),
        &["--steps"],
    );
}

/// `AUTOGRASP_CPU_ISA` picks the CPU path's instruction set for every
/// command (the device line names it); an unknown name, or one this CPU
/// cannot run, is a one-line error.
#[test]
fn cpu_isa_comes_from_the_environment() {
    let bench = |isa: &str| {
        Command::new(env!("CARGO_BIN_EXE_autograsp"))
            .args([
                "bench", "--device", "cpu", "--config", "tiny", "--steps", "1",
            ])
            .args(["--warmup", "0"])
            .env("AUTOGRASP_LOG", "warn")
            .env("AUTOGRASP_CPU_ISA", isa)
            .output()
            .expect("autograsp runs")
    };
    for isa in autograsp_engine::ops::isa::Isa::available() {
        let o = bench(isa.name());
        assert!(o.status.success(), "{isa:?}: {}", stderr(&o));
        assert!(
            stdout(&o).contains(&format!("threads, {})", isa.name())),
            "{isa:?}: {}",
            stdout(&o)
        );
    }
    assert_fails(&bench("sse9"), &["AUTOGRASP_CPU_ISA", "sse9", "avx512"]);
    let all = ["amx", "avx512", "avx2", "portable"];
    let available: Vec<&str> = autograsp_engine::ops::isa::Isa::available()
        .into_iter()
        .map(|i| i.name())
        .collect();
    if let Some(missing) = all.iter().find(|n| !available.contains(n)) {
        assert_fails(&bench(missing), &["cpu_isa", missing]);
    }
}

#[test]
fn usage_errors_exit_2() {
    let o = autograsp(&["infer", "--checkpoint"]);
    assert_fails(&o, &["--checkpoint", "--help"]);
    let o = autograsp(&["bench", "--steps", "100000000000000000000"]);
    assert_fails(&o, &["--steps"]);
    let o = autograsp(&["no-such-command"]);
    assert_fails(&o, &["no-such-command"]);
    let o = autograsp(&["--help"]);
    assert!(o.status.success());
    for cmd in ["infer", "inspect", "init", "bench", "demo"] {
        assert!(stdout(&o).contains(cmd), "--help lists {cmd}");
    }
}

#[test]
fn auto_device_skips_a_software_adapter_unless_named() {
    let adapters = autograsp_engine::gpu::list_adapters();
    let Some(best) = adapters
        .iter()
        .filter(|a| a.compute)
        .min_by_key(|a| a.rank())
    else {
        assert!(
            std::env::var("AUTOGRASP_REQUIRE_GPU").as_deref() != Ok("1"),
            "no GPU adapter but AUTOGRASP_REQUIRE_GPU=1"
        );
        println!("SKIPPED: no GPU adapter");
        return;
    };
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let proprio = write_proprio(dir.path(), &case, 4);
    let frame = common::fixtures_dir().join("tiny/frame.png");
    let ckpt = case.checkpoint.to_string_lossy().into_owned();
    let run = |adapter: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_autograsp"));
        cmd.args([
            "infer",
            "--checkpoint",
            &ckpt,
            "--image",
            frame.to_str().unwrap(),
            "--proprio",
            &proprio,
            "--json",
        ])
        .env("AUTOGRASP_LOG", "warn")
        .env_remove("AUTOGRASP_ADAPTER");
        if let Some(a) = adapter {
            cmd.env("AUTOGRASP_ADAPTER", a);
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        (v["device"].as_str().unwrap().to_string(), stderr(&o))
    };
    let (device, log) = run(None);
    if best.device_type == autograsp_engine::gpu::wgpu::DeviceType::Cpu {
        assert!(device.starts_with("cpu"), "auto took {device}");
        assert!(
            log.contains("software renderer"),
            "the fallback reason is logged: {log}"
        );
        let (named, _) = run(Some(&best.name));
        assert!(
            named.contains(&best.name),
            "AUTOGRASP_ADAPTER={} gave {named}",
            best.name
        );
    } else {
        assert!(
            device.contains(&best.name),
            "auto should take {} but took {device}",
            best.name
        );
    }
}

/// `init --out` never replaces a file or writes through a symbolic link
/// (dangling or not): the target keeps its bytes and the error says why.
#[test]
fn init_never_writes_over_a_file_or_through_a_link() {
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, b"keep me").unwrap();
    let link = dir.path().join("link.safetensors");
    std::os::unix::fs::symlink(&victim, &link).unwrap();
    let dangling = dir.path().join("dangling.safetensors");
    std::os::unix::fs::symlink(dir.path().join("nowhere"), &dangling).unwrap();
    for out in [&victim, &link, &dangling] {
        let o = autograsp(&["init", "--config", "tiny", "--out", out.to_str().unwrap()]);
        assert_fails(&o, &["already exists"]);
    }
    assert_eq!(std::fs::read(&victim).unwrap(), b"keep me");
    assert!(
        !dir.path().join("nowhere").exists(),
        "nothing created through the dangling link"
    );
}
