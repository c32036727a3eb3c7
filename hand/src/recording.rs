//! The recording directory (`run --record DIR`, `demo --record DIR`):
//! its files, their keys and units, declared once. The writer
//! ([`crate::control::Recorder`]) serialises the writer's types below; the
//! CLI's readers (`report`, `replay`) deserialise the reader's types, which
//! take every key as optional so that a crashed run's files still read.
//!
//! ```text
//! DIR/
//!   meta.json          written once at the start
//!   steps.jsonl        one JSON object per control step, appended and flushed per step
//!   frames/000000.png  the step's camera frame (RGB8, model size), one per step
//! ```
//!
//! `meta.json`: `format` ([`FORMAT`]), `version` ([`VERSION`]), `hz`,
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
//! | `behind_horizon` | whether the policy was behind its horizon (its newest chunk arrived with every entry in the past): the hand held |
//! | `mode` | the `--override` mode (`auto`, `open`, `close`, `hold`); absent when nothing steers besides the policy |
//!
//! Crash safety: a step's PNG is written to a temporary name and linked
//! into place before its line is appended, and the line is written with a
//! single write and flushed, so a killed run leaves every line of
//! `steps.jsonl` referring to a complete frame; at most the step in flight
//! is lost, and at worst its line is incomplete. Readers should ignore a
//! last line that does not parse, and any `*.tmp` file.

use serde::{Deserialize, Serialize};

use crate::protocol::{NUM_JOINTS, NUM_TOUCH};

/// `meta.json`'s `format`.
pub const FORMAT: &str = "autograsp-recording";
/// `meta.json`'s `version`: the layout described here.
pub const VERSION: u32 = 1;
/// The metadata file, written once at the start.
pub const META_FILE: &str = "meta.json";
/// The step lines, one JSON object per control step.
pub const STEPS_FILE: &str = "steps.jsonl";
/// The directory of the step frames.
pub const FRAMES_DIR: &str = "frames";
/// Joints of the Ability Hand: the first values of a proprioception
/// sample, and the width of a command and of a chunk row.
pub const JOINTS: usize = NUM_JOINTS;
/// Touch sites of the Ability Hand: the rest of a proprioception sample.
pub const FORCES: usize = NUM_TOUCH;
/// Width of one proprioception sample, joints then forces.
pub const PROPRIO_WIDTH: usize = JOINTS + FORCES;
const _: () = assert!(PROPRIO_WIDTH == crate::control::PROPRIO_WIDTH);

/// Longest chunk a reader accepts.
pub const MAX_CHUNK: usize = 4096;

/// The frame file of `step` inside [`FRAMES_DIR`], e.g. `000042.png`.
pub fn frame_file(step: u64) -> String {
    format!("{step:06}.png")
}

/// The frame path of `step` relative to the directory, as a step line
/// records it, e.g. `frames/000042.png`.
pub fn frame_path(step: u64) -> String {
    format!("{FRAMES_DIR}/{}", frame_file(step))
}

/// A predicted chunk, as written and read.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Chunk {
    /// The step whose observation produced it.
    pub from_step: u64,
    /// `k` rows of joint targets, degrees.
    pub values: Vec<[f32; JOINTS]>,
}

// ------------------------------------------------------------- writing --

/// What `meta.json` holds (see the module documentation).
#[derive(Debug, Clone, Serialize)]
pub struct RecordingMeta {
    /// Always [`FORMAT`].
    pub format: &'static str,
    /// Layout version, [`VERSION`].
    pub version: u32,
    /// Control rate in Hz.
    pub hz: f64,
    /// Joint names in protocol order.
    pub joint_names: [&'static str; JOINTS],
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

/// A predicted chunk as the writer records it (the readers' [`Chunk`]).
pub type RecordedChunk = Chunk;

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
    pub command: Option<[f32; JOINTS]>,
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

// ------------------------------------------------------------- reading --

/// `meta.json`, every key optional so that a partial file still reads.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default)]
pub struct Meta {
    /// The format name; when present it must be [`FORMAT`].
    pub format: Option<serde_json::Value>,
    /// The format version; when present it must be [`VERSION`].
    pub version: Option<serde_json::Value>,
    /// Control rate in Hz.
    pub hz: Option<f64>,
    /// Proprioception history length p.
    pub history: Option<usize>,
    /// Action chunk length k.
    pub chunk: Option<usize>,
    /// Frame columns.
    pub image_width: Option<usize>,
    /// Frame rows.
    pub image_height: Option<usize>,
    /// The policy's device.
    pub device: Option<String>,
    /// Temporal ensemble decay.
    pub ensemble_m: Option<f32>,
    /// Reply variant.
    pub reply_variant: Option<String>,
    /// SHA-256 of the checkpoint file (hex), when the run had one.
    pub checkpoint_sha256: Option<String>,
    /// The latent the policy was given at every step.
    pub latent: Option<Vec<f32>>,
    /// The proprioception sample in the history before step 0.
    pub initial_proprio: Option<Vec<f32>>,
}

/// One valid line of `steps.jsonl`.
#[derive(Debug, Clone, Deserialize)]
pub struct Step {
    /// Step number.
    pub step: u64,
    /// Seconds since the start.
    pub t: f64,
    /// Frame path relative to the directory.
    #[serde(default)]
    pub frame: Option<String>,
    /// The newest proprioception sample.
    pub proprio: Vec<f32>,
    /// Whether it came from a reply of this step.
    #[serde(default)]
    pub proprio_fresh: bool,
    /// The chunk that arrived at this step.
    #[serde(default)]
    pub chunk: Option<Chunk>,
    /// The command sent.
    #[serde(default)]
    pub command: Option<[f32; JOINTS]>,
    /// No new chunk since the previous step.
    #[serde(default)]
    pub deadline_miss: bool,
    /// Link state.
    #[serde(default)]
    pub link: String,
}

impl Step {
    /// Whether the line is usable: finite numbers, a full proprioception
    /// sample, a chunk of 1 to [`MAX_CHUNK`] rows from this step or before.
    pub fn valid(&self) -> bool {
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        self.t.is_finite()
            && self.proprio.len() == PROPRIO_WIDTH
            && finite(&self.proprio)
            && self.command.as_ref().is_none_or(|c| finite(c))
            && self.chunk.as_ref().is_none_or(|c| {
                !c.values.is_empty()
                    && c.values.len() <= MAX_CHUNK
                    && c.from_step <= self.step
                    && c.values.iter().all(|r| finite(r))
            })
    }

    /// The joint positions of the proprioception sample.
    pub fn joints(&self) -> &[f32] {
        &self.proprio[..JOINTS]
    }

    /// The 30 force readings of the proprioception sample.
    pub fn forces(&self) -> &[f32] {
        &self.proprio[JOINTS..]
    }
}
