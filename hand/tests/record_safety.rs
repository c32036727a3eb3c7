//! The recorder cannot be turned against the host: it refuses symlinked,
//! non-empty or non-directory targets, never writes through a planted
//! symlink nor over a file it did not create, and reports a full disk.

use std::os::unix::fs::symlink;
use std::path::Path;

use autograsp_hand::control::{RecordError, RecordStorage, Recorder, RecordingMeta, StepRecord};

fn meta() -> RecordingMeta {
    RecordingMeta {
        format: "autograsp-recording",
        version: 1,
        hz: 30.0,
        joint_names: autograsp_hand::protocol::JOINT_NAMES,
        history: 2,
        chunk: 2,
        proprio_width: 36,
        image_width: 4,
        image_height: 2,
        ensemble_m: 0.01,
        reply_variant: "V1".into(),
        force_offsets: vec![0.0; 30],
        started_unix_ms: 0,
        device: "test".into(),
        units: Default::default(),
        checkpoint_sha256: None,
        latent: vec![0.0; 4],
        initial_proprio: vec![0.0; 36],
    }
}

fn step(n: u64) -> StepRecord {
    StepRecord {
        step: n,
        t: n as f64 / 30.0,
        frame: Recorder::frame_name(n),
        proprio: vec![0.0; 36],
        proprio_fresh: true,
        chunk: None,
        command: Some([1.0; 6]),
        deadline_miss: false,
        link: "up".into(),
        behind_horizon: false,
        mode: None,
    }
}

const RGB: [u8; 4 * 2 * 3] = [7; 24];

fn victim(dir: &Path) -> std::path::PathBuf {
    let v = dir.join("victim");
    std::fs::write(&v, b"host file").unwrap();
    v
}

fn refused(r: Result<Recorder, RecordError>) -> String {
    match r {
        Err(e @ RecordError::Unsafe { .. }) => e.to_string(),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn a_new_or_empty_directory_is_used() {
    let root = tempfile::tempdir().unwrap();
    let mut r = Recorder::create(root.path().join("a/b/new")).unwrap();
    r.write_meta(&meta()).unwrap();
    r.write_step(&step(0), &RGB, 4, 2).unwrap();
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let mut r = Recorder::create(&empty).unwrap();
    r.write_step(&step(0), &RGB, 4, 2).unwrap();
    assert!(empty.join("frames/000000.png").is_file());
    assert_eq!(r.steps_written(), 1);
}

#[test]
fn symlinked_non_empty_or_file_targets_are_refused() {
    let root = tempfile::tempdir().unwrap();
    let v = victim(root.path());
    // A symlink to an empty directory, and one to a file.
    let real = root.path().join("real");
    std::fs::create_dir(&real).unwrap();
    let link = root.path().join("link");
    symlink(&real, &link).unwrap();
    assert!(refused(Recorder::create(&link)).contains("symbolic link"));
    let flink = root.path().join("flink");
    symlink(&v, &flink).unwrap();
    refused(Recorder::create(&flink));
    // A non-empty directory (without steps.jsonl) is not reused.
    let used = root.path().join("used");
    std::fs::create_dir(&used).unwrap();
    std::fs::write(used.join("notes.txt"), b"mine").unwrap();
    assert!(refused(Recorder::create(&used)).contains("not empty"));
    assert_eq!(std::fs::read(used.join("notes.txt")).unwrap(), b"mine");
    // A file.
    refused(Recorder::create(&v));
    assert_eq!(std::fs::read(&v).unwrap(), b"host file");
    assert!(std::fs::read_dir(&real).unwrap().next().is_none());
}

#[test]
fn planted_temporary_symlinks_are_not_followed() {
    let root = tempfile::tempdir().unwrap();
    let v = victim(root.path());
    let dir = root.path().join("rec");
    let mut r = Recorder::create(&dir).unwrap();
    // Someone plants links where the recorder writes its temporary files.
    symlink(&v, dir.join("meta.json.tmp")).unwrap();
    symlink(&v, dir.join("frames/000000.png.tmp")).unwrap();
    assert!(matches!(r.write_meta(&meta()), Err(RecordError::Io { .. })));
    assert!(matches!(
        r.write_step(&step(0), &RGB, 4, 2),
        Err(RecordError::Io { .. })
    ));
    assert_eq!(std::fs::read(&v).unwrap(), b"host file");
    assert!(!dir.join("meta.json").exists());
}

#[test]
fn a_planted_final_file_is_not_replaced() {
    let root = tempfile::tempdir().unwrap();
    let v = victim(root.path());
    let dir = root.path().join("rec");
    let mut r = Recorder::create(&dir).unwrap();
    symlink(&v, dir.join("frames/000000.png")).unwrap();
    std::fs::write(dir.join("meta.json"), b"planted").unwrap();
    assert!(r.write_step(&step(0), &RGB, 4, 2).is_err());
    assert!(r.write_meta(&meta()).is_err());
    assert_eq!(std::fs::read(&v).unwrap(), b"host file");
    assert_eq!(std::fs::read(dir.join("meta.json")).unwrap(), b"planted");
    assert!(
        std::fs::symlink_metadata(dir.join("frames/000000.png"))
            .unwrap()
            .file_type()
            .is_symlink()
    );
}

/// Writes fail with "no space left" after the first `budget` bytes.
struct Full {
    budget: usize,
}

struct FullFile {
    left: usize,
}

impl std::io::Write for FullFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if buf.len() > self.left {
            return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
        }
        self.left -= buf.len();
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl RecordStorage for Full {
    fn create_new(&self, _path: &Path) -> std::io::Result<Box<dyn std::io::Write + Send>> {
        Ok(Box::new(FullFile { left: self.budget }))
    }
}

#[test]
fn a_full_disk_is_an_error_naming_the_file_once() {
    let root = tempfile::tempdir().unwrap();
    let mut r =
        Recorder::create_with(root.path().join("rec"), Box::new(Full { budget: 10 })).unwrap();
    let e = r.write_step(&step(0), &RGB, 4, 2).unwrap_err();
    let chain = autograsp_hand::control::error_chain(&e);
    assert!(chain.contains("000000.png.tmp"), "{chain}");
    // The cause appears once.
    let cause = std::io::Error::from(std::io::ErrorKind::StorageFull).to_string();
    assert_eq!(chain.matches(&cause).count(), 1, "{chain}");
}
