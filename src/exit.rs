//! How the process ends: exit codes, the panic hook and the stop signals.
//!
//! | exit code | meaning |
//! |---|---|
//! | 0 | success, also a run stopped by SIGINT, SIGTERM, SIGHUP or SIGQUIT |
//! | 2 | an error (one line on stderr: the error and its causes) |
//! | 70 | an internal error (a panic: a bug), one line on stderr |
//! | 128 + signal | a stop signal arrived and the run did not end within [`STOP_GRACE`]; the hand was commanded open first |
//!
//! On a panic in any thread the hook commands every running loop's hand
//! open ([`open_all_hands`]), prints `error: internal error: <msg> at
//! file:line` and exits with [`EXIT_INTERNAL`] (`std::process::exit` runs no
//! destructors, so the hook opens the hand itself, first).

use std::io::Write;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use autograsp_hand::control::StopFlag;
use autograsp_hand::control::guard::open_all_hands;

/// Exit code of an error.
pub const EXIT_ERROR: u8 = 2;
/// Exit code of an internal error (a panic).
pub const EXIT_INTERNAL: i32 = 70;
/// Time a run has to end after a stop signal before the watchdog commands
/// the hand open itself and exits with 128 + the signal number.
pub const STOP_GRACE: Duration = Duration::from_millis(900);

/// The signals that stop a run.
const STOP_SIGNALS: [(libc::c_int, &str); 4] = [
    (libc::SIGINT, "SIGINT"),
    (libc::SIGTERM, "SIGTERM"),
    (libc::SIGHUP, "SIGHUP"),
    (libc::SIGQUIT, "SIGQUIT"),
];

/// The last stop signal received (0: none); set by the handler, which may
/// do nothing that is not async-signal-safe.
static PENDING: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    PENDING.store(sig, Ordering::SeqCst);
}

fn signal_name(sig: libc::c_int) -> &'static str {
    STOP_SIGNALS
        .iter()
        .find(|(s, _)| *s == sig)
        .map_or("signal", |(_, n)| n)
}

/// Time left to the open command on the wire before the process exits (a
/// closed port may drop what the hand has not read yet).
const OPEN_DRAIN: Duration = Duration::from_millis(50);

/// Commands every running loop's hand open and gives the frames time to
/// reach it; returns how many links took the command.
fn open_hands_before_exit() -> usize {
    let opened = open_all_hands();
    if opened > 0 {
        std::thread::sleep(OPEN_DRAIN);
    }
    opened
}

/// Installs the panic hook described in the module documentation.
pub fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        open_hands_before_exit();
        let payload = info.payload();
        let msg = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".to_string());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let line = format!("error: internal error: {msg}{at}").replace('\n', " ");
        let mut err = std::io::stderr().lock();
        let _ = writeln!(err, "{line}");
        let _ = err.flush();
        std::process::exit(EXIT_INTERNAL);
    }));
}

/// Sets `stop` on SIGINT, SIGTERM, SIGHUP or SIGQUIT. A watchdog thread
/// then gives the run [`STOP_GRACE`] to end; if it has not, the watchdog
/// commands the hand open itself and exits with 128 + the signal number.
pub fn install_stop_signals(stop: StopFlag) -> anyhow::Result<()> {
    for (sig, name) in STOP_SIGNALS {
        // SAFETY: a zeroed sigaction is a valid "no flags, empty mask"
        // value; the handler only stores into an atomic, which is
        // async-signal-safe.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            sa.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error())
                .with_context(|| format!("installing the {name} handler"));
        }
    }
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || watch(stop))
        .context("starting the signal watchdog")?;
    Ok(())
}

fn watch(stop: StopFlag) {
    let sig = loop {
        let s = PENDING.load(Ordering::SeqCst);
        if s != 0 {
            break s;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let name = signal_name(sig);
    tracing::warn!("{name} received: stopping, the hand is commanded open");
    stop.stop();
    let t0 = Instant::now();
    while t0.elapsed() < STOP_GRACE {
        std::thread::sleep(Duration::from_millis(10));
    }
    let opened = open_hands_before_exit();
    let mut err = std::io::stderr().lock();
    let _ = writeln!(
        err,
        "error: {name}: the run did not end within {} ms; hand commanded open on {opened} link(s), exiting",
        STOP_GRACE.as_millis()
    );
    let _ = err.flush();
    std::process::exit(128 + sig);
}
