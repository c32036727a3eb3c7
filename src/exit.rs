//! How the process ends: exit codes, the panic hook, the signals, and the
//! dead-man watchdog process of `run`, `demo` and `collect`.
//!
//! | exit code | meaning |
//! |---|---|
//! | 0 | success, also a run stopped by SIGINT, SIGTERM, SIGHUP or SIGQUIT (the hand commanded open) |
//! | 2 | an error (one line on stderr: the error and its causes); a run that had started commanded the hand open |
//! | 3 | the run ended but the hand could NOT be commanded open (the link was lost at the end) |
//! | 4 | the watchdog process acted: the controller was frozen or starved past its heartbeat bound; the watchdog commanded the hand open |
//! | 70 | an internal error (a panic: a bug), one line on stderr; the hand commanded open |
//! | 128 + N | ended by signal N: another terminating signal (SIGUSR1, SIGUSR2, SIGALRM, SIGABRT, SIGXCPU, ...) after the hand was commanded open, or a stop signal that the run did not honour within [`STOP_GRACE`] (the hand was then commanded open from here) |
//!
//! A process that is killed outright (SIGKILL, the OOM killer, SIGSEGV,
//! SIGBUS, an `abort()` on allocation failure) has no exit code of ours:
//! its watchdog process sees it die and commands the hand open.
//!
//! On a panic in any thread the hook commands every running loop's hand
//! open ([`open_all_hands`]), prints `error: internal error: <msg> at
//! file:line` and exits with [`EXIT_INTERNAL`] (`std::process::exit` runs no
//! destructors, so the hook opens the hand itself, first).
//!
//! Job control (SIGTSTP, Ctrl-Z; SIGTTIN, SIGTTOU): the hand is commanded
//! open, the watchdog paused, then the process stops; on SIGCONT the loop
//! resumes from the open hand. SIGXFSZ is ignored, so a write past a file
//! size limit fails (and a recording stops) instead of killing the run.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicPtr, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use autograsp_hand::control::guard::{armed_hands, open_all_hands};
use autograsp_hand::control::{StopFlag, Watchdog, WatchdogConfig, suspend};

/// Exit code of an error.
pub const EXIT_ERROR: u8 = 2;
/// Exit code of a run that ended without the hand commanded open.
pub const EXIT_HAND_NOT_OPENED: u8 = 3;
/// Exit code of a run that the watchdog process ended.
pub const EXIT_WATCHDOG: u8 = 4;
/// Exit code of an internal error (a panic).
pub const EXIT_INTERNAL: i32 = 70;
/// Time a run has to end after a stop signal before the signal thread
/// commands the hand open itself and exits with 128 + the signal number.
pub const STOP_GRACE: Duration = Duration::from_millis(900);

/// The exit-code table, for `--help`.
pub const EXIT_CODES_HELP: &str = "\
Exit codes:
  0        success; also a run stopped by SIGINT, SIGTERM, SIGHUP or SIGQUIT (hand commanded open)
  2        an error, printed as one line on stderr (a started run commanded the hand open)
  3        the run ended but the hand could NOT be commanded open (link lost at the end)
  4        the watchdog acted: the controller froze past its heartbeat bound; it opened the hand
  70       internal error (a bug); the hand was commanded open first
  128+N    ended by signal N (SIGUSR1, SIGALRM, SIGABRT, ...) after the hand was commanded open,
           or a stop signal not honoured within 900 ms (the hand was then opened from outside the loop)
Killed outright (SIGKILL, out of memory, a crash): the watchdog process commands the hand open.
Ctrl-Z (SIGTSTP): the hand is commanded open, then the process stops; it resumes on SIGCONT.";

/// The signals that stop a run cleanly (exit 0).
const CLEAN_STOP_SIGNALS: [(libc::c_int, &str); 4] = [
    (libc::SIGINT, "SIGINT"),
    (libc::SIGTERM, "SIGTERM"),
    (libc::SIGHUP, "SIGHUP"),
    (libc::SIGQUIT, "SIGQUIT"),
];

/// The other catchable signals whose default action ends the process: the
/// run stops with the hand open, then the process exits with 128 + N.
const OTHER_STOP_SIGNALS: [(libc::c_int, &str); 10] = [
    (libc::SIGUSR1, "SIGUSR1"),
    (libc::SIGUSR2, "SIGUSR2"),
    (libc::SIGALRM, "SIGALRM"),
    (libc::SIGABRT, "SIGABRT"),
    (libc::SIGXCPU, "SIGXCPU"),
    (libc::SIGVTALRM, "SIGVTALRM"),
    (libc::SIGPROF, "SIGPROF"),
    (libc::SIGIO, "SIGIO"),
    (libc::SIGPWR, "SIGPWR"),
    (libc::SIGSTKFLT, "SIGSTKFLT"),
];

/// Job-control stops: open the hand, then stop.
const SUSPEND_SIGNALS: [(libc::c_int, &str); 3] = [
    (libc::SIGTSTP, "SIGTSTP"),
    (libc::SIGTTIN, "SIGTTIN"),
    (libc::SIGTTOU, "SIGTTOU"),
];

/// The last stop signal received (0: none); set by the handler, which may
/// do nothing that is not async-signal-safe.
static PENDING: AtomicI32 = AtomicI32::new(0);
/// A job-control stop signal waiting for the signal thread (0: none).
static PENDING_SUSPEND: AtomicI32 = AtomicI32::new(0);
/// The run's stop flag, set straight from the handler so the loop sees it
/// at its next sleep slice even when the signal thread is starved.
static STOP_FLAG: AtomicPtr<AtomicBool> = AtomicPtr::new(std::ptr::null_mut());

extern "C" fn on_signal(sig: libc::c_int) {
    if SUSPEND_SIGNALS.iter().any(|(s, _)| *s == sig) {
        PENDING_SUSPEND.store(sig, Ordering::SeqCst);
        return;
    }
    PENDING.store(sig, Ordering::SeqCst);
    let flag = STOP_FLAG.load(Ordering::SeqCst);
    if !flag.is_null() {
        // SAFETY: the pointer comes from `StopFlag::leak_for_signals`, a
        // reference that lives for the rest of the process.
        unsafe { (*flag).store(true, Ordering::SeqCst) };
    }
}

fn signal_name(sig: libc::c_int) -> &'static str {
    CLEAN_STOP_SIGNALS
        .iter()
        .chain(OTHER_STOP_SIGNALS.iter())
        .chain(SUSPEND_SIGNALS.iter())
        .find(|(s, _)| *s == sig)
        .map_or("signal", |(_, n)| n)
}

/// Whether `sig` ends a run cleanly (exit 0).
fn is_clean_stop(sig: libc::c_int) -> bool {
    CLEAN_STOP_SIGNALS.iter().any(|(s, _)| *s == sig)
}

/// The signal that stopped the run, if it was one whose exit code is
/// 128 + N (not a clean stop): the CLI exits with that code after the run
/// has commanded the hand open.
pub fn unclean_stop_signal() -> Option<libc::c_int> {
    match PENDING.load(Ordering::SeqCst) {
        0 => None,
        s if is_clean_stop(s) => None,
        s => Some(s),
    }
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

/// Hands the hand to the watchdog before a deliberate exit: it ends quietly
/// when the hand was commanded open here (`opened`), and otherwise commands
/// it open once more itself (the process is about to exit).
fn settle_watchdog(opened: bool) {
    if let Some(w) = WATCHDOG.get() {
        if opened {
            w.end();
        } else {
            w.open_now();
        }
    }
}

/// Installs the panic hook described in the module documentation.
pub fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        let opened = open_hands_before_exit();
        settle_watchdog(opened > 0 || armed_hands() == 0);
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

fn install_handler(sig: libc::c_int, name: &str) -> anyhow::Result<()> {
    // SAFETY: a zeroed sigaction is a valid "no flags, empty mask" value;
    // the handler only stores into atomics, which is async-signal-safe.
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
    Ok(())
}

/// Routes every catchable terminating signal to `stop` (the run then
/// commands the hand open and ends), job-control stops through the
/// open-then-stop path, and ignores SIGXFSZ. A signal thread then gives the
/// run [`STOP_GRACE`] to end; if it has not, the thread commands the hand
/// open itself and exits with 128 + the signal number.
pub fn install_stop_signals(stop: StopFlag) -> anyhow::Result<()> {
    STOP_FLAG.store(
        stop.leak_for_signals() as *const AtomicBool as *mut AtomicBool,
        Ordering::SeqCst,
    );
    for (sig, name) in CLEAN_STOP_SIGNALS
        .iter()
        .chain(OTHER_STOP_SIGNALS.iter())
        .chain(SUSPEND_SIGNALS.iter())
    {
        install_handler(*sig, name)?;
    }
    // SAFETY: SIG_IGN is a valid disposition for SIGXFSZ.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || watch(stop))
        .context("starting the signal thread")?;
    Ok(())
}

/// Longest wait for a running loop to open the hand before a job-control
/// stop; past it the hand is opened from here.
const SUSPEND_ACK_WAIT: Duration = Duration::from_millis(200);

/// A job-control stop: the loops open their hands (or this thread does),
/// then the process stops; once continued, the loops resume.
fn suspend_process(sig: libc::c_int) {
    let name = signal_name(sig);
    tracing::warn!("{name} received: the hand is commanded open, then the process stops");
    suspend::request();
    let t0 = Instant::now();
    if armed_hands() > 0 {
        while !suspend::acknowledged() && t0.elapsed() < SUSPEND_ACK_WAIT {
            std::thread::sleep(Duration::from_millis(2));
        }
        if !suspend::acknowledged() {
            open_hands_before_exit();
        }
    }
    // SAFETY: raise has no preconditions; SIGSTOP stops the whole process
    // until SIGCONT.
    unsafe { libc::raise(libc::SIGSTOP) };
    suspend::release();
    tracing::info!("continued after {name}");
}

fn watch(stop: StopFlag) {
    let sig = loop {
        let s = PENDING_SUSPEND.swap(0, Ordering::SeqCst);
        if s != 0 {
            suspend_process(s);
        }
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
    let armed = armed_hands();
    let opened = open_hands_before_exit();
    let mut err = std::io::stderr().lock();
    if armed == 0 {
        // Still starting up (loading the model): no hand was commanded yet.
        let _ = writeln!(
            err,
            "stopped by {name} during start-up, before the hand was commanded"
        );
        let _ = err.flush();
        disarm_watchdog();
        std::process::exit(if is_clean_stop(sig) { 0 } else { 128 + sig });
    }
    let _ = writeln!(
        err,
        "error: {name}: the run did not end within {} ms; hand commanded open on {opened} link(s), exiting",
        STOP_GRACE.as_millis()
    );
    let _ = err.flush();
    settle_watchdog(opened > 0);
    std::process::exit(128 + sig);
}

/// The process's watchdog, once started.
static WATCHDOG: OnceLock<Arc<Watchdog>> = OnceLock::new();

/// Starts the dead-man watchdog process (once per process) and returns
/// it; `rt_priority` is the tick's real-time priority (the watchdog runs
/// one above it, 0: no real-time policy). Call it before the model is
/// loaded: the child keeps a copy-on-write image of the process as it is.
pub fn start_watchdog(rt_priority: i32) -> anyhow::Result<Arc<Watchdog>> {
    if let Some(w) = WATCHDOG.get() {
        return Ok(Arc::clone(w));
    }
    let config = WatchdogConfig {
        rt_priority: if rt_priority > 0 { rt_priority + 1 } else { 0 },
        ..WatchdogConfig::default()
    };
    let w = Arc::new(Watchdog::spawn(config).context("starting the dead-man watchdog")?);
    tracing::info!(
        pid = w.pid(),
        bound_ms = w.config().heartbeat_timeout.as_millis() as u64,
        "dead-man watchdog started"
    );
    Ok(Arc::clone(WATCHDOG.get_or_init(|| w)))
}

/// Ends the watchdog quietly (before a clean exit); it writes nothing.
pub fn disarm_watchdog() {
    if let Some(w) = WATCHDOG.get() {
        w.end();
    }
}

/// An exit with a specific code, carried to `main` as an error: `message`
/// (if any) is printed as one line first.
#[derive(Debug)]
pub struct Exit {
    /// The process exit code.
    pub code: u8,
    /// The line to print on stderr (without a trailing newline).
    pub message: Option<String>,
}

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.message {
            Some(m) => f.write_str(m),
            None => write!(f, "exit code {}", self.code),
        }
    }
}

impl std::error::Error for Exit {}

/// Turns the end of a control run (`run`, `demo`, `collect`) into the exit
/// the table above promises, printing the summary on stdout:
/// - the hand was not commanded open: exit 3 (whatever else happened), and
///   the watchdog is left to try as the process exits;
/// - the watchdog acted: exit 4;
/// - a run stopped by a signal other than a clean stop: 128 + N;
/// - otherwise success, or the run's error (exit 2).
pub fn after_run(
    result: Result<autograsp_hand::control::RunSummary, autograsp_hand::control::ControlError>,
) -> anyhow::Result<()> {
    use autograsp_hand::control::{ControlError, WatchdogError};
    let (summary, error) = match result {
        Ok(s) => (Some(s), None),
        Err(ControlError::Aborted { error, summary }) => (Some(*summary), Some(*error)),
        Err(ControlError::Stopped) => {
            disarm_watchdog();
            return stopped_by_signal();
        }
        Err(e) => (None, Some(e)),
    };
    if let Some(s) = &summary {
        println!("{s}");
        if !s.opened_at_end {
            // One more try from outside the loop, as the process exits.
            settle_watchdog(false);
            return Err(Exit {
                code: EXIT_HAND_NOT_OPENED,
                message: Some(format!(
                    "error: the run ended ({}) without the hand commanded open (link {}); it holds its last position",
                    s.stop_reason,
                    if s.counts.steps_without_link > 0 { "lost" } else { "failed" }
                )),
            }
            .into());
        }
        disarm_watchdog();
    }
    match error {
        Some(ControlError::Watchdog(WatchdogError::Fired)) => Err(Exit {
            code: EXIT_WATCHDOG,
            message: Some(
                "error: the watchdog process commanded the hand open: the controller was frozen or starved past its heartbeat bound"
                    .into(),
            ),
        }
        .into()),
        Some(e) => match &summary {
            Some(s) => Err(ControlError::Aborted {
                error: Box::new(e),
                summary: Box::new(s.clone()),
            }
            .into()),
            None => Err(e.into()),
        },
        None => stopped_by_signal(),
    }
}

/// Success, or 128 + N after a signal that is not a clean stop.
fn stopped_by_signal() -> anyhow::Result<()> {
    match unclean_stop_signal() {
        Some(sig) => Err(Exit {
            code: (128 + sig) as u8,
            message: Some(format!(
                "stopped by {}: the hand was commanded open",
                signal_name(sig)
            )),
        }
        .into()),
        None => Ok(()),
    }
}
