//! Real time on a shared host, as a user runs it: `--device auto` opens no
//! device it will not use and prints no `error:` line on a headless host,
//! and the scheduling options are checked.

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_autograsp"))
}

#[test]
fn device_auto_without_a_hardware_gpu_opens_no_device_and_prints_no_error() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny.safetensors");
    let out = bin()
        .args(["init", "--config", "tiny", "--out"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(out.status.success());
    let out = bin()
        .env("AUTOGRASP_LOG", "debug")
        // A headless host: no runtime directory (Mesa would print an
        // `error:` line for it).
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("AUTOGRASP_ADAPTER")
        .args([
            "bench",
            "--device",
            "auto",
            "--steps",
            "1",
            "--warmup",
            "0",
            "--checkpoint",
        ])
        .arg(&ckpt)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    if stderr.contains("opened GPU device") && !stderr.contains("running on the CPU") {
        eprintln!("SKIPPED: this host has a hardware GPU, which auto uses");
        return;
    }
    assert!(stderr.contains("running on the CPU"), "{stderr}");
    assert!(
        !stderr.contains("opened GPU device"),
        "a device was opened for nothing: {stderr}"
    );
    for line in stderr.lines() {
        assert!(!line.starts_with("error:"), "an error line: {line}");
    }
}

#[test]
fn scheduling_options_are_range_checked_in_one_line() {
    for (args, needle) in [
        (&["--rt-priority", "99"][..], "--rt-priority"),
        (&["--rt-priority", "-1"][..], "--rt-priority"),
        (&["--inference-nice", "-21"][..], "--inference-nice"),
        (&["--cpu-threads", "0"][..], "--cpu-threads"),
        (&["--baud", "0"][..], "--baud"),
        (&["--baud", "4294967295"][..], "--baud"),
        (&["--hz", "-30"][..], "hz"),
    ] {
        let out = bin()
            .args([
                "run",
                "--synthetic",
                "--hand",
                "sim",
                "--checkpoint",
                "/nonexistent",
            ])
            .args(args)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.starts_with("error:"), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
    }
}

#[test]
fn help_documents_the_exit_codes_and_the_scheduling_options() {
    let out = bin().args(["run", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for needle in [
        "Exit codes:",
        "128+N",
        "watchdog",
        "--rt-priority",
        "--inference-nice",
        "--mlock",
        "--cpu-threads",
        "--cpu-yield",
    ] {
        assert!(help.contains(needle), "{needle} missing from run --help");
    }
}
