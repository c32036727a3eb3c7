//! Scheduling of the loop's threads: a real-time policy for the command
//! tick, a raised nice level for inference, and locked memory.
//!
//! On a shared host the tick must get the CPU when its time comes, whatever
//! else runs: [`RealTime::enter`] puts the calling thread under
//! `SCHED_FIFO` for the length of the run (and restores its policy when
//! dropped). The tick sleeps between steps and does bounded work, so it can
//! never starve the host. Where the host refuses (no `CAP_SYS_NICE` and no
//! `RLIMIT_RTPRIO` allowance), the run goes on at normal priority with one
//! warning that says how to allow it.

use std::io;

/// The tick thread's scheduling for a run; restores the previous policy
/// when dropped.
#[derive(Debug)]
pub struct RealTime {
    restore: Option<(libc::c_int, libc::sched_param)>,
    /// What the tick runs under, for the status and the summary.
    pub description: String,
}

impl RealTime {
    /// Puts the calling thread under `SCHED_FIFO` at `priority` (1–99); 0
    /// leaves it as it is. A refusal is logged once (with how to allow it)
    /// and the thread keeps its policy.
    pub fn enter(priority: i32) -> RealTime {
        if priority <= 0 {
            return RealTime {
                restore: None,
                description: "normal (real-time priority off)".into(),
            };
        }
        // SAFETY: pthread_self is always valid; the out-pointers are live
        // locals.
        let (policy, param) = unsafe {
            let mut policy = 0;
            let mut param: libc::sched_param = std::mem::zeroed();
            libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param);
            (policy, param)
        };
        let want = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: as above.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &want) };
        if rc == 0 {
            tracing::debug!(priority, "command tick under SCHED_FIFO");
            RealTime {
                restore: Some((policy, param)),
                description: format!("SCHED_FIFO {priority}"),
            }
        } else {
            let err = io::Error::from_raw_os_error(rc);
            tracing::warn!(
                "real-time priority refused for the command tick (SCHED_FIFO {priority}: {err}); it runs at normal priority. Allow it with `ulimit -r {}` before the run, LimitRTPRIO={} in its systemd unit, or CAP_SYS_NICE; --rt-priority 0 silences this",
                priority + 1,
                priority + 1
            );
            RealTime {
                restore: None,
                description: format!("normal (SCHED_FIFO {priority} refused: {err})"),
            }
        }
    }
}

impl Drop for RealTime {
    fn drop(&mut self) {
        if let Some((policy, param)) = self.restore.take() {
            // SAFETY: restores this thread's own earlier policy.
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), policy, &param) };
        }
    }
}

/// Sets the calling thread's nice level (Linux: per thread). 0 does
/// nothing.
pub fn set_thread_nice(nice: i32) -> io::Result<()> {
    if nice == 0 {
        return Ok(());
    }
    // SAFETY: gettid has no preconditions; setpriority on our own thread.
    let rc = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Makes the calling thread an ordinary one again (`SCHED_OTHER`, nice 0
/// where allowed): for threads started from the real-time tick, which
/// would otherwise inherit its policy.
pub fn normal_thread() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: our own thread; SCHED_OTHER with priority 0 is always valid.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
}

/// Locks the process's memory (`mlockall`, current and future pages), so
/// a page fault cannot stall a tick.
pub fn lock_memory() -> io::Result<()> {
    // SAFETY: no pointers involved.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}
