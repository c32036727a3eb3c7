//! The hand opens however `autograsp run` ends or freezes, measured at a
//! separate `autograsp sim-hand` process that timestamps every position
//! command it receives (`--log`): SIGKILL and SIGSTOP (the dead-man
//! watchdog process), the other terminating signals, Ctrl-Z, an allocation
//! failure, a file-size limit, and a lost link (exit 3).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

mod common;
use common::{signal, tiny_checkpoint};

/// The bound the issue sets: the hand is commanded open within 300 ms.
const OPEN_WITHIN_US: u64 = 300_000;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_autograsp"));
    c.env("AUTOGRASP_LOG", "info");
    c
}

fn now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

/// A simulated hand in its own process, logging what it receives.
struct Hand {
    child: Child,
    path: String,
    log: PathBuf,
}

impl Hand {
    fn spawn(dir: &Path, name: &str) -> Hand {
        let log = dir.join(format!("{name}.log"));
        let mut child = bin()
            .env("AUTOGRASP_LOG", "warn")
            .args(["sim-hand", "--object", "60", "--duration", "120", "--log"])
            .arg(&log)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut path = String::new();
        stdout.read_line(&mut path).unwrap();
        let path = path.trim().to_string();
        assert!(path.starts_with("/dev/"), "{path}");
        Hand { child, path, log }
    }

    /// Every logged command: (µs since the epoch, 6 targets in degrees).
    fn commands(&self) -> Vec<(u64, Vec<f32>)> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| {
                let mut it = l.split_whitespace();
                let t = it.next()?.parse().ok()?;
                let v: Vec<f32> = it.filter_map(|x| x.parse().ok()).collect();
                (v.len() == 6).then_some((t, v))
            })
            .collect()
    }
}

impl Drop for Hand {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn is_open(v: &[f32]) -> bool {
    v.iter().all(|x| x.abs() < 0.01)
}

/// `autograsp run` on `hand` with the tiny model and the synthetic scene.
fn run_on(hand: &Hand, ckpt: &Path) -> Command {
    let mut c = bin();
    c.args([
        "run",
        "--synthetic",
        "--device",
        "cpu",
        "--hand",
        &hand.path,
    ])
    .arg("--checkpoint")
    .arg(ckpt)
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    c
}

/// Drains the run's stderr on a thread; returns once the loop commands the
/// hand and the simulator has received a gripping (non-open) command.
fn wait_gripping(run: &mut Child, hand: &Hand) -> std::thread::JoinHandle<Vec<String>> {
    let stderr = BufReader::new(run.stderr.take().unwrap());
    let reader = std::thread::spawn(move || stderr.lines().map_while(Result::ok).collect());
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(60) {
        if hand
            .commands()
            .iter()
            .rev()
            .take(3)
            .any(|(_, v)| !is_open(v))
        {
            return reader;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("the run never gripped");
}

/// The first open command at or after `t_us`, and whether a gripping
/// command came after it.
fn open_after(cmds: &[(u64, Vec<f32>)], t_us: u64) -> (Option<u64>, bool) {
    let first = cmds
        .iter()
        .find(|(t, v)| *t >= t_us && is_open(v))
        .map(|(t, _)| *t);
    let grip_after = first.is_some_and(|f| cmds.iter().any(|(t, v)| *t > f && !is_open(v)));
    (first, grip_after)
}

#[test]
fn sigkill_mid_grip_the_watchdog_opens_the_hand_within_300_ms() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let hand = Hand::spawn(dir.path(), "kill");
    let mut run = run_on(&hand, &ckpt).spawn().unwrap();
    let reader = wait_gripping(&mut run, &hand);
    let t_kill = now_us();
    signal(&run, libc::SIGKILL);
    run.wait().unwrap();
    let stderr = reader.join().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    let cmds = hand.commands();
    let (first, grip_after) = open_after(&cmds, t_kill);
    let first = first.unwrap_or_else(|| panic!("never opened: {}", stderr.join("\n")));
    eprintln!("SIGKILL: open command {} µs after the kill", first - t_kill);
    assert!(first - t_kill <= OPEN_WITHIN_US, "{} µs", first - t_kill);
    assert!(!grip_after, "a grip command after the open");
    assert!(
        stderr
            .iter()
            .any(|l| l.contains("watchdog: the controller died")),
        "{}",
        stderr.join("\n")
    );
}

#[test]
fn sigstop_the_watchdog_opens_the_hand_and_the_run_ends_with_exit_4() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let hand = Hand::spawn(dir.path(), "stop");
    let mut run = run_on(&hand, &ckpt).spawn().unwrap();
    let reader = wait_gripping(&mut run, &hand);
    let t_stop = now_us();
    signal(&run, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(800));
    signal(&run, libc::SIGCONT);
    let status = run.wait().unwrap();
    let stderr = reader.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let cmds = hand.commands();
    let last_before = cmds
        .iter()
        .filter(|(t, _)| *t < t_stop)
        .map(|(t, _)| *t)
        .next_back()
        .expect("commands before the stop");
    let (first, grip_after) = open_after(&cmds, t_stop);
    let first = first.expect("opened");
    eprintln!(
        "SIGSTOP: open command {} µs after the last command",
        first - last_before
    );
    assert!(
        first - last_before <= OPEN_WITHIN_US,
        "{} µs",
        first - last_before
    );
    assert!(!grip_after, "the frozen run gripped again after SIGCONT");
    assert_eq!(status.code(), Some(4), "{}", stderr.join("\n"));
    assert!(
        stderr
            .iter()
            .any(|l| l.contains("no heartbeat from the controller")),
        "{}",
        stderr.join("\n")
    );
}

#[test]
fn ctrl_z_opens_the_hand_then_stops_and_sigcont_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let hand = Hand::spawn(dir.path(), "tstp");
    let mut run = run_on(&hand, &ckpt)
        .args(["--duration", "6"])
        .spawn()
        .unwrap();
    let reader = wait_gripping(&mut run, &hand);
    let t_tstp = now_us();
    signal(&run, libc::SIGTSTP);
    std::thread::sleep(Duration::from_millis(600));
    let state = std::fs::read_to_string(format!("/proc/{}/stat", run.id())).unwrap();
    let stopped = state.split_whitespace().nth(2) == Some("T");
    let t_cont = now_us();
    signal(&run, libc::SIGCONT);
    let status = run.wait().unwrap();
    let stderr = reader.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(stopped, "not stopped: {state}");
    let cmds = hand.commands();
    let (first, _) = open_after(&cmds, t_tstp);
    let first = first.expect("opened");
    eprintln!(
        "SIGTSTP: open command {} µs after the signal",
        first - t_tstp
    );
    assert!(first - t_tstp <= OPEN_WITHIN_US);
    assert!(
        !cmds
            .iter()
            .any(|(t, v)| *t > first && *t < t_cont && !is_open(v)),
        "gripped while stopped"
    );
    assert!(cmds.iter().any(|(t, _)| *t > t_cont), "did not resume");
    assert_eq!(status.code(), Some(0), "{}", stderr.join("\n"));
    assert!(
        !stderr.iter().any(|l| l.contains("autograsp watchdog:")),
        "the watchdog acted during a deliberate stop: {}",
        stderr.join("\n")
    );
}

#[test]
fn every_other_terminating_signal_opens_the_hand_and_exits_128_plus_n() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    for (sig, name) in [
        (libc::SIGUSR1, "SIGUSR1"),
        (libc::SIGUSR2, "SIGUSR2"),
        (libc::SIGALRM, "SIGALRM"),
        (libc::SIGABRT, "SIGABRT"),
        (libc::SIGXCPU, "SIGXCPU"),
    ] {
        let hand = Hand::spawn(dir.path(), name);
        let mut run = run_on(&hand, &ckpt).spawn().unwrap();
        let reader = wait_gripping(&mut run, &hand);
        let t = now_us();
        signal(&run, sig);
        let status = run.wait().unwrap();
        let stderr = reader.join().unwrap();
        // What the run wrote last reaches the simulator's log shortly after.
        std::thread::sleep(Duration::from_millis(300));
        let (first, grip_after) = open_after(&hand.commands(), t);
        let first = first.unwrap_or_else(|| panic!("{name}: never opened"));
        eprintln!("{name}: open {} µs after the signal, {status:?}", first - t);
        assert!(first - t <= OPEN_WITHIN_US, "{name}");
        assert!(!grip_after, "{name}");
        assert_eq!(
            status.code(),
            Some(128 + sig),
            "{name}: {}",
            stderr.join("\n")
        );
        assert!(
            stderr
                .iter()
                .any(|l| l == &format!("stopped by {name}: the hand was commanded open")),
            "{name}: {}",
            stderr.join("\n")
        );
    }
}

/// A PNG of `w`×`h` zero pixels (small on disk, large decoded).
fn png(path: &Path, w: u32, h: u32, color: image::ColorType) {
    let bytes = vec![0u8; w as usize * h as usize * color.bytes_per_pixel() as usize];
    image::save_buffer(path, &bytes, w, h, color).unwrap();
}

#[test]
fn an_allocation_failure_on_a_huge_frame_is_a_skipped_frame_and_the_hand_opens() {
    if std::process::Command::new("prlimit")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("SKIPPED: prlimit (util-linux) is not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    // A second of small frames, then one at the documented limit (8192 ×
    // 4096, 16-bit RGBA: 256 MiB decoded).
    for i in 0..30 {
        png(
            &frames.join(format!("{i:03}.png")),
            64,
            64,
            image::ColorType::Rgb8,
        );
    }
    png(
        &frames.join("999.png"),
        8192,
        4096,
        image::ColorType::Rgba16,
    );
    let hand = Hand::spawn(dir.path(), "oom");
    let mut c = Command::new("prlimit");
    c.arg("--as=800000000")
        .arg(env!("CARGO_BIN_EXE_autograsp"))
        .env("AUTOGRASP_LOG", "info")
        .args(["run", "--device", "cpu", "--hand", &hand.path, "--frames"])
        .arg(&frames)
        .arg("--checkpoint")
        .arg(&ckpt)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let out = c.output().unwrap();
    let t_end = now_us();
    std::thread::sleep(Duration::from_millis(600));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let cmds = hand.commands();
    assert!(
        cmds.iter().any(|(_, v)| !is_open(v)),
        "never gripped: {stderr}"
    );
    let last = cmds.last().expect("commands");
    assert!(
        is_open(&last.1),
        "the hand was left at {:?}: {stderr}",
        last.1
    );
    // However the run ended (an error or an abort), the last commands
    // open the hand within the bound of the process's end.
    let last_grip = cmds.iter().rev().find(|(_, v)| !is_open(v)).unwrap().0;
    let first_open = cmds
        .iter()
        .find(|(t, v)| *t > last_grip && is_open(v))
        .unwrap()
        .0;
    eprintln!(
        "allocation failure: {:?}; open {} µs after the last grip command (run ended {} µs before the check)",
        out.status.code(),
        first_open - last_grip,
        now_us() - t_end
    );
    assert!(first_open - last_grip <= OPEN_WITHIN_US, "{stderr}");
    // The frame's buffers are reserved fallibly: the failure is a skipped
    // frame, not an abort, and the run ends normally with the hand open.
    assert!(stderr.contains("cannot allocate"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}

#[test]
fn a_file_size_limit_stops_the_recording_not_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let hand = Hand::spawn(dir.path(), "fsize");
    let rec = dir.path().join("rec");
    let script = format!(
        "ulimit -f 64; exec {} run --synthetic --device cpu --hand {} --checkpoint {} --duration 3 --record {}",
        env!("CARGO_BIN_EXE_autograsp"),
        hand.path,
        ckpt.display(),
        rec.display()
    );
    let out = Command::new("sh")
        .args(["-c", &script])
        .env("AUTOGRASP_LOG", "info")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("hand commanded open at the end"),
        "{stdout}"
    );
    assert!(stdout.contains("run ended (duration reached)"), "{stdout}");
    let errors: u64 = stdout
        .split(" record errors")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("record errors in the summary");
    assert!(errors >= 1, "{stdout}");
}

#[test]
fn a_run_that_cannot_open_the_hand_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let mut hand = Hand::spawn(dir.path(), "lost");
    let mut run = run_on(&hand, &ckpt).spawn().unwrap();
    let reader = wait_gripping(&mut run, &hand);
    // The hand's end of the link goes away for good, then the run stops.
    hand.child.kill().unwrap();
    hand.child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    signal(&run, libc::SIGTERM);
    let out = run.wait_with_output().unwrap();
    let stderr = reader.join().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{stdout}\n{}",
        stderr.join("\n")
    );
    assert!(stdout.contains("hand NOT commanded open"), "{stdout}");
    assert!(
        stderr.iter().any(|l| l.starts_with("error: the run ended")
            && l.contains("without the hand commanded open")),
        "{}",
        stderr.join("\n")
    );
}

#[test]
fn a_stop_signal_while_loading_is_a_clean_stop() {
    // The paper-size random model takes a while to build: the signal
    // comes during the load, before the hand is commanded.
    let demo = bin()
        .args(["demo", "--random", "--device", "cpu", "--duration", "30"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    signal(&demo, libc::SIGTERM);
    let out = demo.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(
        !stderr.lines().any(|l| l.starts_with("error:")),
        "an error line for a clean stop: {stderr}"
    );
    assert!(!stderr.contains("no reply from the hand"), "{stderr}");
}
