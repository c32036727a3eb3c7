//! Camera frames for the control loop: a [`FrameSource`] trait, a
//! deterministic [`SyntheticScene`] (an object approaching the camera
//! centre, lifted and lowered) and [`DirectoryFrames`] (image files played
//! back in sorted order, one per step).

use std::path::{Path, PathBuf};
use std::time::Duration;

use autograsp_loaders::RgbFrame;
use thiserror::Error;

use crate::control::DEFAULT_HZ;

/// Errors from a frame source.
#[derive(Debug, Error)]
pub enum SceneError {
    /// The frame directory could not be listed.
    #[error("cannot list frame directory {path}")]
    ListDir {
        /// Directory.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The frame directory holds no PNG or JPEG file.
    #[error("no .png/.jpg/.jpeg frames in {0}")]
    Empty(PathBuf),
    /// A frame could not be decoded.
    #[error(transparent)]
    Load(#[from] autograsp_loaders::LoadError),
    /// The camera gave no usable frame.
    #[error(transparent)]
    Camera(Box<crate::camera::CameraError>),
}

/// Where the control loop's frames come from.
pub trait FrameSource: Send {
    /// Frame size produced, `(width, height)`.
    fn size(&self) -> (usize, usize);

    /// The frame for control step `step` at time `t` since the start;
    /// `Ok(None)` when the source is exhausted (the run ends).
    fn next_frame(&mut self, step: u64, t: Duration) -> Result<Option<RgbFrame>, SceneError>;
}

/// Phases of the synthetic scene's cycle, for tests and logs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenePhase {
    /// The object comes from the side toward the centre and grows.
    Approach,
    /// The object fills the centre of the view.
    Hold,
    /// The hand lifts: the table falls away in the image.
    Lift,
    /// The hand lowers the object back onto the table.
    Lower,
    /// The hand withdraws: the object shrinks away.
    Release,
}

/// A rendered wrist-camera scene: wall and table, and a shaded red ball
/// that approaches the image centre (0–4 s), stays (4–5 s), is lifted (the
/// table edge moves down, 5–7 s), lowered (7–9 s) and left (9–10 s), then
/// the cycle repeats. Frames depend only on time, so runs are repeatable.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    width: usize,
    height: usize,
    /// Length of one cycle.
    pub cycle: Duration,
    /// Control rate, used to turn steps into scene time.
    hz: f64,
}

impl SyntheticScene {
    /// A scene rendering `width×height` frames, stepping at `hz` (the
    /// control loop's default rate when `hz` is not positive).
    pub fn new(width: usize, height: usize, hz: f64) -> Self {
        SyntheticScene {
            width,
            height,
            cycle: Duration::from_secs(10),
            hz: if hz > 0.0 { hz } else { DEFAULT_HZ },
        }
    }

    /// Phase and its progress 0..1 at scene time `t_s`.
    pub fn phase_at(&self, t_s: f64) -> (ScenePhase, f64) {
        let cycle = self.cycle.as_secs_f64().max(1e-3);
        let u = (t_s.rem_euclid(cycle)) / cycle * 10.0;
        match u {
            u if u < 4.0 => (ScenePhase::Approach, u / 4.0),
            u if u < 5.0 => (ScenePhase::Hold, u - 4.0),
            u if u < 7.0 => (ScenePhase::Lift, (u - 5.0) / 2.0),
            u if u < 9.0 => (ScenePhase::Lower, (u - 7.0) / 2.0),
            u => (ScenePhase::Release, u - 9.0),
        }
    }

    /// Renders the frame at scene time `t_s`.
    pub fn render(&self, t_s: f64) -> RgbFrame {
        let (w, h) = (self.width, self.height);
        let (phase, s) = self.phase_at(t_s);
        let smooth = |x: f64| x * x * (3.0 - 2.0 * x);
        // Object centre (fractions of the frame), radius (fraction of height),
        // table edge (fraction of height from the top).
        let (cx, cy, r, edge) = match phase {
            ScenePhase::Approach => {
                let a = smooth(s);
                (0.15 + 0.35 * a, 0.7 - 0.2 * a, 0.06 + 0.22 * a, 0.55)
            }
            ScenePhase::Hold => (0.5, 0.5, 0.28, 0.55),
            ScenePhase::Lift => (0.5, 0.5, 0.28, 0.55 + 0.35 * smooth(s)),
            ScenePhase::Lower => (0.5, 0.5, 0.28, 0.9 - 0.35 * smooth(s)),
            ScenePhase::Release => {
                let a = smooth(s);
                (0.5, 0.5 + 0.1 * a, 0.28 - 0.14 * a, 0.55)
            }
        };
        let (cx, cy, r) = (cx * w as f64, cy * h as f64, r * h as f64);
        let edge = edge * h as f64;
        let mut data = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                let mut rgb = if fy < edge {
                    // Wall: pale blue-grey gradient.
                    let g = fy / edge.max(1.0);
                    [170.0 + 30.0 * g, 180.0 + 25.0 * g, 195.0 + 15.0 * g]
                } else {
                    // Table: wood with faint stripes.
                    let stripe = ((fx * 0.15 + fy * 0.05).sin() * 8.0).round();
                    [140.0 + stripe, 95.0 + stripe * 0.6, 60.0]
                };
                let (dx, dy) = ((fx - cx) / r.max(1.0), (fy - cy) / r.max(1.0));
                let d2 = dx * dx + dy * dy;
                if d2 <= 1.0 {
                    // Lambert-ish shading, light from the top left.
                    let nz = (1.0 - d2).sqrt();
                    let shade = (0.35 + 0.65 * (nz * 0.8 - dx * 0.3 - dy * 0.4)).clamp(0.15, 1.0);
                    rgb = [
                        210.0 * shade + 20.0,
                        40.0 * shade + 10.0,
                        35.0 * shade + 10.0,
                    ];
                }
                let i = (y * w + x) * 3;
                for c in 0..3 {
                    data[i + c] = rgb[c].clamp(0.0, 255.0) as u8;
                }
            }
        }
        RgbFrame {
            width: w,
            height: h,
            data,
        }
    }
}

impl FrameSource for SyntheticScene {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, step: u64, _t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        Ok(Some(self.render(step as f64 / self.hz)))
    }
}

/// PNG/JPEG files of a directory, in sorted file-name order, one per step,
/// resized to the model size; the run ends after the last one.
#[derive(Debug, Clone)]
pub struct DirectoryFrames {
    paths: Vec<PathBuf>,
    next: usize,
    width: usize,
    height: usize,
}

impl DirectoryFrames {
    /// Lists `dir` and prepares frames of `width×height`.
    pub fn open(dir: impl AsRef<Path>, width: usize, height: usize) -> Result<Self, SceneError> {
        let dir = dir.as_ref();
        let list_err = |source| SceneError::ListDir {
            path: dir.to_path_buf(),
            source,
        };
        let mut paths = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(list_err)? {
            let path = entry.map_err(list_err)?.path();
            let ext = path
                .extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase);
            if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) && path.is_file() {
                paths.push(path);
            }
        }
        if paths.is_empty() {
            return Err(SceneError::Empty(dir.to_path_buf()));
        }
        paths.sort();
        Ok(DirectoryFrames {
            paths,
            next: 0,
            width,
            height,
        })
    }

    /// Number of frames in the directory.
    pub fn len(&self) -> usize {
        self.paths.len()
    }

    /// Whether the directory holds no frame (never true once opened).
    pub fn is_empty(&self) -> bool {
        self.paths.is_empty()
    }
}

impl FrameSource for DirectoryFrames {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, _step: u64, _t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        let Some(path) = self.paths.get(self.next) else {
            return Ok(None);
        };
        self.next += 1;
        Ok(Some(autograsp_loaders::frame::load_frame(
            path,
            self.width,
            self.height,
        )?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_scene_phases_and_content() {
        let scene = SyntheticScene::new(80, 64, 30.0);
        assert_eq!(scene.phase_at(1.0).0, ScenePhase::Approach);
        assert_eq!(scene.phase_at(4.5).0, ScenePhase::Hold);
        assert_eq!(scene.phase_at(6.0).0, ScenePhase::Lift);
        assert_eq!(scene.phase_at(8.0).0, ScenePhase::Lower);
        assert_eq!(scene.phase_at(9.5).0, ScenePhase::Release);
        assert_eq!(scene.phase_at(11.0).0, ScenePhase::Approach);
        let red = |f: &RgbFrame| {
            f.data
                .chunks(3)
                .filter(|p| p[0] > 100 && p[1] < 80 && p[2] < 80)
                .count()
        };
        let far = scene.render(0.0);
        let near = scene.render(4.5);
        assert_eq!(far.data.len(), 80 * 64 * 3);
        assert!(red(&near) > 3 * red(&far), "object grows as it approaches");
        // Centre pixel is the object when held.
        let i = (32 * 80 + 40) * 3;
        assert!(near.data[i] > 100 && near.data[i + 1] < 80);
        // Deterministic.
        assert_eq!(scene.render(6.0), scene.render(6.0));
        assert_ne!(scene.render(5.0), scene.render(6.5), "lift moves the table");
    }

    #[test]
    fn directory_frames_sorted_and_resized() {
        let dir = tempfile::tempdir().unwrap();
        for (name, v) in [("b.png", 200u8), ("a.png", 10), ("c.txt", 0)] {
            let path = dir.path().join(name);
            if name.ends_with(".png") {
                image::RgbImage::from_pixel(16, 8, image::Rgb([v, v, v]))
                    .save(&path)
                    .unwrap();
            } else {
                std::fs::write(&path, b"x").unwrap();
            }
        }
        let mut src = DirectoryFrames::open(dir.path(), 8, 4).unwrap();
        assert_eq!(src.len(), 2);
        let a = src.next_frame(0, Duration::ZERO).unwrap().unwrap();
        assert_eq!((a.width, a.height, a.data[0]), (8, 4, 10));
        let b = src.next_frame(1, Duration::ZERO).unwrap().unwrap();
        assert_eq!(b.data[0], 200);
        assert!(src.next_frame(2, Duration::ZERO).unwrap().is_none());
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            DirectoryFrames::open(empty.path(), 8, 4),
            Err(SceneError::Empty(_))
        ));
    }
}
