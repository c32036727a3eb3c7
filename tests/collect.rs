//! `autograsp collect` as a user runs it: the scripted demonstrator on the
//! simulated hand into a LeRobot v3.0 dataset, read back with the parquet
//! reader; the bad-input paths as one error line.

use std::fs::File;
use std::path::Path;
use std::process::Command;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_autograsp"));
    c.env("AUTOGRASP_LOG", "warn");
    c
}

fn rows(path: &Path) -> Vec<Row> {
    let reader = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
    reader
        .get_row_iter(None)
        .unwrap()
        .map(|r| r.unwrap())
        .collect()
}

fn floats(row: &Row, name: &str) -> Vec<f32> {
    let (_, f) = row
        .get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .unwrap();
    match f {
        Field::ListInternal(l) => l
            .elements()
            .iter()
            .map(|f| match f {
                Field::Float(v) => *v,
                f => panic!("{f:?}"),
            })
            .collect(),
        f => panic!("{name}: {f:?}"),
    }
}

/// Summed calibrated force of the four fingers and the thumb.
fn force(state: &[f32]) -> f32 {
    state[6..].iter().sum()
}

#[test]
fn scripted_episodes_each_grasp_and_release() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let episodes = 3;
    let run = bin()
        .args([
            "collect",
            "--hand",
            "sim",
            "--synthetic",
            "--teleop",
            "scripted",
            "--seed",
            "5",
        ])
        .args(["--episodes", &episodes.to_string(), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(&format!("{episodes} episodes")), "{stdout}");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], episodes);
    assert_eq!(info["fps"], 30);
    let mut total = 0;
    for e in 0..episodes {
        let data = rows(&out.join(format!("data/chunk-000/file-{e:03}.parquet")));
        let ep = &rows(&out.join(format!("meta/episodes/chunk-000/file-{e:03}.parquet")))[0];
        let length = ep
            .get_column_iter()
            .find(|(n, _)| n.as_str() == "length")
            .map(|(_, f)| f.clone())
            .unwrap();
        assert_eq!(length, Field::Long(data.len() as i64));
        assert!(
            out.join(format!(
                "videos/observation.images.wrist/chunk-000/file-{e:03}.mp4"
            ))
            .is_file()
        );
        total += data.len();
        let actions: Vec<Vec<f32>> = data.iter().map(|r| floats(r, "action")).collect();
        let states: Vec<Vec<f32>> = data
            .iter()
            .map(|r| floats(r, "observation.state"))
            .collect();
        // A grasp: the fingers commanded closed and the sensors pressing.
        let grasp = actions
            .iter()
            .position(|a| a[0] > 40.0)
            .unwrap_or_else(|| panic!("episode {e}: no grasp"));
        let pressed = (grasp..states.len())
            .find(|&i| force(&states[i]) > 100.0)
            .unwrap_or_else(|| panic!("episode {e}: no force during the grasp"));
        // A release after it: commanded open, the hand open, no force.
        let release = (pressed..actions.len())
            .find(|&i| actions[i][0] < 1.0)
            .unwrap_or_else(|| panic!("episode {e}: no release"));
        let last = states.last().unwrap();
        assert!(
            last[0] < 20.0,
            "episode {e}: the hand ends open ({})",
            last[0]
        );
        assert!(
            force(last) < 50.0,
            "episode {e}: no force at the end ({})",
            force(last)
        );
        assert!(release > pressed && pressed >= grasp);
        // Every action within the joint ranges (the safety clamps).
        for a in &actions {
            assert!(
                a[..5].iter().all(|v| (0.0..=100.0).contains(v)) && (-100.0..=0.0).contains(&a[5])
            );
        }
    }
    assert_eq!(info["total_frames"], total);
}

#[test]
fn collect_refuses_bad_setups_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let taken = dir.path().join("taken");
    std::fs::create_dir(&taken).unwrap();
    std::fs::write(taken.join("x"), b"x").unwrap();
    let cases: [(&[&str], &str); 8] = [
        (
            &[
                "--hand",
                "/dev/ttyUSB9",
                "--synthetic",
                "--teleop",
                "scripted",
            ],
            "needs --synthetic --hand sim",
        ),
        (
            &["--hand", "sim", "--synthetic", "--teleop", "tcp:1:2"],
            "invalid --teleop source",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "keys",
                "--override",
                "keys",
            ],
            "cannot share the keyboard",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "scripted",
                "--episodes",
                "0",
            ],
            "--episodes 0",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "scripted",
                "--wait-seconds",
                "3..1",
            ],
            "expected 0.2 <= MIN <= MAX <= 10 seconds, found 3..1",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "scripted",
                "--wait-seconds",
                "NaN..2",
            ],
            "expected a number of seconds",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "keys",
                "--wait-seconds",
                "1..2",
            ],
            "--wait-seconds sets the scripted scene's wait",
        ),
        (
            &[
                "--hand",
                "sim",
                "--synthetic",
                "--teleop",
                "keys",
                "--grip-sag",
            ],
            "--grip-sag perturbs the scripted demonstrations",
        ),
    ];
    for (args, want) in cases {
        let out = bin()
            .arg("collect")
            .args(args)
            .arg("--out")
            .arg(dir.path().join("new"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
    // A wrist camera that is not one: one line, exit 2, no dataset.
    let file = dir.path().join("frame.jpg");
    std::fs::write(&file, b"x").unwrap();
    let cameras: [(&Path, &str); 4] = [
        (Path::new("/dev/null"), "not a V4L2 video capture device"),
        (dir.path(), "it is a directory"),
        (&file, "it is a regular file"),
        (Path::new("/dev/video-autograsp-missing"), "no such device"),
    ];
    for (cam, want) in cameras {
        let out = bin()
            .args([
                "collect",
                "--hand",
                "sim",
                "--teleop",
                "udp:127.0.0.1:0",
                "--camera",
            ])
            .arg(cam)
            .arg("--out")
            .arg(dir.path().join("new"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{cam:?}: {err}");
        let last = err.trim().lines().last().unwrap_or_default().to_string();
        assert!(
            last.starts_with("error: camera") && last.contains(want),
            "{cam:?}: {err}"
        );
        assert_eq!(
            err.lines().filter(|l| l.starts_with("error")).count(),
            1,
            "{err}"
        );
    }
    let out = bin()
        .args([
            "collect",
            "--hand",
            "sim",
            "--synthetic",
            "--teleop",
            "scripted",
            "--out",
        ])
        .arg(&taken)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("not empty"), "{err}");
    assert!(
        !dir.path().join("new").exists(),
        "nothing created on a refused setup"
    );
}

/// `--grip-sag`: while the demonstrator holds the object on the table, the
/// touch readings drop under a command that still says "grip".
#[test]
fn a_grip_sag_lowers_the_touch_readings_under_a_held_command() {
    use autograsp_hand::teleop::scripted::EpisodeParams;
    // An episode whose sag is deep, comes early while the object is still
    // on the table, and is not hidden by a stall at the close.
    let seed = (0..10_000u64)
        .find(|&s| {
            let p = EpisodeParams::draw(s, 0).with_grip_sag(s, 0);
            p.grip_sag.is_some_and(|g| {
                g.depth_deg >= 10.0 && (0.3..0.6).contains(&g.start_s) && g.duration_s >= 0.5
            }) && p.stall_s[0] == 0.0
                && p.durations[1] >= 1.2
        })
        .expect("such an episode");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sag");
    let run = bin()
        .args([
            "collect",
            "--hand",
            "sim",
            "--synthetic",
            "--teleop",
            "scripted",
        ])
        .args([
            "--grip-sag",
            "--episodes",
            "1",
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let data = rows(&out.join("data/chunk-000/file-000.parquet"));
    let actions: Vec<Vec<f32>> = data.iter().map(|r| floats(r, "action")).collect();
    let states: Vec<Vec<f32>> = data
        .iter()
        .map(|r| floats(r, "observation.state"))
        .collect();
    let pressed = (0..states.len())
        .find(|&i| force(&states[i]) > 100.0)
        .expect("a grasp");
    // The next 0.9 s: the object still on the table, the command the grip.
    let window = pressed..(pressed + 27).min(states.len());
    let grip = actions[pressed][0];
    assert!(
        window.clone().all(|i| (actions[i][0] - grip).abs() < 0.5),
        "seed {seed}: the recorded command holds the grip"
    );
    let forces: Vec<f32> = window.map(|i| force(&states[i])).collect();
    let (lo, hi) = forces
        .iter()
        .fold((f32::MAX, 0f32), |(lo, hi), f| (lo.min(*f), hi.max(*f)));
    assert!(
        lo <= 0.55 * hi,
        "seed {seed}: the sag shows in the touch readings: {forces:?}"
    );
}
