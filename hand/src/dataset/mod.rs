//! Demonstrations as a LeRobot v3.0 dataset (`autograsp collect --out DIR`).
//!
//! # Layout
//!
//! ```text
//! DIR/
//!   meta/info.json                                      codebase_version "v3.0", fps, features, path templates, totals
//!   meta/stats.json                                     min/max/mean/std/count per feature, all finished episodes
//!   meta/tasks.parquet                                  task (pandas index) → task_index
//!   meta/episodes/chunk-000/file-000.parquet            one row per episode file (here: one episode per file)
//!   data/chunk-000/file-000.parquet                     one row per frame
//!   videos/observation.images.wrist/chunk-000/file-000.mp4   H.264, one frame per row
//! ```
//!
//! LeRobot v3.0 packs several episodes into one file when it records; it
//! reads any number of `file-NNN` files per chunk (the `meta/episodes`
//! rows say which file holds an episode and where). This writer puts each
//! episode in files of its own, `file-{episode % 1000}` in
//! `chunk-{episode / 1000}` (`chunks_size` 1000), so a finished episode
//! is never rewritten and a killed collection keeps every finished one.
//!
//! # Features
//!
//! | key | dtype, shape | what |
//! |---|---|---|
//! | `observation.images.wrist` | video, `[H, W, 3]` | the wrist frame at the model's size (the MP4) |
//! | `observation.state` | float32 `[36]` | the model's proprio sample: 6 joint positions (degrees), 30 calibrated forces |
//! | `action` | float32 `[6]` | the commanded joint targets (degrees) after the safety clamps |
//! | `control_mode` | int64 `[1]` | 0 target source (teleop/policy), 1 open, 2 close, 3 hold (`--override`) |
//! | `timestamp` | float32 `[1]` | `frame_index / fps` |
//! | `frame_index` | int64 `[1]` | step within the episode, from 0 |
//! | `episode_index` | int64 `[1]` | episode, from 0 |
//! | `index` | int64 `[1]` | frame within the dataset, from 0 |
//! | `task_index` | int64 `[1]` | row of `meta/tasks.parquet` |
//!
//! # Crash safety and the host
//!
//! `DIR` must not exist or be an empty directory (a symbolic link, a file
//! or a non-empty directory is refused); every file is created new with
//! `O_CREAT | O_EXCL | O_NOFOLLOW` under a `.tmp` name and published with a
//! hard link, which never replaces a name. An episode's video, data and
//! episode row are written in full before they are published; then
//! `meta/stats.json` and `meta/info.json` (whose totals count finished
//! episodes only) are replaced by renaming a new file over the one this
//! writer created. A collection killed mid-episode loses that episode
//! (its `.tmp` files stay; readers ignore them). Killed in the instant
//! between publishing one episode's files, files whose episode index is
//! not below `total_episodes` of `meta/info.json` are leftovers.

pub mod pump;
mod stats;
mod table;
pub mod video;

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use parquet::file::metadata::KeyValue;
use serde_json::{Value, json};
use thiserror::Error;

use crate::control::PROPRIO_WIDTH;
use crate::protocol::{JOINT_NAMES, NUM_JOINTS, NUM_TOUCH};
pub use pump::{DatasetPump, EpisodeOutcome, OwnedStep};
use stats::Running;
use table::Column;
pub use video::{TICKS_PER_FRAME, VideoError, VideoWriter, annexb_nal_units};

/// The LeRobot format version written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// The video feature's key.
pub const WRIST_KEY: &str = "observation.images.wrist";
/// Files per chunk directory.
pub const CHUNKS_SIZE: u64 = 1000;
/// `info.json`'s `data_path` template.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// `info.json`'s `video_path` template.
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// Where the episodes' rows are.
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Longest episode accepted, in frames (one hour at 30 Hz).
pub const MAX_EPISODE_FRAMES: u64 = 108_000;
/// Most episodes in one dataset.
pub const MAX_EPISODES: u64 = 1_000_000;

/// Errors of the dataset writer.
#[derive(Debug, Error)]
pub enum DatasetError {
    /// A file or directory could not be written.
    #[error("dataset: cannot write {path}")]
    Io {
        /// File or directory.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The output directory cannot be used safely.
    #[error("dataset: refusing {path}: {reason}")]
    Unsafe {
        /// The refused path.
        path: PathBuf,
        /// Why.
        reason: &'static str,
    },
    /// A parquet file could not be produced.
    #[error("dataset: cannot write parquet {path}: {reason}")]
    Parquet {
        /// File.
        path: PathBuf,
        /// The parquet writer's message.
        reason: String,
    },
    /// The episode's video could not be produced.
    #[error("dataset: cannot write video {path}")]
    Video {
        /// File.
        path: PathBuf,
        /// Why.
        #[source]
        source: VideoError,
    },
    /// The settings are unusable.
    #[error("dataset: invalid setting: {0}")]
    Config(String),
    /// A step that cannot be recorded (wrong frame size, non-finite value).
    #[error("dataset: step refused: {0}")]
    Step(String),
    /// A step or end of episode came while no episode was open, or an
    /// episode began while one was open.
    #[error("dataset: {0}")]
    Sequence(&'static str),
}

/// What a dataset holds besides its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// Frames per second (the control rate), 1 to 200.
    pub fps: u32,
    /// Frame columns (even).
    pub width: usize,
    /// Frame rows (even).
    pub height: usize,
    /// The task, in words (`meta/tasks.parquet`).
    pub task: String,
    /// `info.json`'s `robot_type`.
    pub robot_type: String,
}

impl DatasetConfig {
    /// Checks every setting.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::Config(m));
        if !(1..=200).contains(&self.fps) {
            return bad(format!("fps {} (expected 1 to 200)", self.fps));
        }
        let even = |v: usize| (2..=4096).contains(&v) && v.is_multiple_of(2);
        if !even(self.width) || !even(self.height) {
            return bad(format!(
                "frame {}×{} (H.264 needs even sides, 2 to 4096)",
                self.width, self.height
            ));
        }
        if self.task.trim().is_empty() || self.task.len() > 4096 {
            return bad("task: 1 to 4096 bytes of text expected".into());
        }
        Ok(())
    }
}

/// One recorded step.
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// `height×width×3` RGB8.
    pub frame: &'a [u8],
    /// The proprio sample the command was decided on.
    pub state: &'a [f32; PROPRIO_WIDTH],
    /// The command after the safety clamps.
    pub action: &'a [f32; NUM_JOINTS],
    /// The control mode code (see the module's feature table).
    pub mode: i64,
}

/// A finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSummary {
    /// Its index.
    pub index: u64,
    /// Its frames.
    pub frames: u64,
}

/// The names of `observation.state`'s 36 values.
pub fn state_names() -> Vec<String> {
    const FINGERS: [&str; 5] = ["index", "middle", "ring", "pinky", "thumb"];
    let mut names: Vec<String> = JOINT_NAMES.iter().map(|j| format!("{j}_pos")).collect();
    for i in 0..NUM_TOUCH {
        names.push(format!("{}_force_{}", FINGERS[i / 6], i % 6));
    }
    names
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Creates `path`, which must not exist, never through a symbolic link.
fn create_new(path: &Path) -> Result<File, DatasetError> {
    OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(path)
        .map_err(io_err(path))
}

/// Publishes the finished `tmp` as `path` without replacing anything.
fn publish(tmp: &Path, path: &Path) -> Result<(), DatasetError> {
    std::fs::hard_link(tmp, path).map_err(io_err(path))?;
    std::fs::remove_file(tmp).map_err(io_err(tmp))
}

/// `name.tmp` beside `path`.
fn tmp_of(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Makes `dir` a new, empty directory: creates it when missing, accepts an
/// empty real directory, refuses anything else.
fn prepare_dir(dir: &Path) -> Result<(), DatasetError> {
    let refuse = |reason| DatasetError::Unsafe {
        path: dir.to_path_buf(),
        reason,
    };
    match std::fs::symlink_metadata(dir) {
        Ok(m) if m.file_type().is_symlink() => Err(refuse("it is a symbolic link")),
        Ok(m) if !m.is_dir() => Err(refuse("it exists and is not a directory")),
        Ok(_) => match std::fs::read_dir(dir).map_err(io_err(dir))?.next() {
            None => Ok(()),
            Some(_) => Err(refuse("the directory is not empty")),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).map_err(io_err(parent))?;
            }
            std::fs::create_dir(dir).map_err(io_err(dir))
        }
        Err(e) => Err(io_err(dir)(e)),
    }
}

/// Creates the directory `path` (and missing parents below the dataset
/// root, which the writer made); an existing one must be a real directory.
fn ensure_dir(path: &Path) -> Result<(), DatasetError> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(DatasetError::Unsafe {
            path: path.to_path_buf(),
            reason: "it is not a directory of this writer",
        }),
        Err(_) => {
            if let Some(parent) = path.parent() {
                ensure_dir(parent)?;
            }
            std::fs::create_dir(path).map_err(io_err(path))
        }
    }
}

/// A path template filled in (`{video_key}`, `{chunk_index:03d}`,
/// `{file_index:03d}`).
fn fill(template: &str, episode: u64) -> String {
    template
        .replace("{video_key}", WRIST_KEY)
        .replace(
            "{chunk_index:03d}",
            &format!("{:03}", episode / CHUNKS_SIZE),
        )
        .replace("{file_index:03d}", &format!("{:03}", episode % CHUNKS_SIZE))
}

/// The rows and statistics of the episode being recorded.
struct Rows {
    states: Vec<f32>,
    actions: Vec<f32>,
    modes: Vec<i64>,
    image: Running,
    state_stats: Running,
    action_stats: Running,
}

/// The episode being recorded.
struct Episode {
    index: u64,
    video: VideoWriter<File>,
    video_tmp: PathBuf,
    rows: Rows,
}

/// Writes a LeRobot v3.0 dataset episode by episode (see the module
/// documentation). Not thread-safe by itself; `collect` runs it on a
/// thread of its own.
pub struct DatasetWriter {
    dir: PathBuf,
    config: DatasetConfig,
    episodes: u64,
    frames: u64,
    current: Option<Episode>,
    stats: Vec<(&'static str, Running)>,
    image_stats: Running,
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("dir", &self.dir)
            .field("episodes", &self.episodes)
            .field("frames", &self.frames)
            .finish()
    }
}

/// Scalar features, in the data table's order after the two vectors.
const SCALARS: [&str; 6] = [
    "control_mode",
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

impl DatasetWriter {
    /// Creates (or takes the empty) `dir` and writes `meta/tasks.parquet`
    /// and an `info.json` with no episode.
    pub fn create(dir: impl AsRef<Path>, config: DatasetConfig) -> Result<Self, DatasetError> {
        config.validate()?;
        let dir = dir.as_ref().to_path_buf();
        prepare_dir(&dir)?;
        ensure_dir(&dir.join("meta"))?;
        let mut stats = vec![
            ("observation.state", Running::new(PROPRIO_WIDTH)),
            ("action", Running::new(NUM_JOINTS)),
        ];
        stats.extend(SCALARS.iter().map(|k| (*k, Running::new(1))));
        let w = DatasetWriter {
            dir,
            config,
            episodes: 0,
            frames: 0,
            current: None,
            stats,
            image_stats: Running::new(3),
        };
        w.write_tasks()?;
        w.write_json("meta/info.json", &w.info())?;
        Ok(w)
    }

    /// The dataset's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Finished episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Frames of the finished episodes.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames of the episode being recorded (0 when none is).
    pub fn open_frames(&self) -> u64 {
        self.current
            .as_ref()
            .map_or(0, |e| e.rows.modes.len() as u64)
    }

    /// `meta/info.json` as it stands.
    pub fn info(&self) -> Value {
        let c = &self.config;
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": c.robot_type,
            "total_episodes": self.episodes,
            "total_frames": self.frames,
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": c.fps,
            "splits": {"train": format!("0:{}", self.episodes)},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": {
                WRIST_KEY: {
                    "dtype": "video",
                    "shape": [c.height, c.width, 3],
                    "names": ["height", "width", "channels"],
                    "info": {
                        "video.height": c.height,
                        "video.width": c.width,
                        "video.codec": "h264",
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": c.fps,
                        "video.channels": 3,
                        "has_audio": false
                    }
                },
                "observation.state": {"dtype": "float32", "shape": [PROPRIO_WIDTH], "names": state_names()},
                "action": {"dtype": "float32", "shape": [NUM_JOINTS], "names": JOINT_NAMES},
                "control_mode": scalar("int64"),
                "timestamp": scalar("float32"),
                "frame_index": scalar("int64"),
                "episode_index": scalar("int64"),
                "index": scalar("int64"),
                "task_index": scalar("int64"),
            }
        })
    }

    /// `meta/stats.json` as it stands.
    pub fn stats(&self) -> Value {
        let mut out = serde_json::Map::new();
        for (key, r) in &self.stats {
            out.insert((*key).into(), r.to_json(r.count() as f64, stats::scalar));
        }
        let pixels = (self.config.width * self.config.height) as f64;
        let img = &self.image_stats;
        out.insert(
            WRIST_KEY.into(),
            img.to_json(img.count() as f64 * pixels, stats::channel),
        );
        Value::Object(out)
    }

    /// Opens the next episode.
    pub fn begin_episode(&mut self) -> Result<(), DatasetError> {
        if self.current.is_some() {
            return Err(DatasetError::Sequence("an episode is already open"));
        }
        if self.episodes >= MAX_EPISODES {
            return Err(DatasetError::Config(format!(
                "at most {MAX_EPISODES} episodes"
            )));
        }
        let index = self.episodes;
        let path = self.dir.join(fill(VIDEO_PATH, index));
        if let Some(parent) = path.parent() {
            ensure_dir(parent)?;
        }
        let video_tmp = tmp_of(&path);
        let file = create_new(&video_tmp)?;
        let c = &self.config;
        let video = VideoWriter::new(file, c.width, c.height, c.fps).map_err(|source| {
            let _ = std::fs::remove_file(&video_tmp);
            DatasetError::Video {
                path: path.clone(),
                source,
            }
        })?;
        self.current = Some(Episode {
            index,
            video,
            video_tmp,
            rows: Rows {
                states: Vec::new(),
                actions: Vec::new(),
                modes: Vec::new(),
                image: Running::new(3),
                state_stats: Running::new(PROPRIO_WIDTH),
                action_stats: Running::new(NUM_JOINTS),
            },
        });
        Ok(())
    }

    /// Appends one step to the open episode (its frame is encoded now).
    pub fn push(&mut self, step: &Step<'_>) -> Result<(), DatasetError> {
        let frame_len = self.config.width * self.config.height * 3;
        let Some(ep) = self.current.as_mut() else {
            return Err(DatasetError::Sequence(
                "a step came while no episode was open",
            ));
        };
        if step.frame.len() != frame_len {
            return Err(DatasetError::Step(format!(
                "frame has {} bytes, expected {frame_len}",
                step.frame.len()
            )));
        }
        if !step.state.iter().chain(step.action).all(|v| v.is_finite()) {
            return Err(DatasetError::Step(
                "a non-finite state or action value".into(),
            ));
        }
        if ep.rows.modes.len() as u64 >= MAX_EPISODE_FRAMES {
            return Err(DatasetError::Step(format!(
                "the episode already has {MAX_EPISODE_FRAMES} frames"
            )));
        }
        let path = self.dir.join(fill(VIDEO_PATH, ep.index));
        ep.video
            .push(step.frame)
            .map_err(|source| DatasetError::Video { path, source })?;
        let mut frame_stats = Running::new(3);
        for px in step.frame.chunks_exact(3) {
            frame_stats.push(px.iter().map(|&v| f64::from(v) / 255.0));
        }
        let r = &mut ep.rows;
        r.image.push_summary(1, &frame_stats);
        r.states.extend_from_slice(step.state);
        r.actions.extend_from_slice(step.action);
        r.state_stats.push(step.state.iter().map(|&v| f64::from(v)));
        r.action_stats
            .push(step.action.iter().map(|&v| f64::from(v)));
        r.modes.push(step.mode);
        Ok(())
    }

    /// Drops the open episode and its temporary files; returns the frames
    /// lost (None when no episode was open).
    pub fn discard_episode(&mut self) -> Option<u64> {
        let ep = self.current.take()?;
        let frames = ep.rows.modes.len() as u64;
        drop(ep.video);
        let _ = std::fs::remove_file(&ep.video_tmp);
        Some(frames)
    }

    /// Finishes the open episode: its video, data rows and episode row are
    /// written and published, then `stats.json` and `info.json`. An empty
    /// episode is discarded (`Ok(None)`); on an error the episode's files
    /// are removed and the dataset stays as it was.
    pub fn end_episode(&mut self) -> Result<Option<EpisodeSummary>, DatasetError> {
        let Some(Episode {
            index: e,
            video,
            video_tmp,
            rows,
        }) = self.current.take()
        else {
            return Err(DatasetError::Sequence("no episode is open"));
        };
        let n = rows.modes.len() as u64;
        if n == 0 {
            drop(video);
            let _ = std::fs::remove_file(&video_tmp);
            return Ok(None);
        }
        let paths = [
            self.dir.join(fill(VIDEO_PATH, e)),
            self.dir.join(fill(DATA_PATH, e)),
            self.dir.join(fill(EPISODES_PATH, e)),
        ];
        if let Err(err) = self.write_episode(e, &rows, video, &video_tmp, &paths) {
            for p in [video_tmp, tmp_of(&paths[1]), tmp_of(&paths[2])] {
                let _ = std::fs::remove_file(p);
            }
            return Err(err);
        }
        self.episodes += 1;
        self.frames += n;
        let first = self.frames - n;
        self.stats[0].1.merge(&rows.state_stats);
        self.stats[1].1.merge(&rows.action_stats);
        for i in 0..n {
            let values = [
                rows.modes[i as usize] as f64,
                f64::from(self.timestamp(i)),
                i as f64,
                e as f64,
                (first + i) as f64,
                0.0,
            ];
            for (k, v) in values.into_iter().enumerate() {
                self.stats[2 + k].1.push([v]);
            }
        }
        self.image_stats.merge(&rows.image);
        self.write_json("meta/stats.json", &self.stats())?;
        self.write_json("meta/info.json", &self.info())?;
        Ok(Some(EpisodeSummary {
            index: e,
            frames: n,
        }))
    }

    /// `frame_index / fps` as float32.
    fn timestamp(&self, frame_index: u64) -> f32 {
        (frame_index as f64 / f64::from(self.config.fps)) as f32
    }

    /// Finishes the video, writes the data and episode tables, and
    /// publishes the three (video, data, episode row); `paths` are their
    /// final names.
    fn write_episode(
        &self,
        e: u64,
        rows: &Rows,
        video: VideoWriter<File>,
        video_tmp: &Path,
        paths: &[PathBuf; 3],
    ) -> Result<(), DatasetError> {
        let [video_path, data_path, meta_path] = paths;
        let n = rows.modes.len();
        let (file, frames) = video.finish().map_err(|source| DatasetError::Video {
            path: video_path.clone(),
            source,
        })?;
        drop(file);
        debug_assert_eq!(frames as usize, n);
        let first = self.frames as i64;
        let timestamps: Vec<f32> = (0..n as u64).map(|i| self.timestamp(i)).collect();
        let frame_index: Vec<i64> = (0..n as i64).collect();
        let episode_index = vec![e as i64; n];
        let index: Vec<i64> = (first..first + n as i64).collect();
        let task_index = vec![0i64; n];
        let data = [
            (
                "observation.state",
                Column::F32List {
                    values: &rows.states,
                    width: PROPRIO_WIDTH,
                },
            ),
            (
                "action",
                Column::F32List {
                    values: &rows.actions,
                    width: NUM_JOINTS,
                },
            ),
            ("control_mode", Column::I64(&rows.modes)),
            ("timestamp", Column::F32(&timestamps)),
            ("frame_index", Column::I64(&frame_index)),
            ("episode_index", Column::I64(&episode_index)),
            ("index", Column::I64(&index)),
            ("task_index", Column::I64(&task_index)),
        ];
        let (chunk, file_index) = ((e / CHUNKS_SIZE) as i64, (e % CHUNKS_SIZE) as i64);
        let vkey = |k: &str| format!("videos/{WRIST_KEY}/{k}");
        let names = [
            vkey("chunk_index"),
            vkey("file_index"),
            vkey("from_timestamp"),
            vkey("to_timestamp"),
        ];
        let tasks = [vec![self.config.task.clone()]];
        let to_timestamp = [n as f64 / f64::from(self.config.fps)];
        let meta = [
            ("episode_index", Column::I64(&[e as i64])),
            ("tasks", Column::StrList(&tasks)),
            ("length", Column::I64(&[n as i64])),
            ("data/chunk_index", Column::I64(&[chunk])),
            ("data/file_index", Column::I64(&[file_index])),
            ("dataset_from_index", Column::I64(&[first])),
            ("dataset_to_index", Column::I64(&[first + n as i64])),
            (names[0].as_str(), Column::I64(&[chunk])),
            (names[1].as_str(), Column::I64(&[file_index])),
            (names[2].as_str(), Column::F64(&[0.0])),
            (names[3].as_str(), Column::F64(&to_timestamp)),
            ("meta/episodes/chunk_index", Column::I64(&[chunk])),
            ("meta/episodes/file_index", Column::I64(&[file_index])),
        ];
        let data_tmp = self.write_parquet_tmp(data_path, &data, Vec::new())?;
        let meta_tmp = self.write_parquet_tmp(meta_path, &meta, Vec::new())?;
        publish(video_tmp, video_path)?;
        publish(&data_tmp, data_path)?;
        publish(&meta_tmp, meta_path)
    }

    fn write_tasks(&self) -> Result<(), DatasetError> {
        let pandas = json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "autograsp", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let task = [self.config.task.clone()];
        self.write_parquet(
            &self.dir.join("meta/tasks.parquet"),
            &[
                ("task_index", Column::I64(&[0])),
                ("__index_level_0__", Column::Str(&task)),
            ],
            vec![KeyValue::new("pandas".into(), pandas.to_string())],
        )
    }

    /// Writes a parquet file under a temporary name and publishes it.
    fn write_parquet(
        &self,
        path: &Path,
        columns: &[(&str, Column<'_>)],
        metadata: Vec<KeyValue>,
    ) -> Result<(), DatasetError> {
        let tmp = self.write_parquet_tmp(path, columns, metadata)?;
        publish(&tmp, path)
    }

    /// Writes the parquet file for `path` under its temporary name, which
    /// it returns.
    fn write_parquet_tmp(
        &self,
        path: &Path,
        columns: &[(&str, Column<'_>)],
        metadata: Vec<KeyValue>,
    ) -> Result<PathBuf, DatasetError> {
        if let Some(parent) = path.parent() {
            ensure_dir(parent)?;
        }
        let tmp = tmp_of(path);
        let file = create_new(&tmp)?;
        let out = std::io::BufWriter::new(file);
        if let Err(e) = table::write_table(out, columns, metadata).and_then(|w| {
            w.into_inner()
                .map(drop)
                .map_err(|e| parquet::errors::ParquetError::External(Box::new(e.into_error())))
        }) {
            let _ = std::fs::remove_file(&tmp);
            return Err(DatasetError::Parquet {
                path: path.to_path_buf(),
                reason: e.to_string(),
            });
        }
        Ok(tmp)
    }

    /// Writes `rel` (JSON) under a temporary name, then renames it over
    /// the file of that name this writer made before (if any).
    fn write_json(&self, rel: &str, value: &Value) -> Result<(), DatasetError> {
        let path = self.dir.join(rel);
        let tmp = tmp_of(&path);
        let bytes = serde_json::to_vec_pretty(value).map_err(|e| DatasetError::Io {
            path: path.clone(),
            source: std::io::Error::other(e),
        })?;
        let mut f = create_new(&tmp)?;
        f.write_all(&bytes)
            .and_then(|()| f.flush())
            .map_err(io_err(&tmp))?;
        drop(f);
        std::fs::rename(&tmp, &path).map_err(io_err(&path))
    }
}
