//! Job-control stops (Ctrl-Z, SIGTSTP/SIGTTIN/SIGTTOU) that open the hand
//! first.
//!
//! The default action of those signals stops the process at once, leaving
//! the hand gripping for as long as it stays stopped. The CLI's signal
//! thread instead [`request`]s a suspension; a running loop sees it within
//! one sleep slice (10 ms), commands the hand open, pauses its watchdog and
//! [`acknowledge`]s; the signal thread then stops the process (SIGSTOP) and,
//! once continued, [`release`]s the loop, which resumes from the open hand
//! on a fresh tick grid. Process-wide, like the signals it serves.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);
static ACKNOWLEDGED: AtomicBool = AtomicBool::new(false);

/// Asks running loops to open the hand and wait: the process is about to
/// stop.
pub fn request() {
    ACKNOWLEDGED.store(false, Ordering::SeqCst);
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Whether a suspension is requested (and not yet released).
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// Called by a loop once its hand is open and it is waiting.
pub fn acknowledge() {
    ACKNOWLEDGED.store(true, Ordering::SeqCst);
}

/// Whether a loop has acknowledged the request.
pub fn acknowledged() -> bool {
    ACKNOWLEDGED.load(Ordering::SeqCst)
}

/// The process was continued: loops resume.
pub fn release() {
    REQUESTED.store(false, Ordering::SeqCst);
    ACKNOWLEDGED.store(false, Ordering::SeqCst);
}
