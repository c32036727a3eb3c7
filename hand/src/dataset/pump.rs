//! The dataset writer on a thread of its own: the control tick offers
//! each step without waiting ([`DatasetPump::offer_step`]); episodes are
//! begun and ended from the collecting thread, between runs.
//!
//! A step that finds the queue full is dropped and counted; an episode
//! that lost a step (or whose frame could not be encoded) would have a
//! gap in its timeline, so it is discarded at its end and reported as
//! lost, with the reason.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use super::{DatasetError, DatasetWriter, EpisodeSummary, Step};
use crate::control::PROPRIO_WIDTH;
use crate::protocol::NUM_JOINTS;
use crate::teleop::{ControlMode, StepDone, StepSink};

/// One step as queued.
#[derive(Debug, Clone)]
pub struct OwnedStep {
    /// The frame (shared with the loop, not copied).
    pub frame: Arc<Vec<u8>>,
    /// The proprio sample.
    pub state: [f32; PROPRIO_WIDTH],
    /// The command after the clamps.
    pub action: [f32; NUM_JOINTS],
    /// The control mode.
    pub mode: ControlMode,
}

/// How an episode ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EpisodeOutcome {
    /// Written and published.
    Kept(EpisodeSummary),
    /// Not written: its frames and why.
    Lost {
        /// Episode index it would have had.
        index: u64,
        /// Frames it had.
        frames: u64,
        /// Why it was dropped.
        reason: String,
    },
}

enum Msg {
    Begin(SyncSender<Result<(), DatasetError>>),
    Step(Box<OwnedStep>),
    End(SyncSender<Result<EpisodeOutcome, DatasetError>>),
    Discard(String, SyncSender<EpisodeOutcome>),
}

/// Handle to the dataset thread.
pub struct DatasetPump {
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<DatasetWriter>>,
    dropped: Arc<AtomicU64>,
    dropped_total: u64,
}

fn gone() -> DatasetError {
    DatasetError::Sequence("the dataset thread stopped")
}

impl DatasetPump {
    /// Moves `writer` onto a thread with a queue of `capacity` steps.
    pub fn spawn(writer: DatasetWriter, capacity: usize) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel(capacity.max(1));
        let thread = std::thread::Builder::new()
            .name("dataset".into())
            .spawn(move || {
                // Never real-time, whichever thread starts it.
                crate::control::priority::normal_thread();
                serve(writer, rx)
            })?;
        Ok(DatasetPump {
            tx: Some(tx),
            thread: Some(thread),
            dropped: Arc::new(AtomicU64::new(0)),
            dropped_total: 0,
        })
    }

    fn send(&self, msg: Msg) -> Result<(), DatasetError> {
        self.tx
            .as_ref()
            .ok_or_else(gone)?
            .send(msg)
            .map_err(|_| gone())
    }

    /// Opens the next episode (waits for the thread).
    pub fn begin(&mut self) -> Result<(), DatasetError> {
        self.dropped.store(0, Ordering::SeqCst);
        let (tx, rx) = mpsc::sync_channel(1);
        self.send(Msg::Begin(tx))?;
        rx.recv().map_err(|_| gone())?
    }

    /// Offers a step without waiting; returns false when it was dropped.
    pub fn offer_step(&self, step: OwnedStep) -> bool {
        let sent = match &self.tx {
            Some(tx) => match tx.try_send(Msg::Step(Box::new(step))) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
            },
            None => false,
        };
        if !sent {
            self.dropped.fetch_add(1, Ordering::SeqCst);
        }
        sent
    }

    /// Ends the episode: written once every queued step is, or lost when a
    /// step was dropped on the way (waits for the thread).
    pub fn end(&mut self) -> Result<EpisodeOutcome, DatasetError> {
        let dropped = self.dropped.swap(0, Ordering::SeqCst);
        self.dropped_total += dropped;
        if dropped > 0 {
            return Ok(self.discard(&format!("{dropped} steps dropped by a full dataset queue")));
        }
        let (tx, rx) = mpsc::sync_channel(1);
        self.send(Msg::End(tx))?;
        rx.recv().map_err(|_| gone())?
    }

    /// Drops the open episode (its temporary files go); `reason` is
    /// reported with it.
    pub fn discard(&mut self, reason: &str) -> EpisodeOutcome {
        self.dropped_total += self.dropped.swap(0, Ordering::SeqCst);
        let (tx, rx) = mpsc::sync_channel(1);
        let lost = EpisodeOutcome::Lost {
            index: 0,
            frames: 0,
            reason: reason.into(),
        };
        if self.send(Msg::Discard(reason.into(), tx)).is_err() {
            return lost;
        }
        rx.recv().unwrap_or(lost)
    }

    /// Steps dropped by a full queue so far.
    pub fn dropped(&self) -> u64 {
        self.dropped_total + self.dropped.load(Ordering::SeqCst)
    }

    /// Stops the thread and returns the writer.
    pub fn finish(mut self) -> Option<DatasetWriter> {
        self.tx = None;
        self.thread.take().and_then(|t| t.join().ok())
    }
}

impl Drop for DatasetPump {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl StepSink for DatasetPump {
    fn offer(&mut self, step: &StepDone<'_>, mode: ControlMode) {
        let (Some(frame), Some(state)) = (step.frame, step.state) else {
            self.dropped.fetch_add(1, Ordering::SeqCst);
            return;
        };
        self.offer_step(OwnedStep {
            frame: Arc::clone(frame),
            state: *state,
            action: step.command,
            mode,
        });
    }
}

/// The thread: applies the messages to the writer in order.
fn serve(mut w: DatasetWriter, rx: Receiver<Msg>) -> DatasetWriter {
    let mut failed: Option<String> = None;
    for msg in rx {
        match msg {
            Msg::Begin(reply) => {
                failed = None;
                let _ = reply.send(w.begin_episode());
            }
            Msg::Step(s) => {
                if failed.is_some() {
                    continue;
                }
                let r = w.push(&Step {
                    frame: &s.frame,
                    state: &s.state,
                    action: &s.action,
                    mode: s.mode.code(),
                });
                if let Err(e) = r {
                    tracing::error!(
                        "{}; the episode will be dropped",
                        crate::control::error_chain(&e)
                    );
                    failed = Some(crate::control::error_chain(&e));
                }
            }
            Msg::End(reply) => {
                let index = w.episodes();
                let outcome = match failed.take() {
                    Some(reason) => Ok(EpisodeOutcome::Lost {
                        index,
                        frames: w.discard_episode().unwrap_or(0),
                        reason,
                    }),
                    None => w.end_episode().map(|s| match s {
                        Some(s) => EpisodeOutcome::Kept(s),
                        None => EpisodeOutcome::Lost {
                            index,
                            frames: 0,
                            reason: "no step was recorded".into(),
                        },
                    }),
                };
                let _ = reply.send(outcome);
            }
            Msg::Discard(reason, reply) => {
                failed = None;
                let _ = reply.send(EpisodeOutcome::Lost {
                    index: w.episodes(),
                    frames: w.discard_episode().unwrap_or(0),
                    reason,
                });
            }
        }
    }
    // The collecting thread went without ending the episode.
    if let Some(frames) = w.discard_episode() {
        tracing::warn!(
            frames,
            "dataset: the open episode was not finished and is lost"
        );
    }
    w
}
