//! Crash-safe recording of a control run (`--record DIR`).
//!
//! # Recording layout
//!
//! ```text
//! DIR/
//!   meta.json          written once at the start
//!   steps.jsonl        one JSON object per control step, appended and flushed per step
//!   frames/000000.png  the step's camera frame (RGB8, model size), one per step
//! ```
//!
//! `meta.json`: `format` (`"autograsp-recording"`), `version` (1), `hz`,
//! `joint_names` (index, middle, ring, pinky, thumb_flexor, thumb_rotator),
//! `history` (p), `chunk` (k), `proprio_width` (36), `image_width`,
//! `image_height`, `ensemble_m`, `reply_variant`, `force_offsets` (the 30
//! calibration offsets subtracted from the raw touch readings),
//! `started_unix_ms`, `device`, `units`, `checkpoint_sha256` (hex digest
//! of the checkpoint file, or null), `latent` (the z given at every step) and
//! `initial_proprio` (the sample in the history before step 0).
//!
//! Each line of `steps.jsonl`:
//!
//! | key | value |
//! |---|---|
//! | `step` | control step number, from 0 |
//! | `t` | seconds since the loop started (when the step began) |
//! | `frame` | path of the frame relative to DIR, e.g. `frames/000042.png` |
//! | `proprio` | the newest proprioception sample given to the policy: 6 joint positions (degrees, joint order) then 30 calibrated force readings (raw sensor counts minus `force_offsets`, ≥ 0) |
//! | `proprio_fresh` | whether that sample came from a reply received at this step (false: the previous sample repeated) |
//! | `chunk` | `null`, or the action chunk that arrived during this step: `{"from_step": s, "values": [[6 floats] × k]}` in degrees, predicted from step `s`'s frame and proprio |
//! | `command` | the 6 joint positions sent to the hand at this step (degrees, after clamping and rate limiting), or `null` when nothing was commanded (link lost) |
//! | `deadline_miss` | whether no new chunk arrived since the previous step |
//! | `link` | `"up"`, `"silent"` or `"disconnected"` |
//!
//! Crash safety: a step's PNG is written to a temporary name and linked
//! into place before its line is appended, and the line is written with a
//! single write and flushed, so a killed run leaves every line of
//! `steps.jsonl` referring to a complete frame; at most the step in flight
//! is lost, and at worst its line is incomplete. Readers should ignore a
//! last line that does not parse, and any `*.tmp` file.
//!
//! # Safety of the host
//!
//! - DIR must not exist (it is created) or be an empty directory; a
//!   symbolic link, a file or a non-empty directory is refused, and so is a
//!   `frames/` that is already there.
//! - Every file is created with create-new semantics (`O_CREAT | O_EXCL`,
//!   plus `O_NOFOLLOW`): nothing is written through a symbolic link or over
//!   a file the recorder did not create. A finished temporary file is
//!   published with a hard link, which fails rather than replace an
//!   existing name, then the temporary name is removed.
//! - In the control loop the writes run on their own thread behind a
//!   bounded queue ([`RecordPump`]): a full queue drops the step's record
//!   (counted), and a write error (a full disk) stops the recording with
//!   one logged error (counted); control goes on.

use std::fs::OpenOptions;
use std::io::{BufWriter, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::Duration;

use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use serde::Serialize;
use thiserror::Error;

use crate::protocol::NUM_JOINTS;

/// Errors while recording.
#[derive(Debug, Error)]
pub enum RecordError {
    /// A file or directory could not be written.
    #[error("recording: cannot write {path}")]
    Io {
        /// File or directory.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The recording directory (or its `frames/`) cannot be used safely.
    #[error("recording: refusing {path}: {reason}")]
    Unsafe {
        /// The refused path.
        path: PathBuf,
        /// Why (a symbolic link, not a directory, not empty, already there).
        reason: &'static str,
    },
    /// A frame could not be encoded as PNG.
    #[error("recording: cannot encode {path}: {reason}")]
    Encode {
        /// Frame file.
        path: PathBuf,
        /// Encoder message.
        reason: String,
    },
    /// The JSON of a line could not be produced.
    #[error("recording: cannot serialise step {step}: {reason}")]
    Json {
        /// Step number.
        step: u64,
        /// Serialiser message.
        reason: String,
    },
}

/// What `meta.json` holds (see the module documentation).
#[derive(Debug, Clone, Serialize)]
pub struct RecordingMeta {
    /// Always `"autograsp-recording"`.
    pub format: &'static str,
    /// Layout version, 1.
    pub version: u32,
    /// Control rate in Hz.
    pub hz: f64,
    /// Joint names in protocol order.
    pub joint_names: [&'static str; NUM_JOINTS],
    /// Proprioception history length p.
    pub history: usize,
    /// Action chunk length k.
    pub chunk: usize,
    /// Width of a proprioception sample (36).
    pub proprio_width: usize,
    /// Frame columns.
    pub image_width: usize,
    /// Frame rows.
    pub image_height: usize,
    /// Temporal ensemble decay m.
    pub ensemble_m: f32,
    /// Reply variant requested from the hand (`"V1"`, `"V2"`, `"V3"`).
    pub reply_variant: String,
    /// Force calibration offsets (raw counts) per touch site.
    pub force_offsets: Vec<f32>,
    /// Wall-clock start, milliseconds since the Unix epoch.
    pub started_unix_ms: u128,
    /// The policy's device description.
    pub device: String,
    /// Units of the recorded quantities.
    pub units: RecordingUnits,
    /// SHA-256 (hex) of the checkpoint file the policy was loaded from,
    /// `None` for an in-memory model; `replay` checks it.
    pub checkpoint_sha256: Option<String>,
    /// The latent z given to the policy at every step.
    pub latent: Vec<f32>,
    /// The proprioception sample in the history before step 0 (the last
    /// calibration reply); with each step's `proprio` it rebuilds every
    /// step's `p×36` window.
    pub initial_proprio: Vec<f32>,
}

/// Units stated in `meta.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingUnits {
    /// Joint positions and commands.
    pub joints: &'static str,
    /// Force readings.
    pub forces: &'static str,
    /// Time.
    pub t: &'static str,
}

impl Default for RecordingUnits {
    fn default() -> Self {
        RecordingUnits {
            joints: "degrees",
            forces: "raw sensor counts minus force_offsets",
            t: "seconds",
        }
    }
}

/// A predicted chunk as recorded.
#[derive(Debug, Clone, Serialize)]
pub struct RecordedChunk {
    /// Step whose observation produced the chunk.
    pub from_step: u64,
    /// `k` rows of 6 joint targets in degrees.
    pub values: Vec<[f32; NUM_JOINTS]>,
}

/// One line of `steps.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Step number.
    pub step: u64,
    /// Seconds since the start.
    pub t: f64,
    /// Frame path relative to the recording directory.
    pub frame: String,
    /// Newest proprioception sample (36 values).
    pub proprio: Vec<f32>,
    /// Whether the sample is from a reply of this step.
    pub proprio_fresh: bool,
    /// Chunk that arrived during this step.
    pub chunk: Option<RecordedChunk>,
    /// Command sent, if any.
    pub command: Option<[f32; NUM_JOINTS]>,
    /// No new chunk since the previous step.
    pub deadline_miss: bool,
    /// Link state at this step.
    pub link: String,
    /// The policy was behind its horizon at this step (its newest chunk
    /// arrived with every entry in the past): the hand held.
    pub behind_horizon: bool,
    /// The `--override` mode (`auto`, `open`, `close`, `hold`), or `None`
    /// when nothing steers besides the policy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<&'static str>,
}

/// Where a [`Recorder`] creates its files. The default, [`FsStorage`],
/// creates them on the file system; tests inject failing storage (a full
/// disk) through this trait.
pub trait RecordStorage: Send {
    /// Creates `path`, which must not exist, and opens it for writing. Must
    /// never follow a symbolic link nor replace an existing file.
    fn create_new(&self, path: &Path) -> std::io::Result<Box<dyn Write + Send>>;
}

/// Files on the file system, created with `O_CREAT | O_EXCL | O_NOFOLLOW`.
#[derive(Debug, Clone, Copy, Default)]
pub struct FsStorage;

impl RecordStorage for FsStorage {
    fn create_new(&self, path: &Path) -> std::io::Result<Box<dyn Write + Send>> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
            .open(path)?;
        Ok(Box::new(file))
    }
}

/// Writes a recording directory step by step.
pub struct Recorder {
    dir: PathBuf,
    frames_dir: PathBuf,
    storage: Box<dyn RecordStorage>,
    steps: Box<dyn Write + Send>,
    steps_path: PathBuf,
    written: u64,
    line: Vec<u8>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("dir", &self.dir)
            .field("written", &self.written)
            .finish()
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Makes `dir` a new, empty directory of ours: creates it when missing,
/// accepts an empty real directory, refuses anything else.
fn prepare_dir(dir: &Path) -> Result<(), RecordError> {
    let refuse = |reason| RecordError::Unsafe {
        path: dir.to_path_buf(),
        reason,
    };
    // `lstat("link/")` follows the link (a trailing slash asks for the
    // directory it names): look at the path without trailing separators.
    let bare: PathBuf = dir.components().collect();
    match std::fs::symlink_metadata(&bare) {
        Ok(m) if m.file_type().is_symlink() => Err(refuse("it is a symbolic link")),
        Ok(m) if !m.is_dir() => Err(refuse("it exists and is not a directory")),
        Ok(_) => {
            let mut entries = std::fs::read_dir(dir).map_err(io_err(dir))?;
            match entries.next() {
                None => Ok(()),
                Some(_) => Err(refuse("the directory is not empty")),
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).map_err(io_err(parent))?;
            }
            // mkdir never follows a link and fails if anything appeared.
            std::fs::create_dir(dir).map_err(io_err(dir))
        }
        Err(e) => Err(io_err(dir)(e)),
    }
}

/// Publishes the finished `tmp` as `path` without replacing anything: a
/// hard link (which fails if `path` exists), then the temporary name goes.
fn publish(tmp: &Path, path: &Path) -> Result<(), RecordError> {
    std::fs::hard_link(tmp, path).map_err(io_err(path))?;
    std::fs::remove_file(tmp).map_err(io_err(tmp))
}

impl Recorder {
    /// Creates (or takes the empty) `dir`, creates `dir/frames` and
    /// `steps.jsonl`, on the file system. See the module documentation for
    /// what is refused.
    pub fn create(dir: impl AsRef<Path>) -> Result<Self, RecordError> {
        Self::create_with(dir, Box::new(FsStorage))
    }

    /// [`Recorder::create`], creating the files through `storage`.
    pub fn create_with(
        dir: impl AsRef<Path>,
        storage: Box<dyn RecordStorage>,
    ) -> Result<Self, RecordError> {
        let dir = dir.as_ref().to_path_buf();
        prepare_dir(&dir)?;
        let frames_dir = dir.join("frames");
        std::fs::create_dir(&frames_dir).map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => RecordError::Unsafe {
                path: frames_dir.clone(),
                reason: "it appeared before the recorder created it",
            },
            _ => io_err(&frames_dir)(e),
        })?;
        let steps_path = dir.join("steps.jsonl");
        let steps = storage
            .create_new(&steps_path)
            .map_err(io_err(&steps_path))?;
        Ok(Recorder {
            dir,
            frames_dir,
            storage,
            steps,
            steps_path,
            written: 0,
            line: Vec::with_capacity(4096),
        })
    }

    /// The recording directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Steps written so far.
    pub fn steps_written(&self) -> u64 {
        self.written
    }

    /// Writes `meta.json` (atomically, via a temporary file).
    pub fn write_meta(&self, meta: &RecordingMeta) -> Result<(), RecordError> {
        let path = self.dir.join("meta.json");
        let tmp = self.dir.join("meta.json.tmp");
        let json = serde_json::to_vec_pretty(meta).map_err(|e| RecordError::Json {
            step: 0,
            reason: e.to_string(),
        })?;
        let mut w = self.storage.create_new(&tmp).map_err(io_err(&tmp))?;
        w.write_all(&json)
            .and_then(|()| w.flush())
            .map_err(io_err(&tmp))?;
        drop(w);
        publish(&tmp, &path)
    }

    /// The frame path (relative to the directory) for `step`.
    pub fn frame_name(step: u64) -> String {
        format!("frames/{step:06}.png")
    }

    /// Writes the step's frame, then appends and flushes its line.
    /// `rgb` is `width×height×3`.
    pub fn write_step(
        &mut self,
        record: &StepRecord,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(), RecordError> {
        let name = format!("{:06}.png", record.step);
        let path = self.frames_dir.join(&name);
        let tmp = self.frames_dir.join(format!("{name}.tmp"));
        {
            let file = self.storage.create_new(&tmp).map_err(io_err(&tmp))?;
            let mut w = BufWriter::new(file);
            PngEncoder::new_with_quality(&mut w, CompressionType::Fast, FilterType::Sub)
                .write_image(
                    rgb,
                    width as u32,
                    height as u32,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|e| RecordError::Encode {
                    path: tmp.clone(),
                    reason: e.to_string(),
                })?;
            w.flush().map_err(io_err(&tmp))?;
        }
        publish(&tmp, &path)?;
        self.line.clear();
        serde_json::to_writer(&mut self.line, record).map_err(|e| RecordError::Json {
            step: record.step,
            reason: e.to_string(),
        })?;
        self.line.push(b'\n');
        self.steps
            .write_all(&self.line)
            .and_then(|()| self.steps.flush())
            .map_err(io_err(&self.steps_path))?;
        self.written += 1;
        Ok(())
    }
}

/// One step handed to the recording thread.
pub(crate) struct RecordJob {
    /// The line.
    pub record: StepRecord,
    /// The step's frame, `width×height×3`.
    pub frame: Arc<Vec<u8>>,
    /// Frame columns.
    pub width: usize,
    /// Frame rows.
    pub height: usize,
}

/// What the recording thread did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordCounts {
    /// Steps written.
    pub written: u64,
    /// Write errors (at most 1: the first stops the recording).
    pub errors: u64,
    /// Steps not recorded because the queue was full.
    pub dropped: u64,
}

#[derive(Default)]
struct PumpShared {
    written: AtomicU64,
    errors: AtomicU64,
}

/// The recording thread: the control loop offers each step without
/// waiting; a full queue drops the step (counted), and the first write
/// error stops the recording (logged once, counted).
pub(crate) struct RecordPump {
    tx: Option<SyncSender<RecordJob>>,
    shared: Arc<PumpShared>,
    finished: Receiver<()>,
    thread: Option<JoinHandle<()>>,
    dropped: u64,
}

impl RecordPump {
    /// Moves `recorder` onto a new thread with a queue of `capacity` steps.
    pub fn spawn(mut recorder: Recorder, capacity: usize) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel::<RecordJob>(capacity.max(1));
        let (done_tx, finished) = mpsc::channel::<()>();
        let shared = Arc::new(PumpShared::default());
        let sh = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                // Started from the real-time tick: not real-time itself.
                super::priority::normal_thread();
                let _done = done_tx;
                for job in rx {
                    if let Err(e) =
                        recorder.write_step(&job.record, &job.frame, job.width, job.height)
                    {
                        tracing::error!(
                            "{}; recording stopped, control goes on",
                            crate::control::error_chain(&e)
                        );
                        sh.errors.fetch_add(1, Ordering::SeqCst);
                        return;
                    }
                    sh.written.store(recorder.steps_written(), Ordering::SeqCst);
                }
            })?;
        Ok(RecordPump {
            tx: Some(tx),
            shared,
            finished,
            thread: Some(thread),
            dropped: 0,
        })
    }

    /// Queues a step; never waits.
    pub fn offer(&mut self, job: RecordJob) {
        let Some(tx) = self.tx.as_ref() else { return };
        match tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => self.dropped += 1,
            // The thread stopped after a write error: nothing more to do.
            Err(TrySendError::Disconnected(_)) => self.tx = None,
        }
    }

    /// Closes the queue, waits at most `wait` for the queued steps to be
    /// written (then leaves the thread to finish alone) and returns the
    /// counts.
    pub fn finish(mut self, wait: Duration) -> RecordCounts {
        self.tx = None;
        if !matches!(
            self.finished.recv_timeout(wait),
            Err(mpsc::RecvTimeoutError::Timeout)
        ) && let Some(t) = self.thread.take()
        {
            let _ = t.join();
        }
        RecordCounts {
            written: self.shared.written.load(Ordering::SeqCst),
            errors: self.shared.errors.load(Ordering::SeqCst),
            dropped: self.dropped,
        }
    }
}
