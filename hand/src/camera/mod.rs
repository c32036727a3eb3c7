//! The wrist camera (`--camera DEV`): a V4L2 capture device through the
//! `linuxvideo` crate (pure Rust, no libv4l or bindgen), MJPEG or YUYV,
//! at `--camera-size WxH` (or the driver's default), on a capture thread
//! of its own that always keeps the newest frame with its capture time.
//!
//! [`CameraSource`] is the control loop's [`FrameSource`]: each call hands
//! over the newest frame not handed over before, converted to RGB8 at the
//! model's size, waiting at most [`FRAME_TIMEOUT`] for one (the loop's
//! frame thread waits, never the tick). [`CameraCounts`] says how many
//! frames were captured, dropped (replaced by a newer one before the loop
//! took them), late (more than 1.5 frame intervals after the previous
//! one) and failed (a buffer that would not convert).
//!
//! Refused with one error line: a missing path, a path that is not a
//! character device (a regular file, a directory, a FIFO), a character
//! device that is not a V4L2 capture device (e.g. `/dev/null`), and a
//! camera that offers neither MJPEG nor YUYV.

pub mod convert;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use autograsp_loaders::RgbFrame;
use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::{BufType, CapabilityFlags, Device};
use thiserror::Error;

use crate::scene::{FrameSource, SceneError};

/// Longest wait for a new frame before [`CameraSource`] reports a failed
/// frame (the loop keeps the previous one).
pub const FRAME_TIMEOUT: Duration = Duration::from_secs(1);

/// Errors of the camera.
#[derive(Debug, Error)]
pub enum CameraError {
    /// Nothing at the path.
    #[error("camera {0}: no such device")]
    Missing(PathBuf),
    /// The path is not a character device.
    #[error("camera {path}: not a camera (it is {kind})")]
    NotADevice {
        /// The path.
        path: PathBuf,
        /// What it is.
        kind: &'static str,
    },
    /// A character device that is not a V4L2 video capture device.
    #[error("camera {path}: not a V4L2 video capture device ({reason})")]
    NotACamera {
        /// The path.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The camera offers neither MJPEG nor YUYV.
    #[error("camera {path}: unsupported formats {offered} (autograsp reads MJPEG or YUYV)")]
    UnsupportedFormat {
        /// The path.
        path: PathBuf,
        /// What it offers.
        offered: String,
    },
    /// The camera could not be set up or read.
    #[error("camera {path}: {what}")]
    Io {
        /// The path.
        path: PathBuf,
        /// What failed.
        what: String,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A `--camera-size` that is not `WxH`.
    #[error("invalid --camera-size {0:?}: expected WxH, e.g. 640x480 (each side 1 to 8192)")]
    Size(String),
    /// A buffer that does not convert.
    #[error("camera buffer: {0}")]
    Buffer(String),
    /// No new frame in time.
    #[error("camera {0}: no frame for {1:?}")]
    Timeout(PathBuf, Duration),
}

impl From<CameraError> for SceneError {
    fn from(e: CameraError) -> Self {
        SceneError::Camera(Box::new(e))
    }
}

/// Parses `WxH` (e.g. `640x480`).
pub fn parse_size(text: &str) -> Result<(u32, u32), CameraError> {
    let bad = || CameraError::Size(text.into());
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(bad)?;
    let side = |s: &str| {
        s.trim()
            .parse::<u32>()
            .ok()
            .filter(|v| (1..=convert::MAX_CAMERA_SIDE as u32).contains(v))
    };
    Ok((side(w).ok_or_else(bad)?, side(h).ok_or_else(bad)?))
}

/// What the capture thread counted (shared, read at any time).
#[derive(Debug, Clone, Default)]
pub struct CameraCounts(Arc<[AtomicU64; 4]>);

impl CameraCounts {
    fn add(&self, i: usize) {
        self.0[i].fetch_add(1, Ordering::Relaxed);
    }
    /// Frames captured.
    pub fn captured(&self) -> u64 {
        self.0[0].load(Ordering::Relaxed)
    }
    /// Frames replaced by a newer one before the loop took them.
    pub fn dropped(&self) -> u64 {
        self.0[1].load(Ordering::Relaxed)
    }
    /// Frames that came more than 1.5 intervals after the previous one.
    pub fn late(&self) -> u64 {
        self.0[2].load(Ordering::Relaxed)
    }
    /// Buffers that failed to convert (skipped).
    pub fn failed(&self) -> u64 {
        self.0[3].load(Ordering::Relaxed)
    }
}

impl std::fmt::Display for CameraCounts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "camera captured={} dropped={} late={} failed={}",
            self.captured(),
            self.dropped(),
            self.late(),
            self.failed()
        )
    }
}

/// The newest frame, its sequence number and capture time.
#[derive(Default)]
struct Slot {
    frame: Option<(u64, Instant, RgbFrame)>,
    /// The sequence number the loop took last.
    taken: u64,
    ended: Option<String>,
}

/// Checks what is at `path` before anything opens it: a character device,
/// or one error naming what it is.
fn check_node(path: &Path) -> Result<(), CameraError> {
    use std::os::unix::fs::FileTypeExt;
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(CameraError::Missing(path.into()));
        }
        Err(source) => {
            return Err(CameraError::Io {
                path: path.into(),
                what: "cannot inspect it".into(),
                source,
            });
        }
    };
    let t = meta.file_type();
    let kind = if t.is_char_device() {
        return Ok(());
    } else if t.is_dir() {
        "a directory"
    } else if t.is_file() {
        "a regular file"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_block_device() {
        "a block device"
    } else {
        "not a device"
    };
    Err(CameraError::NotADevice {
        path: path.into(),
        kind,
    })
}

/// A V4L2 camera as the loop's frame source.
pub struct CameraSource {
    path: PathBuf,
    width: usize,
    height: usize,
    slot: Arc<(Mutex<Slot>, Condvar)>,
    last_seq: u64,
    counts: CameraCounts,
    halt: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    format: String,
}

impl std::fmt::Debug for CameraSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraSource")
            .field("path", &self.path)
            .field("format", &self.format)
            .finish()
    }
}

impl CameraSource {
    /// Opens `path`, negotiates MJPEG (preferred) or YUYV at `size` (the
    /// driver's nearest; `None`: its current size), and starts capturing;
    /// frames are handed over at `width×height` (the model's).
    pub fn open(
        path: impl AsRef<Path>,
        size: Option<(u32, u32)>,
        width: usize,
        height: usize,
    ) -> Result<Self, CameraError> {
        let path = path.as_ref().to_path_buf();
        check_node(&path)?;
        let not_camera = |e: std::io::Error| CameraError::NotACamera {
            path: path.clone(),
            reason: e.to_string(),
        };
        let device = Device::open(&path).map_err(not_camera)?;
        let caps = device.capabilities().map_err(not_camera)?;
        if !caps
            .device_capabilities()
            .contains(CapabilityFlags::VIDEO_CAPTURE)
        {
            return Err(CameraError::NotACamera {
                path,
                reason: "it has no video capture capability".into(),
            });
        }
        let offered: Vec<PixelFormat> = device
            .formats(BufType::VIDEO_CAPTURE)
            .filter_map(|f| f.ok().map(|f| f.pixel_format()))
            .collect();
        let pixel = [PixelFormat::MJPG, PixelFormat::JPEG, PixelFormat::YUYV]
            .into_iter()
            .find(|p| offered.contains(p))
            .ok_or_else(|| CameraError::UnsupportedFormat {
                path: path.clone(),
                offered: format!("{offered:?}"),
            })?;
        let io = |what: &str| {
            let (path, what) = (path.clone(), what.to_string());
            move |source| CameraError::Io { path, what, source }
        };
        let (w, h) = match size {
            Some(s) => s,
            None => {
                let cur = device
                    .format(BufType::VIDEO_CAPTURE)
                    .map_err(io("cannot read its format"))?;
                match cur {
                    linuxvideo::format::Format::VideoCapture(f) => (f.width(), f.height()),
                    _ => (640, 480),
                }
            }
        };
        let capture = device
            .video_capture(PixFormat::new(w, h, pixel))
            .map_err(io("cannot set the capture format"))?;
        let got = capture.format();
        let (got_pixel, got_w, got_h, got_stride) = (
            got.pixel_format(),
            got.width() as usize,
            got.height() as usize,
            got.bytes_per_line() as usize,
        );
        if got_pixel != pixel {
            return Err(CameraError::UnsupportedFormat {
                path,
                offered: format!("{got_pixel:?} (after negotiation)"),
            });
        }
        let format = format!("{pixel:?} {got_w}x{got_h}");
        let stream = capture
            .into_stream()
            .map_err(io("cannot start streaming"))?;
        tracing::info!("camera {}: {format}", path.display());
        let slot = Arc::new((Mutex::new(Slot::default()), Condvar::new()));
        let counts = CameraCounts::default();
        let halt = Arc::new(AtomicBool::new(false));
        let ctx = Capture {
            path: path.clone(),
            pixel,
            src: (got_w, got_h, got_stride),
            dst: (width, height),
            slot: Arc::clone(&slot),
            counts: counts.clone(),
            halt: Arc::clone(&halt),
        };
        let thread = std::thread::Builder::new()
            .name("camera".into())
            .spawn(move || ctx.run(stream))
            .map_err(io("cannot start the capture thread"))?;
        Ok(CameraSource {
            path,
            width,
            height,
            slot,
            last_seq: 0,
            counts,
            halt,
            thread: Some(thread),
            format,
        })
    }

    /// The counters (shared with the capture thread).
    pub fn counts(&self) -> CameraCounts {
        self.counts.clone()
    }

    /// The negotiated format, e.g. `MJPG 640x480`.
    pub fn format(&self) -> &str {
        &self.format
    }
}

impl Drop for CameraSource {
    fn drop(&mut self) {
        self.halt.store(true, Ordering::Relaxed);
        // The capture thread may sit in a blocking dequeue; it ends at the
        // next frame. It is not joined, so a stuck camera cannot hold up
        // the end of a run.
        drop(self.thread.take());
    }
}

impl FrameSource for CameraSource {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, _step: u64, _t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        let (lock, cv) = &*self.slot;
        let deadline = Instant::now() + FRAME_TIMEOUT;
        let mut g = lock.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some((seq, _, frame)) = &g.frame
                && *seq != self.last_seq
            {
                self.last_seq = *seq;
                let frame = frame.clone();
                g.taken = self.last_seq;
                return Ok(Some(frame));
            }
            if let Some(why) = &g.ended {
                return Err(CameraError::Buffer(format!("capture stopped: {why}")).into());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(CameraError::Timeout(self.path.clone(), FRAME_TIMEOUT).into());
            }
            g = cv
                .wait_timeout(g, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

/// One camera shared by several runs (`collect` runs the loop once per
/// episode): each run's frame thread takes its frames in turn.
#[derive(Debug, Clone)]
pub struct SharedCamera(Arc<Mutex<CameraSource>>, (usize, usize), CameraCounts);

impl SharedCamera {
    /// Shares `camera`.
    pub fn new(camera: CameraSource) -> Self {
        let (size, counts) = (camera.size(), camera.counts());
        SharedCamera(Arc::new(Mutex::new(camera)), size, counts)
    }

    /// The camera's counters.
    pub fn counts(&self) -> CameraCounts {
        self.2.clone()
    }
}

impl FrameSource for SharedCamera {
    fn size(&self) -> (usize, usize) {
        self.1
    }

    fn next_frame(&mut self, step: u64, t: Duration) -> Result<Option<RgbFrame>, SceneError> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .next_frame(step, t)
    }
}

/// The capture thread's state.
struct Capture {
    path: PathBuf,
    pixel: PixelFormat,
    src: (usize, usize, usize),
    dst: (usize, usize),
    slot: Arc<(Mutex<Slot>, Condvar)>,
    counts: CameraCounts,
    halt: Arc<AtomicBool>,
}

impl Capture {
    fn convert(&self, buf: &[u8]) -> Result<RgbFrame, CameraError> {
        let (w, h, stride) = self.src;
        let frame = if self.pixel == PixelFormat::YUYV {
            convert::yuyv_to_rgb(buf, w, h, stride)?
        } else {
            convert::mjpeg_to_rgb(&self.path, buf)?
        };
        Ok(convert::to_model_size(frame, self.dst.0, self.dst.1))
    }

    fn run(self, mut stream: linuxvideo::stream::ReadStream) {
        let mut seq = 0u64;
        let mut last_at: Option<Instant> = None;
        let mut interval: Option<Duration> = None;
        while !self.halt.load(Ordering::Relaxed) {
            let got = stream.dequeue(|view| {
                let at = Instant::now();
                if view.is_error() {
                    return Ok(Err(CameraError::Buffer(
                        "the driver flagged the buffer".into(),
                    )));
                }
                Ok(self.convert(&view).map(|f| (f, at)))
            });
            let (frame, at) = match got {
                Ok(Ok(v)) => v,
                Ok(Err(e)) => {
                    self.counts.add(3);
                    tracing::debug!("{e}");
                    continue;
                }
                Err(e) => {
                    let (lock, cv) = &*self.slot;
                    lock.lock().unwrap_or_else(|p| p.into_inner()).ended = Some(e.to_string());
                    cv.notify_all();
                    tracing::error!("camera {}: capture stopped: {e}", self.path.display());
                    return;
                }
            };
            self.counts.add(0);
            if let Some(prev) = last_at {
                let gap = at.duration_since(prev);
                // The nominal interval: the shortest gap seen so far.
                let nominal = *interval.get_or_insert(gap);
                interval = Some(nominal.min(gap));
                if gap > nominal.mul_f64(1.5) {
                    self.counts.add(2);
                }
            }
            last_at = Some(at);
            seq += 1;
            let (lock, cv) = &*self.slot;
            let mut g = lock.lock().unwrap_or_else(|p| p.into_inner());
            if g.frame.as_ref().is_some_and(|(old, _, _)| *old > g.taken) {
                self.counts.add(1);
            }
            g.frame = Some((seq, at, frame));
            drop(g);
            cv.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("640x480").unwrap(), (640, 480));
        assert_eq!(parse_size("320X240").unwrap(), (320, 240));
        for bad in ["640", "x480", "0x480", "640x", "99999x2", "-1x2", "axb"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn non_camera_paths_are_one_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("frame.jpg");
        std::fs::write(&file, b"x").unwrap();
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let cases: [(&Path, &str); 5] = [
            (Path::new("/dev/video-autograsp-missing"), "no such device"),
            (dir.path(), "a directory"),
            (&file, "a regular file"),
            (&fifo, "a FIFO"),
            (Path::new("/dev/null"), "not a V4L2 video capture device"),
        ];
        for (path, want) in cases {
            let e = CameraSource::open(path, None, 320, 240).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(want), "{}: {msg}", path.display());
            assert!(!msg.contains('\n'), "one line: {msg}");
        }
    }
}
