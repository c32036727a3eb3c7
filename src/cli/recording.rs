//! Reading a recording directory (`run --record` / `demo --record`, laid
//! out as `autograsp_hand::recording` declares) for `report` and `replay`:
//! tolerant of a crash (missing, truncated or corrupt lines are skipped and
//! counted), bounded in size.

use std::io::{BufRead, BufReader, Read};
use std::path::{Component, Path, PathBuf};

use anyhow::Context;
use autograsp_loaders::bounded::{open_regular, read_bounded};
use autograsp_loaders::frame::MAX_FRAME_FILE_BYTES;

pub use autograsp_hand::recording::{
    Chunk, FORCES, FORMAT, JOINTS, META_FILE, Meta, PROPRIO_WIDTH, STEPS_FILE, Step, VERSION,
};

/// Longest `steps.jsonl` line read (longer ones are skipped).
const MAX_LINE: usize = 1 << 20;
/// Most step lines read (about 3.7 hours at 30 Hz).
const MAX_STEPS: usize = 400_000;
/// Largest `meta.json` read.
const MAX_META: u64 = 1 << 20;

/// A recording read from disk.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The directory.
    pub dir: PathBuf,
    /// `meta.json` (default when missing or unreadable).
    pub meta: Meta,
    /// Why `meta.json` could not be used, if so.
    pub meta_problem: Option<String>,
    /// The valid step lines, sorted by step, one per step.
    pub steps: Vec<Step>,
    /// Lines skipped: unparsable, truncated, invalid or duplicated.
    pub skipped_lines: usize,
}

impl Recording {
    /// Read `dir/meta.json` and `dir/steps.jsonl`. Only a missing or
    /// unreadable `steps.jsonl` is an error.
    pub fn open(dir: &Path) -> anyhow::Result<Recording> {
        anyhow::ensure!(
            dir.is_dir(),
            "recording {} is not a directory",
            dir.display()
        );
        let meta_path = dir.join(META_FILE);
        let (meta, meta_problem) = match read_meta(&meta_path) {
            Ok(m) => (m, None),
            Err(e) => (Meta::default(), Some(format!("{e:#}"))),
        };
        check_version(&meta_path, &meta)?;
        let path = dir.join(STEPS_FILE);
        let file = open_regular(&path, "recording's steps.jsonl")?;
        let mut reader = BufReader::new(file);
        let mut steps: Vec<Step> = Vec::new();
        let mut skipped = 0usize;
        let mut line = Vec::new();
        loop {
            line.clear();
            let n = (&mut reader)
                .take(MAX_LINE as u64 + 1)
                .read_until(b'\n', &mut line)
                .with_context(|| format!("cannot read {}", path.display()))?;
            if n == 0 {
                break;
            }
            if line.len() > MAX_LINE && line.last() != Some(&b'\n') {
                // Too long: skip to the end of this line.
                skipped += 1;
                let mut rest = Vec::new();
                loop {
                    rest.clear();
                    let m = (&mut reader)
                        .take(MAX_LINE as u64)
                        .read_until(b'\n', &mut rest)
                        .with_context(|| format!("cannot read {}", path.display()))?;
                    if m == 0 || rest.last() == Some(&b'\n') {
                        break;
                    }
                }
                continue;
            }
            if line.iter().all(|b| b.is_ascii_whitespace()) {
                continue;
            }
            match serde_json::from_slice::<Step>(&line) {
                Ok(s) if s.valid() => {
                    if steps.len() >= MAX_STEPS {
                        anyhow::bail!(
                            "{} has more than {MAX_STEPS} steps, the most read",
                            path.display()
                        );
                    }
                    steps.push(s);
                }
                _ => skipped += 1,
            }
        }
        steps.sort_by_key(|s| s.step);
        let before = steps.len();
        steps.dedup_by_key(|s| s.step);
        skipped += before - steps.len();
        Ok(Recording {
            dir: dir.to_path_buf(),
            meta,
            meta_problem,
            steps,
            skipped_lines: skipped,
        })
    }

    /// The step line for `step`, if recorded.
    pub fn step(&self, step: u64) -> Option<&Step> {
        self.steps
            .binary_search_by_key(&step, |s| s.step)
            .ok()
            .map(|i| &self.steps[i])
    }

    /// The control rate: `meta.json`'s, else from the step times.
    pub fn hz(&self) -> Option<f64> {
        if let Some(hz) = self.meta.hz.filter(|h| h.is_finite() && *h > 0.0) {
            return Some(hz);
        }
        let (a, b) = (self.steps.first()?, self.steps.last()?);
        let dt = b.t - a.t;
        (b.step > a.step && dt > 0.0).then(|| (b.step - a.step) as f64 / dt)
    }

    /// The chunk predicted from step `from`'s observation, if it arrived.
    pub fn chunk_from(&self, from: u64) -> Option<&Chunk> {
        // It arrives at `from` or later.
        let start = self.steps.partition_point(|s| s.step < from);
        self.steps[start..]
            .iter()
            .filter_map(|s| s.chunk.as_ref())
            .find(|c| c.from_step == from)
    }

    /// The frame file of `step` inside the directory (the recorded
    /// relative path, refused when it leaves the directory).
    pub fn frame_path(&self, step: &Step) -> PathBuf {
        let default = autograsp_hand::recording::frame_path(step.step);
        let rel = step
            .frame
            .as_deref()
            .filter(|f| {
                Path::new(f)
                    .components()
                    .all(|c| matches!(c, Component::Normal(_)))
            })
            .unwrap_or(&default);
        self.dir.join(rel)
    }
}

/// A recording of another format or version is refused: its fields may
/// mean something else. A `meta.json` that is missing, or lacks the keys
/// (a run that crashed before writing it), is read as version 1.
fn check_version(path: &Path, meta: &Meta) -> anyhow::Result<()> {
    if let Some(format) = &meta.format {
        anyhow::ensure!(
            format.as_str() == Some(FORMAT),
            "{}: format {format} is not a recording of this autograsp (expected \"{FORMAT}\")",
            path.display()
        );
    }
    if let Some(version) = &meta.version {
        anyhow::ensure!(
            version.as_u64() == Some(u64::from(VERSION)),
            "{}: recording version {version} is not supported (this autograsp reads version {VERSION})",
            path.display()
        );
    }
    Ok(())
}

fn read_meta(path: &Path) -> anyhow::Result<Meta> {
    let bytes = read_bounded(path, MAX_META, "recording's meta.json")?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not valid JSON", path.display()))
}

/// Decode a recorded frame (PNG), bounded to `max_w × max_h` pixels;
/// `None` when it is missing, not a regular file or unreadable.
pub fn load_frame(path: &Path, max_w: u32, max_h: u32) -> Option<image::RgbImage> {
    let bytes = read_bounded(path, MAX_FRAME_FILE_BYTES, "image file").ok()?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .ok()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(max_w);
    limits.max_image_height = Some(max_h);
    limits.max_alloc = Some(256 << 20);
    reader.limits(limits);
    Some(reader.decode().ok()?.to_rgb8())
}

impl Recording {
    /// The `p×36` proprioception window the policy was given at `step`,
    /// rebuilt as the control loop's ring fills it: the sample before step
    /// 0 (`meta.initial_proprio`) then the samples recorded at the steps
    /// before `step`, the last `p` of them, padded at the front with the
    /// oldest. An error names what is missing.
    pub fn policy_window(&self, step: u64, p: usize) -> Result<Vec<[f32; PROPRIO_WIDTH]>, String> {
        check_history(p)?;
        let mut rows: Vec<[f32; PROPRIO_WIDTH]> = Vec::with_capacity(p);
        if step < p as u64 {
            let init = self
                .meta
                .initial_proprio
                .as_deref()
                .ok_or("meta.json has no initial_proprio (recorded by an older autograsp)")?;
            rows.push(to_row(init).ok_or_else(|| {
                format!(
                    "meta.json initial_proprio has {} finite values, expected {PROPRIO_WIDTH}",
                    init.len()
                )
            })?);
        }
        for s in step.saturating_sub(p as u64)..step {
            let line = self
                .step(s)
                .ok_or_else(|| format!("step {s} is not recorded"))?;
            rows.push(to_row(&line.proprio).ok_or_else(|| format!("step {s}: bad proprio"))?);
        }
        let first = rows[0];
        while rows.len() < p {
            rows.insert(0, first);
        }
        Ok(rows)
    }
}

fn check_history(p: usize) -> Result<(), String> {
    if p == 0 || p > 4096 {
        return Err(format!("history length {p} is not in 1..=4096"));
    }
    Ok(())
}

fn to_row(v: &[f32]) -> Option<[f32; PROPRIO_WIDTH]> {
    let row: [f32; PROPRIO_WIDTH] = v.try_into().ok()?;
    row.iter().all(|x| x.is_finite()).then_some(row)
}

/// SHA-256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> anyhow::Result<String> {
    use sha2::{Digest, Sha256};
    let mut file = open_regular(path, "checkpoint")?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file
            .read(&mut buf)
            .with_context(|| format!("cannot read {} to hash it", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// The checkpoint's digest for `meta.json` when the run records (`None`
/// without a recording or a checkpoint file).
pub fn digest_for_record(
    checkpoint: Option<&PathBuf>,
    record: &Option<PathBuf>,
) -> anyhow::Result<Option<String>> {
    match (checkpoint, record) {
        (Some(path), Some(_)) => Ok(Some(sha256_file(path)?)),
        _ => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autograsp_hand::control::ProprioHistory;

    fn step(s: u64) -> Step {
        Step {
            step: s,
            t: s as f64 / 30.0,
            frame: None,
            proprio: vec![s as f32; PROPRIO_WIDTH],
            proprio_fresh: true,
            chunk: None,
            command: None,
            deadline_miss: false,
            link: "up".into(),
        }
    }

    /// The rebuilt window is the control loop's ring at every step, before
    /// and after it fills.
    #[test]
    fn policy_window_matches_the_loops_history() {
        let p = 4;
        let rec = Recording {
            dir: PathBuf::from("."),
            meta: Meta {
                initial_proprio: Some(vec![-1.0; PROPRIO_WIDTH]),
                ..Meta::default()
            },
            meta_problem: None,
            steps: (0..10).map(step).collect(),
            skipped_lines: 0,
        };
        let mut ring = ProprioHistory::new(p);
        ring.push([-1.0; PROPRIO_WIDTH]);
        for s in 0..10u64 {
            let want = ring.window().unwrap();
            let got: Vec<f32> = rec
                .policy_window(s, p)
                .unwrap()
                .iter()
                .flatten()
                .copied()
                .collect();
            assert_eq!(got, want, "step {s}");
            ring.push([s as f32; PROPRIO_WIDTH]);
        }
        // A missing step is named.
        let mut gap = rec.clone();
        gap.steps.remove(5);
        assert!(gap.policy_window(7, p).unwrap_err().contains("step 5"));
    }
}
