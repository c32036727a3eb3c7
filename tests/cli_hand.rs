//! `autograsp run` and `autograsp sim-hand` as a user runs them.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use autograsp_hand::protocol::{Command as HandCommand, ReplyVariant};
use autograsp_hand::transport::{HandLink, SerialConfig, SerialLink};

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
