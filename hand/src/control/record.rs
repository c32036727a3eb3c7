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
//! Crash safety: a step's PNG is written to a temporary name and renamed
//! into place before its line is appended, and the line is written with a
//! single write and flushed, so a killed run leaves every line of
//! `steps.jsonl` referring to a complete frame; at most the step in flight
//! is lost, and at worst its line is incomplete. Readers should ignore a
//! last line that does not parse.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use serde::Serialize;
use thiserror::Error;

use crate::protocol::NUM_JOINTS;

/// Errors while recording.
#[derive(Debug, Error)]
pub enum RecordError {
    /// A file or directory could not be written.
    #[error("recording: cannot write {path}: {source}")]
    Io {
        /// File or directory.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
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
}

/// Writes a recording directory step by step.
#[derive(Debug)]
pub struct Recorder {
    dir: PathBuf,
    frames_dir: PathBuf,
    steps: File,
    steps_path: PathBuf,
    written: u64,
    line: Vec<u8>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Recorder {
    /// Creates `dir` (and `dir/frames`) and opens `steps.jsonl` for
    /// appending. Refuses a directory that already holds a recording.
    pub fn create(dir: impl AsRef<Path>) -> Result<Self, RecordError> {
        let dir = dir.as_ref().to_path_buf();
        let frames_dir = dir.join("frames");
        std::fs::create_dir_all(&frames_dir).map_err(io_err(&frames_dir))?;
        let steps_path = dir.join("steps.jsonl");
        let steps = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&steps_path)
            .map_err(io_err(&steps_path))?;
        Ok(Recorder {
            dir,
            frames_dir,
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
        std::fs::write(&tmp, json).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
        Ok(())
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
            let file = File::create(&tmp).map_err(io_err(&tmp))?;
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
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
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
