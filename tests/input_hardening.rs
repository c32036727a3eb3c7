//! Inputs the command line refuses up front (issue 18, item 4): files that
//! are not regular files (a FIFO cannot hang a command), recordings of an
//! unknown version, unbounded `--warmup`, and error lines that stay one
//! line whatever a path or a tensor key holds.

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::FixtureCase;

/// Run autograsp with `args`; a run that has not ended after 60 s (a FIFO
/// that blocks) is killed and fails the test.
fn autograsp(args: &[&std::ffi::OsStr]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(args)
        .env("AUTOGRASP_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("autograsp runs");
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("autograsp {args:?} hung for 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn run(args: &[&str]) -> Output {
    let args: Vec<&std::ffi::OsStr> = args.iter().map(std::ffi::OsStr::new).collect();
    autograsp(&args)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Exit 2 and exactly one stderr line, holding each of `parts`, with no
/// raw control character; returns the line.
fn one_error_line(o: &Output, parts: &[&str]) -> String {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {err:?}");
    assert!(lines[0].starts_with("error: "), "{err:?}");
    assert!(
        !err.trim_end_matches('\n').chars().any(char::is_control),
        "no raw control character: {err:?}"
    );
    for p in parts {
        assert!(err.contains(p), "{err:?} lacks {p:?}");
    }
    err
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_fifo_is_refused_by_every_reader_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("pipe");
    mkfifo(&fifo);
    let case = FixtureCase::load("tiny");
    let ckpt = s(&case.checkpoint);
    let png = common::fixtures_dir().join("tiny/frame.png");
    let proprio = dir.path().join("p.csv");
    std::fs::write(&proprio, "0\n").unwrap();
    let want = "is a named pipe (FIFO), not a regular file";
    one_error_line(&run(&["inspect", s(&fifo)]), &["pipe", "checkpoint", want]);
    one_error_line(
        &run(&[
            "bench",
            "--device",
            "cpu",
            "--checkpoint",
            s(&fifo),
            "--steps",
            "1",
        ]),
        &[want],
    );
    for (image, proprio) in [(s(&fifo), s(&proprio)), (s(&png), s(&fifo))] {
        one_error_line(
            &run(&[
                "infer",
                "--checkpoint",
                ckpt,
                "--image",
                image,
                "--proprio",
                proprio,
                "--device",
                "cpu",
            ]),
            &[want],
        );
    }
    // A recording whose steps.jsonl is a FIFO, or a link to /dev/zero.
    let rec = dir.path().join("rec");
    std::fs::create_dir(&rec).unwrap();
    mkfifo(&rec.join("steps.jsonl"));
    let out = dir.path().join("r.png");
    one_error_line(
        &run(&["report", s(&rec), "--out", s(&out)]),
        &["steps.jsonl", want],
    );
    one_error_line(
        &run(&["replay", s(&rec), "--checkpoint", ckpt, "--device", "cpu"]),
        &["steps.jsonl", want],
    );
    std::fs::remove_file(rec.join("steps.jsonl")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", rec.join("steps.jsonl")).unwrap();
    one_error_line(
        &run(&["report", s(&rec), "--out", s(&out)]),
        &["steps.jsonl", "is a character device"],
    );
    one_error_line(&run(&["inspect", s(dir.path())]), &["is a directory"]);
    one_error_line(
        &run(&["inspect", "/proc/self/status"]),
        &["/proc pseudo-file"],
    );
}

/// A recording whose meta.json says another version (or format) is
/// refused by `replay` and `report`.
#[test]
fn unknown_recording_versions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    std::fs::create_dir(&rec).unwrap();
    std::fs::write(rec.join("steps.jsonl"), "").unwrap();
    let case = FixtureCase::load("tiny");
    let out = dir.path().join("r.png");
    for (meta, want) in [
        (
            r#"{"format": "autograsp-recording", "version": 2}"#,
            "recording version 2 is not supported (this autograsp reads version 1)",
        ),
        (
            r#"{"version": "1"}"#,
            "recording version \"1\" is not supported",
        ),
        (
            r#"{"format": "other", "version": 1}"#,
            "format \"other\" is not a recording",
        ),
    ] {
        std::fs::write(rec.join("meta.json"), meta).unwrap();
        one_error_line(
            &run(&["report", s(&rec), "--out", s(&out)]),
            &["meta.json", want],
        );
        one_error_line(
            &run(&[
                "replay",
                s(&rec),
                "--checkpoint",
                s(&case.checkpoint),
                "--device",
                "cpu",
            ]),
            &["meta.json", want],
        );
    }
}

#[test]
fn bench_warmup_is_bounded() {
    for (flag, value) in [
        ("--warmup", "4294967295"),
        ("--warmup", "10001"),
        ("--steps", "18446744073709551615"),
    ] {
        one_error_line(
            &run(&["bench", "--device", "cpu", "--config", "tiny", flag, value]),
            &[flag, value, "out of range"],
        );
    }
}

/// A newline or an escape sequence in a path, or in a tensor key, is
/// escaped: the error stays one line and no raw control byte reaches the
/// terminal.
#[test]
fn error_lines_escape_control_characters() {
    let dir = tempfile::tempdir().unwrap();
    let evil = dir.path().join("a\nerror: forged\x1b[2J.safetensors");
    std::fs::write(&evil, b"not a checkpoint").unwrap();
    let o = autograsp(&[std::ffi::OsStr::new("inspect"), evil.as_os_str()]);
    one_error_line(&o, &["a\\nerror: forged\\x1b[2J.safetensors"]);

    // A tensor key holding a newline and an escape.
    let case = FixtureCase::load("tiny");
    let bytes = std::fs::read(&case.checkpoint).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st.tensors();
    let one = [0u8; 4];
    views.push((
        "evil\nerror: forged\x1b]0;title\x07".to_string(),
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &one).unwrap(),
    ));
    let path = dir.path().join("key.safetensors");
    std::fs::write(
        &path,
        safetensors::serialize(views, meta.metadata().clone()).unwrap(),
    )
    .unwrap();
    one_error_line(
        &run(&["inspect", s(&path)]),
        &["evil\\nerror: forged\\x1b]0;title\\x07", "unknown tensor"],
    );
}

/// A missing required argument is named in the usage line.
#[test]
fn a_missing_required_argument_is_named() {
    let o = run(&["infer", "--image", "x.png", "--proprio", "p.csv"]);
    one_error_line(&o, &["required", "--checkpoint", "(see --help)"]);
    let o = run(&["replay", "somewhere"]);
    one_error_line(&o, &["--checkpoint"]);
}
