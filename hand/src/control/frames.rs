//! The frame thread: the [`FrameSource`] (file reads, image decodes, a
//! camera) runs on its own thread and fills a bounded queue, so the
//! command tick never waits on a file or a decode.
//!
//! Each step takes at most one message without waiting: a frame, a frame
//! that failed (skipped and counted), or the end of the source. When
//! nothing is there the step keeps the previous frame (counted); the
//! thread meanwhile blocks on the full queue, never the loop.

use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::time::{Duration, Instant};

use autograsp_loaders::RgbFrame;

use crate::scene::{FrameSource, SceneError};

/// One message from the frame thread.
pub(crate) enum FrameMsg {
    /// The source's next frame, and when it was captured (when the source
    /// returned it).
    Frame(RgbFrame, Instant),
    /// The source failed to produce its next frame.
    Failed(SceneError),
    /// The source is exhausted.
    End,
}

/// What a step got from the frame thread.
pub(crate) enum Polled {
    /// A new frame and its capture time.
    Frame(RgbFrame, Instant),
    /// Nothing new in time: keep the previous frame.
    Nothing,
    /// The source is exhausted.
    End,
}

/// Handle to the frame thread.
pub(crate) struct FramePump {
    rx: Receiver<FrameMsg>,
    /// Frames that failed to load or decode (skipped).
    pub failed: u64,
    ended: bool,
}

impl FramePump {
    /// Moves `source` onto a new thread with a queue of `capacity` frames.
    /// The thread ends after the source does, or once the pump is dropped
    /// (its next send fails); it is never joined, so a source blocked in a
    /// read cannot hold up the end of the run.
    pub fn spawn(mut source: Box<dyn FrameSource>, capacity: usize) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel(capacity.max(1));
        std::thread::Builder::new()
            .name("frames".into())
            .spawn(move || {
                let t0 = Instant::now();
                for step in 0u64.. {
                    let msg = match source.next_frame(step, t0.elapsed()) {
                        Ok(Some(f)) => FrameMsg::Frame(f, Instant::now()),
                        Ok(None) => FrameMsg::End,
                        Err(e) => FrameMsg::Failed(e),
                    };
                    let end = matches!(msg, FrameMsg::End);
                    if tx.send(msg).is_err() || end {
                        return;
                    }
                }
            })?;
        Ok(FramePump {
            rx,
            failed: 0,
            ended: false,
        })
    }

    /// The step's message, without waiting: failures are counted, logged
    /// and skipped (the next message is taken).
    pub fn poll(&mut self) -> Polled {
        if self.ended {
            return Polled::End;
        }
        loop {
            match self.rx.try_recv() {
                Ok(FrameMsg::Frame(f, at)) => return Polled::Frame(f, at),
                Ok(FrameMsg::Failed(e)) => self.count_failure(&e),
                Ok(FrameMsg::End) | Err(TryRecvError::Disconnected) => {
                    self.ended = true;
                    return Polled::End;
                }
                Err(TryRecvError::Empty) => return Polled::Nothing,
            }
        }
    }

    /// Waits at most `timeout` for the first frame (before the loop starts
    /// ticking); failures on the way are counted.
    pub fn first(&mut self, timeout: Duration, stop: &super::StopFlag) -> Polled {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || stop.is_stopped() {
                return Polled::Nothing;
            }
            match self.rx.recv_timeout(left.min(Duration::from_millis(10))) {
                Ok(FrameMsg::Frame(f, at)) => return Polled::Frame(f, at),
                Ok(FrameMsg::Failed(e)) => self.count_failure(&e),
                Ok(FrameMsg::End) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                    self.ended = true;
                    return Polled::End;
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
    }

    /// Counts a frame the loop could not use.
    pub fn count_failure(&mut self, e: &dyn std::error::Error) {
        self.failed += 1;
        let msg = super::error_chain(e);
        if self.failed == 1 {
            tracing::warn!("frame skipped: {msg}");
        } else {
            tracing::debug!("frame skipped: {msg}");
        }
    }
}
