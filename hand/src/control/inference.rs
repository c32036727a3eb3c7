//! The inference worker: the policy runs on its own thread so that the
//! control loop never waits on it beyond a bounded deadline.
//!
//! The loop submits one job per step into a single-slot mailbox; a job not
//! yet started when the next one arrives is replaced (counted as skipped),
//! so the worker always works on the freshest observation.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use autograsp_engine::{Actions, EngineError, Policy, PolicyInput};
use tracing::debug;

/// Longest wait for a running inference when the worker shuts down.
pub(crate) const SHUTDOWN_WAIT: Duration = Duration::from_millis(200);

/// One observation to run the policy on.
pub(crate) struct Job {
    /// Control step of the observation.
    pub step: u64,
    /// `H×W×3` RGB8 frame.
    pub frame: Arc<Vec<u8>>,
    /// `p×36` proprioception window.
    pub proprio: Vec<f32>,
    /// When the frame was captured.
    pub captured: Instant,
}

/// A finished inference.
pub(crate) struct Done {
    /// Step of the observation it ran on.
    pub step: u64,
    /// The predicted chunk, or the policy's error.
    pub result: Result<Actions, EngineError>,
    /// Time the policy took.
    pub elapsed: Duration,
    /// When the observation's frame was captured.
    pub captured: Instant,
}

#[derive(Default)]
struct Slot {
    job: Option<Job>,
    shutdown: bool,
}

type Mailbox = Arc<(Mutex<Slot>, Condvar)>;

fn lock(m: &Mutex<Slot>) -> MutexGuard<'_, Slot> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Why results can no longer be received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct WorkerGone;

/// Handle to the inference thread.
pub(crate) struct InferenceWorker {
    mailbox: Mailbox,
    results: Receiver<Done>,
    thread: Option<JoinHandle<()>>,
}

impl InferenceWorker {
    /// Moves `policy` onto a new thread; `latent` is passed with every job.
    pub fn spawn(
        mut policy: Box<dyn Policy>,
        latent: Vec<f32>,
        nice: i32,
    ) -> std::io::Result<Self> {
        let mailbox: Mailbox = Arc::new((Mutex::new(Slot::default()), Condvar::new()));
        let (tx, results) = mpsc::channel();
        let mb = Arc::clone(&mailbox);
        let thread = std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || {
                // Started from the real-time tick: not real-time itself.
                super::priority::normal_thread();
                // Above normal priority where allowed, so that the policy
                // keeps acting beside other work (issue: a shared host).
                if let Err(e) = super::priority::set_thread_nice(nice) {
                    tracing::warn!(
                        "inference thread: nice {nice} refused ({e}); it runs at normal priority (allow it with CAP_SYS_NICE, LimitNICE= in a systemd unit, or --inference-nice 0)"
                    );
                }
                loop {
                    let job = {
                        let (m, cv) = &*mb;
                        let mut slot = lock(m);
                        loop {
                            if slot.shutdown {
                                return;
                            }
                            if let Some(job) = slot.job.take() {
                                break job;
                            }
                            slot = cv.wait(slot).unwrap_or_else(|p| p.into_inner());
                        }
                    };
                    let t0 = Instant::now();
                    let input = PolicyInput {
                        frame: &job.frame,
                        proprio: &job.proprio,
                        latent: &latent,
                    };
                    let result = policy.infer(&input);
                    let done = Done {
                        step: job.step,
                        result,
                        elapsed: t0.elapsed(),
                        captured: job.captured,
                    };
                    if tx.send(done).is_err() {
                        return;
                    }
                }
            })?;
        Ok(InferenceWorker {
            mailbox,
            results,
            thread: Some(thread),
        })
    }

    /// Hands `job` to the worker; returns whether a job that had not
    /// started yet was replaced.
    pub fn submit(&self, job: Job) -> bool {
        let (m, cv) = &*self.mailbox;
        let replaced = lock(m).job.replace(job).is_some();
        cv.notify_one();
        replaced
    }

    /// A finished inference, if one is waiting.
    pub fn try_recv(&self) -> Result<Option<Done>, WorkerGone> {
        match self.results.try_recv() {
            Ok(d) => Ok(Some(d)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(WorkerGone),
        }
    }

    /// Waits at most `timeout` for a finished inference.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<Done>, WorkerGone> {
        match self.results.recv_timeout(timeout) {
            Ok(d) => Ok(Some(d)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(WorkerGone),
        }
    }

    /// Asks the thread to stop after its current job and waits for it at
    /// most [`SHUTDOWN_WAIT`]; a job that runs longer is left to finish on
    /// its own (the thread then ends), so a slow policy cannot hold up the
    /// end of a run.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        {
            let (m, cv) = &*self.mailbox;
            let mut slot = lock(m);
            slot.shutdown = true;
            slot.job = None;
            cv.notify_all();
        }
        let deadline = Instant::now() + SHUTDOWN_WAIT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.results.recv_timeout(left) {
                Ok(_) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {
                    debug!("inference still running at shutdown: not waiting for it");
                    self.thread = None;
                    return;
                }
            }
        }
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            debug!("inference thread had panicked");
        }
    }
}

impl Drop for InferenceWorker {
    fn drop(&mut self) {
        self.stop();
    }
}
