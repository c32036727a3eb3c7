//! `autograsp run` and `autograsp sim-hand` as a user runs them.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use autograsp_hand::protocol::{Command as HandCommand, ReplyVariant};
use autograsp_hand::transport::{HandLink, SerialConfig, SerialLink};

mod common;
use common::{signal, tiny_checkpoint};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_autograsp"));
    c.env("AUTOGRASP_LOG", "warn");
    c
}

#[test]
fn run_closes_the_loop_on_the_simulated_hand() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny.safetensors");
    let out = bin()
        .args(["init", "--config", "tiny", "--out"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rec = dir.path().join("rec");
    let out = bin()
        .args([
            "run",
            "--synthetic",
            "--hand",
            "sim",
            "--device",
            "cpu",
            "--duration",
            "1.5",
        ])
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--record")
        .arg(&rec)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("run ended (duration reached)"), "{stdout}");
    assert!(
        stdout.contains("hand commanded open at the end"),
        "{stdout}"
    );
    let lines = std::fs::read_to_string(rec.join("steps.jsonl")).unwrap();
    assert!(
        lines.lines().count() >= 20,
        "{} steps recorded",
        lines.lines().count()
    );
    assert!(rec.join("meta.json").is_file());
    assert!(rec.join("frames/000000.png").is_file());
}

#[test]
fn run_rejects_bad_arguments() {
    let out = bin()
        .args([
            "run",
            "--checkpoint",
            "/nonexistent.safetensors",
            "--hand",
            "sim",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success(), "needs --frames or --synthetic");
    let out = bin()
        .args([
            "run",
            "--checkpoint",
            "/nonexistent.safetensors",
            "--hand",
            "sim",
            "--synthetic",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nonexistent"));
}

#[test]
fn sim_hand_prints_a_path_that_answers() {
    let mut child = bin()
        .args(["sim-hand", "--object", "60", "--duration", "5"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut path = String::new();
    stdout.read_line(&mut path).unwrap();
    let path = path.trim().to_string();
    assert!(path.starts_with("/dev/"), "{path}");
    let mut link = SerialLink::open(SerialConfig::new(path)).unwrap();
    link.send(&HandCommand::position_deg(&[10.0; 6], ReplyVariant::V1))
        .unwrap();
    let reply = link
        .recv(Duration::from_millis(500))
        .unwrap()
        .expect("a reply");
    assert_eq!(reply.variant(), ReplyVariant::V1);
    drop(link);
    let _ = child.kill();
    let _ = child.wait();
}

/// `autograsp sim-hand` in its own process; its path.
fn spawn_sim_hand() -> (
    std::process::Child,
    BufReader<std::process::ChildStdout>,
    String,
) {
    let mut child = bin()
        .args(["sim-hand", "--object", "60", "--duration", "120"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut path = String::new();
    stdout.read_line(&mut path).unwrap();
    let path = path.trim().to_string();
    assert!(path.starts_with("/dev/"), "{path}");
    (child, stdout, path)
}

/// Stops the simulator and returns what it printed: its last position
/// target (degrees) and how many non-open position commands it received.
fn stop_sim_hand(
    mut child: std::process::Child,
    stdout: BufReader<std::process::ChildStdout>,
) -> (Vec<f32>, u64) {
    signal(&child, libc::SIGTERM);
    let mut target = Vec::new();
    let mut non_open = 0;
    for line in stdout.lines() {
        let line = line.unwrap();
        if let Some(rest) = line.strip_prefix("last position target: [") {
            target = rest
                .trim_end_matches("] deg")
                .split(", ")
                .map(|v| v.parse().unwrap())
                .collect();
        }
        if let Some(n) = line.strip_prefix("non-open position commands: ") {
            non_open = n.parse().unwrap();
        }
    }
    child.wait().unwrap();
    (target, non_open)
}

/// Waits until `run` logs its first status line (the loop is commanding),
/// then keeps draining its stderr on a thread; returns those lines.
fn wait_running(child: &mut std::process::Child) -> std::thread::JoinHandle<Vec<String>> {
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut lines = Vec::new();
        let mut told = false;
        for line in stderr.lines() {
            let line = line.unwrap();
            if !told && line.contains("steps=") {
                let _ = tx.send(());
                told = true;
            }
            lines.push(line);
        }
        lines
    });
    rx.recv_timeout(Duration::from_secs(60))
        .expect("the run reaches its first status line");
    reader
}

fn run_on(path: &str, ckpt: &std::path::Path) -> Command {
    let mut c = bin();
    c.env("AUTOGRASP_LOG", "info")
        .args(["run", "--synthetic", "--device", "cpu", "--hand", path])
        .arg("--checkpoint")
        .arg(ckpt)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

#[test]
fn every_stop_signal_leaves_the_hand_open() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    for (sig, name) in [
        (libc::SIGINT, "SIGINT"),
        (libc::SIGTERM, "SIGTERM"),
        (libc::SIGHUP, "SIGHUP"),
        (libc::SIGQUIT, "SIGQUIT"),
    ] {
        let (sim, sim_out, path) = spawn_sim_hand();
        let mut run = run_on(&path, &ckpt).spawn().unwrap();
        let reader = wait_running(&mut run);
        let t = std::time::Instant::now();
        signal(&run, sig);
        let status = run.wait().unwrap();
        let took = t.elapsed();
        let stderr = reader.join().unwrap();
        let (target, non_open) = stop_sim_hand(sim, sim_out);
        eprintln!("{name}: exit {status:?} {took:?} after the signal");
        assert!(
            status.code() == Some(0) || status.code() == Some(128 + sig),
            "{name}: {status:?}\n{}",
            stderr.join("\n")
        );
        assert!(non_open > 0, "{name}: the run never closed the hand");
        assert_eq!(target, vec![0.0; 6], "{name}: hand left closed");
        assert!(
            stderr.iter().any(|l| l.contains(name)),
            "{name} not reported: {}",
            stderr.join("\n")
        );
    }
}

#[test]
fn a_panic_opens_the_hand_prints_one_line_and_exits_70() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    for place in ["loop", "thread"] {
        let (sim, sim_out, path) = spawn_sim_hand();
        let out = run_on(&path, &ckpt)
            .env("AUTOGRASP_LOG", "error")
            .env("AUTOGRASP_FAULT_PANIC", place)
            .output()
            .unwrap();
        let (target, non_open) = stop_sim_hand(sim, sim_out);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(70), "{place}: {stderr}");
        let lines: Vec<&str> = stderr.lines().collect();
        assert_eq!(lines.len(), 1, "{place}: {stderr}");
        assert!(
            lines[0].starts_with("error: internal error: injected panic")
                && lines[0].contains(" at src/cli/run.rs:"),
            "{place}: {stderr}"
        );
        assert!(non_open > 0, "{place}: the run never closed the hand");
        assert_eq!(target, vec![0.0; 6], "{place}: hand left closed");
    }
}

/// The command fails with exit 2 and one line naming `needle`.
fn assert_one_line_error(args: &[&str], needle: &str) {
    let out = bin().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    assert_eq!(stderr.lines().count(), 1, "{args:?}: {stderr}");
    assert!(
        stderr.starts_with("error: ") && stderr.contains(needle),
        "{args:?}: {stderr}"
    );
}

#[test]
fn out_of_range_options_are_one_line_errors() {
    let run = |extra: &[&str]| {
        let mut v = vec![
            "run",
            "--checkpoint",
            "/nonexistent.safetensors",
            "--hand",
            "sim",
            "--synthetic",
        ];
        v.extend_from_slice(extra);
        v.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (run(&["--hz", "1"]), "hz = 1"),
        (run(&["--hz", "3"]), "hz = 3"),
        (run(&["--hz", "0.01"]), "hz = 0.01"),
        (run(&["--hz", "1e-300"]), "hz"),
        (run(&["--hz", "NaN"]), "hz = NaN"),
        (run(&["--hz", "1000"]), "hz = 1000"),
        (run(&["--duration", "1e20"]), "--duration"),
        (run(&["--duration", "NaN"]), "--duration"),
        (run(&["--duration=-1"]), "--duration"),
        (run(&["--ensemble-m=-0.5"]), "ensemble_m"),
        (run(&["--ensemble-m", "NaN"]), "ensemble_m"),
        (run(&["--sim-object", "NaN"]), "object"),
        (["demo", "--hz", "2"].map(String::from).to_vec(), "hz = 2"),
        (
            ["demo", "--duration", "1e20"].map(String::from).to_vec(),
            "--duration",
        ),
        (
            ["sim-hand", "--drop-replies", "5"]
                .map(String::from)
                .to_vec(),
            "drop_reply_prob = 5",
        ),
        (
            ["sim-hand", "--corrupt-replies", "NaN"]
                .map(String::from)
                .to_vec(),
            "corrupt_reply_prob = NaN",
        ),
        (
            ["sim-hand", "--garbage=-0.1"].map(String::from).to_vec(),
            "garbage_prob",
        ),
        (
            ["sim-hand", "--duration", "inf"].map(String::from).to_vec(),
            "--duration",
        ),
    ];
    for (args, needle) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        assert_one_line_error(&args, needle);
    }
}

#[test]
fn sim_hand_link_never_replaces_what_it_did_not_create() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("precious");
    std::fs::write(&file, b"keep me").unwrap();
    let file_s = file.to_str().unwrap();
    assert_one_line_error(&["sim-hand", "--link", file_s], "refusing to replace");
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
    let link = dir.path().join("foreign-link");
    std::os::unix::fs::symlink(&file, &link).unwrap();
    assert_one_line_error(
        &["sim-hand", "--link", link.to_str().unwrap()],
        "refusing to replace",
    );
    assert_eq!(std::fs::read_link(&link).unwrap(), file);
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
}

#[test]
fn logs_have_no_colour_codes_when_stderr_is_not_a_terminal() {
    let out = bin()
        .env("AUTOGRASP_LOG", "info")
        .args(["sim-hand", "--duration", "0.2"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("simulated hand listening"), "{stderr}");
    assert!(!stderr.contains('\x1b'), "ANSI codes in {stderr:?}");
}

#[test]
fn kill_9_during_recording_leaves_every_line_with_its_frame() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let rec = dir.path().join("rec");
    let mut run = run_on("sim", &ckpt)
        .arg("--record")
        .arg(&rec)
        .spawn()
        .unwrap();
    let reader = wait_running(&mut run);
    std::thread::sleep(Duration::from_millis(300));
    signal(&run, libc::SIGKILL);
    run.wait().unwrap();
    drop(reader.join());
    let text = std::fs::read_to_string(rec.join("steps.jsonl")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.len() >= 10, "{} lines", lines.len());
    for (i, line) in lines.iter().enumerate() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            assert_eq!(i, lines.len() - 1, "only the last line may be cut");
            continue;
        };
        let frame = rec.join(v["frame"].as_str().unwrap());
        image::open(&frame).unwrap_or_else(|e| panic!("{}: {e}", frame.display()));
    }
}

#[test]
fn demo_stops_on_sigterm_with_the_hand_open() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let mut demo = bin()
        .env("AUTOGRASP_LOG", "info")
        .args([
            "demo",
            "--device",
            "cpu",
            "--duration",
            "60",
            "--checkpoint",
        ])
        .arg(&ckpt)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let reader = wait_running(&mut demo);
    signal(&demo, libc::SIGTERM);
    let out = demo.wait_with_output().unwrap();
    let stderr = reader.join().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}\n{}",
        stderr.join("\n")
    );
    assert!(stdout.contains("run ended (interrupted)"), "{stdout}");
    assert!(
        stdout.contains("hand commanded open at the end"),
        "{stdout}"
    );
    let end = stdout
        .lines()
        .find(|l| l.starts_with("hand at the end: positions ["))
        .expect("final hand state");
    let positions: Vec<f32> = end["hand at the end: positions [".len()..]
        .split(']')
        .next()
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(positions.len(), 6);
    // The open command acted (100 ms after it, at the simulator's speed).
    assert!(positions.iter().all(|p| p.abs() < 45.0), "{end}");
}
