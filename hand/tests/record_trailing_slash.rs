//! `--record link/`: a symbolic link named with a trailing slash is refused
//! like any symbolic link, and nothing is created in its target.

use std::os::unix::fs::symlink;

use autograsp_hand::control::{RecordError, Recorder};

#[test]
fn a_symlink_with_a_trailing_slash_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("elsewhere");
    std::fs::create_dir(&target).unwrap();
    let link = dir.path().join("link");
    symlink(&target, &link).unwrap();
    for name in ["link/", "link//", "link/."] {
        let path = dir.path().join(name);
        match Recorder::create(&path) {
            Err(e @ RecordError::Unsafe { .. }) => {
                assert!(e.to_string().contains("symbolic link"), "{name}: {e}")
            }
            other => panic!("{name}: expected a refusal, got {other:?}"),
        }
        assert!(
            std::fs::read_dir(&target).unwrap().next().is_none(),
            "{name}: nothing written into the link's target"
        );
    }
    // A real directory named with a trailing slash is still accepted.
    let real = dir.path().join("real");
    std::fs::create_dir(&real).unwrap();
    assert!(Recorder::create(dir.path().join("real/")).is_ok());
}
