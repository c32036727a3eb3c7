//! Crash-safe recording of a control run (`--record DIR`).
//!
//! The layout (files, keys, units) is declared once, in
//! [`crate::recording`], which the CLI's readers (`report`, `replay`) use
//! too.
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
use thiserror::Error;

use crate::recording::{FRAMES_DIR, META_FILE, STEPS_FILE};
pub use crate::recording::{RecordedChunk, RecordingMeta, RecordingUnits, StepRecord};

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
        let frames_dir = dir.join(FRAMES_DIR);
        std::fs::create_dir(&frames_dir).map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => RecordError::Unsafe {
                path: frames_dir.clone(),
                reason: "it appeared before the recorder created it",
            },
            _ => io_err(&frames_dir)(e),
        })?;
        let steps_path = dir.join(STEPS_FILE);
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
        let path = self.dir.join(META_FILE);
        let tmp = self.dir.join(format!("{META_FILE}.tmp"));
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
        crate::recording::frame_path(step)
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
        let name = crate::recording::frame_file(record.step);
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
