//! The hand opens on every exit path.
//!
//! A link that can do so hands out an [`EmergencyOpen`]: an independent
//! way to put the open command on the wire (for a serial link, a duplicate
//! of the port's file descriptor and the pre-encoded frame), usable from
//! any thread without the loop's cooperation. While a control loop runs it
//! holds an [`OpenGuard`] over that line:
//!
//! - when the guard is dropped (the loop returned, an error propagated, or
//!   a panic unwound through the loop) it sends the open command;
//! - while it is alive, its line is listed in a process-wide registry, and
//!   [`open_all_hands`] sends the open command on every listed line. A
//!   panic hook or a signal watchdog calls it before the process exits
//!   (`std::process::exit` runs no destructors).
//!
//! Exits that no code sees (SIGKILL, power loss, a kernel crash) cannot be
//! caught: the hand then leaves API control 300 ms after the last frame and
//! holds its position (ABILITY_HAND.md).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, TryLockError};
use std::time::{Duration, Instant};

/// An independent path that commands the hand open.
pub trait EmergencyOpen: Send + Sync {
    /// Sends the open command now; returns whether it was written. Must not
    /// block for long (callers are panic hooks and signal watchdogs).
    fn open_now(&self) -> bool;
}

type Registry = Vec<(u64, Arc<dyn EmergencyOpen>)>;

static ARMED: Mutex<Registry> = Mutex::new(Vec::new());
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Longest time [`open_all_hands`] waits for the registry lock (it is only
/// held to add or remove an entry, so this is never reached in practice;
/// it keeps a hook from hanging if it ever is).
const LOCK_WAIT: Duration = Duration::from_millis(50);

fn with_registry<R>(f: impl FnOnce(&mut Registry) -> R) -> Option<R> {
    let t0 = Instant::now();
    loop {
        match ARMED.try_lock() {
            Ok(mut g) => return Some(f(&mut g)),
            Err(TryLockError::Poisoned(p)) => return Some(f(&mut p.into_inner())),
            Err(TryLockError::WouldBlock) if t0.elapsed() < LOCK_WAIT => {
                std::thread::sleep(Duration::from_millis(1));
            }
            Err(TryLockError::WouldBlock) => return None,
        }
    }
}

/// Commands every hand of a running control loop open, through its
/// emergency line; returns how many lines took the command. For panic
/// hooks and signal watchdogs; safe to call from any thread, any number of
/// times.
pub fn open_all_hands() -> usize {
    let lines: Vec<Arc<dyn EmergencyOpen>> =
        with_registry(|r| r.iter().map(|(_, l)| Arc::clone(l)).collect()).unwrap_or_default();
    lines.iter().filter(|l| l.open_now()).count()
}

/// Number of lines [`open_all_hands`] would command now.
pub fn armed_hands() -> usize {
    with_registry(|r| r.len()).unwrap_or(0)
}

/// Owns the right to command a hand open: dropping it sends the open
/// command on its line; while alive, [`open_all_hands`] reaches it.
pub struct OpenGuard {
    id: u64,
    line: Option<Arc<dyn EmergencyOpen>>,
}

impl std::fmt::Debug for OpenGuard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenGuard")
            .field("id", &self.id)
            .field("armed", &self.line.is_some())
            .finish()
    }
}

impl OpenGuard {
    /// A guard over `line` (`None`: a link without an emergency line; the
    /// guard then does nothing, and the loop's own open at the end is all
    /// there is).
    pub fn arm(line: Option<Arc<dyn EmergencyOpen>>) -> Self {
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        if let Some(l) = &line {
            let l = Arc::clone(l);
            with_registry(|r| r.push((id, l)));
        }
        OpenGuard { id, line }
    }

    /// Whether the guard has a line to command.
    pub fn is_armed(&self) -> bool {
        self.line.is_some()
    }
}

impl Drop for OpenGuard {
    fn drop(&mut self) {
        if let Some(line) = self.line.take() {
            if !line.open_now() {
                tracing::warn!("the guard could not command the hand open");
            }
            let id = self.id;
            with_registry(|r| r.retain(|(i, _)| *i != id));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    struct Counting(AtomicUsize);

    impl EmergencyOpen for Counting {
        fn open_now(&self) -> bool {
            self.0.fetch_add(1, Ordering::SeqCst);
            true
        }
    }

    #[test]
    fn drop_opens_and_registry_reaches_live_guards() {
        let line = Arc::new(Counting(AtomicUsize::new(0)));
        let guard = OpenGuard::arm(Some(line.clone() as Arc<dyn EmergencyOpen>));
        assert!(guard.is_armed());
        assert!(open_all_hands() >= 1);
        assert_eq!(line.0.load(Ordering::SeqCst), 1);
        drop(guard);
        assert_eq!(line.0.load(Ordering::SeqCst), 2, "drop = open");
        let before = line.0.load(Ordering::SeqCst);
        open_all_hands();
        assert_eq!(line.0.load(Ordering::SeqCst), before, "deregistered");
    }

    #[test]
    fn unwinding_through_the_guard_opens() {
        let line = Arc::new(Counting(AtomicUsize::new(0)));
        let l2 = line.clone();
        let r = std::panic::catch_unwind(move || {
            let _g = OpenGuard::arm(Some(l2 as Arc<dyn EmergencyOpen>));
            panic!("boom");
        });
        assert!(r.is_err());
        // ≥ 1: a test running beside this one may call open_all_hands.
        assert!(line.0.load(Ordering::SeqCst) >= 1);
    }
}
