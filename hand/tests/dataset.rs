//! The LeRobot v3.0 dataset writer, read back by a reader written here
//! from the published format (LeRobot's `lerobot/datasets/utils.py` and
//! `lerobot_dataset.py`: `meta/info.json`, `meta/tasks.parquet`,
//! `meta/episodes/*/*.parquet`, `data/*/*.parquet`, `videos/<key>/*/*.mp4`)
//! with the `parquet` crate's record reader, the `mp4` demuxer and the
//! OpenH264 decoder.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use autograsp_hand::dataset::{DatasetConfig, DatasetError, DatasetWriter, Step};
use autograsp_hand::scene::SyntheticScene;
use openh264::decoder::Decoder;
use openh264::formats::YUVSource;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use serde_json::Value;

const W: usize = 80;
const H: usize = 64;
const FPS: u32 = 30;

/// Mean absolute error per RGB value allowed between a recorded frame and
/// its decoded video frame (H.264 is lossy; 4:2:0 chroma and quantisation).
const MEAN_ABS_TOLERANCE: f64 = 4.0;
/// Lowest PSNR (dB) allowed for any frame.
const MIN_PSNR_DB: f64 = 30.0;

struct Recorded {
    frames: Vec<Vec<u8>>,
    states: Vec<[f32; 36]>,
    actions: Vec<[f32; 6]>,
    modes: Vec<i64>,
}

fn config() -> DatasetConfig {
    DatasetConfig {
        fps: FPS,
        width: W,
        height: H,
        task: "grasp the red ball".into(),
        robot_type: "psyonic_ability_hand".into(),
    }
}

/// Writes one episode of `n` steps from the synthetic scene (starting at
/// scene step `from`) and returns what was recorded.
fn record_episode(w: &mut DatasetWriter, from: u64, n: u64) -> Recorded {
    let scene = SyntheticScene::new(W, H, FPS as f64);
    let mut r = Recorded {
        frames: vec![],
        states: vec![],
        actions: vec![],
        modes: vec![],
    };
    w.begin_episode().unwrap();
    for i in 0..n {
        let s = from + i;
        let frame = scene.render(s as f64 / FPS as f64).data;
        let mut state = [0f32; 36];
        for (j, v) in state.iter_mut().enumerate() {
            *v = s as f32 * 0.5 + j as f32;
        }
        let action = [s as f32, 1.0, 2.0, 3.0, 4.0, -(s as f32)];
        let mode = (s % 4) as i64;
        w.push(&Step {
            frame: &frame,
            state: &state,
            action: &action,
            mode,
        })
        .unwrap();
        r.frames.push(frame);
        r.states.push(state);
        r.actions.push(action);
        r.modes.push(mode);
    }
    let done = w.end_episode().unwrap().unwrap();
    assert_eq!(done.frames, n);
    r
}

fn rows(
    path: &Path,
) -> (
    Vec<Row>,
    parquet::schema::types::TypePtr,
    Vec<(String, String)>,
) {
    let reader = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
    let meta = reader.metadata().file_metadata();
    let schema = meta.schema_descr().root_schema_ptr();
    let kv = meta
        .key_value_metadata()
        .map(|v| {
            v.iter()
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default();
    let rows = reader
        .get_row_iter(None)
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    (rows, schema, kv)
}

fn col<'a>(row: &'a Row, name: &str) -> &'a Field {
    row.get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .map(|(_, f)| f)
        .unwrap_or_else(|| panic!("no column {name}"))
}

fn long(row: &Row, name: &str) -> i64 {
    match col(row, name) {
        Field::Long(v) => *v,
        f => panic!("{name}: {f:?}"),
    }
}

fn floats(row: &Row, name: &str) -> Vec<f32> {
    match col(row, name) {
        Field::ListInternal(l) => l
            .elements()
            .iter()
            .map(|f| match f {
                Field::Float(v) => *v,
                f => panic!("{name}: {f:?}"),
            })
            .collect(),
        f => panic!("{name}: {f:?}"),
    }
}

/// Column name → (physical type, logical list or not) of a schema.
fn schema_of(schema: &parquet::schema::types::Type) -> BTreeMap<String, String> {
    schema
        .get_fields()
        .iter()
        .map(|f| {
            let kind = if f.is_group() {
                let element = &f.get_fields()[0].get_fields()[0];
                format!("list<{}>", element.get_physical_type())
            } else {
                f.get_physical_type().to_string()
            };
            (f.name().to_string(), kind)
        })
        .collect()
}

/// Decodes every frame of an MP4's first track: AVCC samples turned back
/// into Annex B (SPS and PPS from `avcC` before the first).
fn decode_mp4(path: &Path) -> (Vec<Vec<u8>>, Vec<u64>, u32) {
    let size = std::fs::metadata(path).unwrap().len();
    let mut mp4 =
        mp4::Mp4Reader::read_header(BufReader::new(File::open(path).unwrap()), size).unwrap();
    let (&id, track) = mp4.tracks().iter().next().unwrap();
    let timescale = track.timescale();
    let sps = track.sequence_parameter_set().unwrap().to_vec();
    let pps = track.picture_parameter_set().unwrap().to_vec();
    let count = mp4.sample_count(id).unwrap();
    let mut decoder = Decoder::new().unwrap();
    let (mut frames, mut times) = (Vec::new(), Vec::new());
    for s in 1..=count {
        let sample = mp4.read_sample(id, s).unwrap().unwrap();
        times.push(sample.start_time);
        let mut annexb = Vec::new();
        if s == 1 {
            for ps in [&sps, &pps] {
                annexb.extend_from_slice(&[0, 0, 0, 1]);
                annexb.extend_from_slice(ps);
            }
        }
        let mut b = &sample.bytes[..];
        while b.len() >= 4 {
            let n = u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as usize;
            annexb.extend_from_slice(&[0, 0, 0, 1]);
            annexb.extend_from_slice(&b[4..4 + n]);
            b = &b[4 + n..];
        }
        let yuv = decoder
            .decode(&annexb)
            .unwrap()
            .expect("a picture per sample");
        assert_eq!(yuv.dimensions(), (W, H));
        let mut rgb = vec![0u8; W * H * 3];
        yuv.write_rgb8(&mut rgb);
        frames.push(rgb);
    }
    (frames, times, timescale)
}

#[test]
fn dataset_reads_back_as_lerobot_v3() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("demos");
    let mut w = DatasetWriter::create(&dir, config()).unwrap();
    let lengths = [45u64, 17];
    let episodes: Vec<Recorded> = vec![
        record_episode(&mut w, 100, lengths[0]),
        record_episode(&mut w, 0, lengths[1]),
    ];
    // An episode still open when the writer goes is lost, not published.
    w.begin_episode().unwrap();
    w.push(&Step {
        frame: &vec![0; W * H * 3],
        state: &[0.0; 36],
        action: &[0.0; 6],
        mode: 0,
    })
    .unwrap();
    assert_eq!(w.discard_episode(), Some(1));
    drop(w);

    // meta/info.json
    let info: Value =
        serde_json::from_slice(&std::fs::read(dir.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["fps"], 30);
    assert_eq!(info["total_episodes"], 2);
    assert_eq!(info["total_frames"], 62);
    assert_eq!(info["total_tasks"], 1);
    assert_eq!(info["chunks_size"], 1000);
    assert_eq!(info["splits"]["train"], "0:2");
    assert_eq!(
        info["data_path"],
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    );
    assert_eq!(
        info["video_path"],
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    );
    let f = &info["features"];
    assert_eq!(f["observation.images.wrist"]["dtype"], "video");
    assert_eq!(
        f["observation.images.wrist"]["shape"],
        serde_json::json!([H, W, 3])
    );
    assert_eq!(f["observation.images.wrist"]["info"]["video.codec"], "h264");
    assert_eq!(f["observation.state"]["dtype"], "float32");
    assert_eq!(f["observation.state"]["shape"], serde_json::json!([36]));
    assert_eq!(
        f["observation.state"]["names"].as_array().unwrap().len(),
        36
    );
    assert_eq!(f["action"]["shape"], serde_json::json!([6]));
    assert_eq!(f["action"]["names"][5], "thumb_rotator");
    for (k, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
        ("control_mode", "int64"),
    ] {
        assert_eq!(f[k]["dtype"], dtype, "{k}");
        assert_eq!(f[k]["shape"], serde_json::json!([1]), "{k}");
    }

    // meta/stats.json: every feature, counts of the finished frames.
    let stats: Value =
        serde_json::from_slice(&std::fs::read(dir.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["action"]["count"], serde_json::json!([62]));
    assert_eq!(stats["frame_index"]["max"], serde_json::json!([44.0]));
    assert_eq!(stats["action"]["min"][5], serde_json::json!(-144.0));
    let img = &stats["observation.images.wrist"];
    assert_eq!(img["mean"].as_array().unwrap().len(), 3);
    let m = img["mean"][0][0][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&m), "{m}");

    // meta/tasks.parquet: the task as the pandas index.
    let (task_rows, _, kv) = rows(&dir.join("meta/tasks.parquet"));
    assert_eq!(task_rows.len(), 1);
    assert_eq!(long(&task_rows[0], "task_index"), 0);
    assert_eq!(
        col(&task_rows[0], "__index_level_0__"),
        &Field::Str("grasp the red ball".into())
    );
    let pandas: Value =
        serde_json::from_str(&kv.iter().find(|(k, _)| k == "pandas").unwrap().1).unwrap();
    assert_eq!(pandas["index_columns"][0], "__index_level_0__");

    let mut index = 0i64;
    let (mut worst_abs, mut worst_psnr) = (0f64, f64::INFINITY);
    for (e, rec) in episodes.iter().enumerate() {
        let n = lengths[e] as i64;
        // meta/episodes: one row naming the files and the boundaries.
        let (ep_rows, _, _) =
            rows(&dir.join(format!("meta/episodes/chunk-000/file-{e:03}.parquet")));
        assert_eq!(ep_rows.len(), 1);
        let ep = &ep_rows[0];
        assert_eq!(long(ep, "episode_index"), e as i64);
        assert_eq!(long(ep, "length"), n);
        assert_eq!(long(ep, "dataset_from_index"), index);
        assert_eq!(long(ep, "dataset_to_index"), index + n);
        assert_eq!(long(ep, "data/chunk_index"), 0);
        assert_eq!(long(ep, "data/file_index"), e as i64);
        assert_eq!(
            long(ep, "videos/observation.images.wrist/file_index"),
            e as i64
        );
        assert_eq!(long(ep, "meta/episodes/file_index"), e as i64);
        assert_eq!(
            col(ep, "videos/observation.images.wrist/from_timestamp"),
            &Field::Double(0.0)
        );
        assert_eq!(
            col(ep, "videos/observation.images.wrist/to_timestamp"),
            &Field::Double(n as f64 / 30.0)
        );
        match col(ep, "tasks") {
            Field::ListInternal(l) => {
                assert_eq!(l.elements(), &[Field::Str("grasp the red ball".into())])
            }
            f => panic!("tasks: {f:?}"),
        }

        // data: one row per frame, the recorded values, timestamps i/fps.
        let (data, schema, _) = rows(&dir.join(format!("data/chunk-000/file-{e:03}.parquet")));
        let kinds = schema_of(&schema);
        assert_eq!(kinds["observation.state"], "list<FLOAT>");
        assert_eq!(kinds["action"], "list<FLOAT>");
        assert_eq!(kinds["timestamp"], "FLOAT");
        for k in [
            "frame_index",
            "episode_index",
            "index",
            "task_index",
            "control_mode",
        ] {
            assert_eq!(kinds[k], "INT64", "{k}");
        }
        assert_eq!(data.len() as i64, n, "rows vs frames");
        for (i, row) in data.iter().enumerate() {
            assert_eq!(long(row, "frame_index"), i as i64);
            assert_eq!(long(row, "episode_index"), e as i64);
            assert_eq!(long(row, "index"), index + i as i64);
            assert_eq!(long(row, "task_index"), 0);
            assert_eq!(long(row, "control_mode"), rec.modes[i]);
            assert_eq!(
                col(row, "timestamp"),
                &Field::Float((i as f64 / 30.0) as f32)
            );
            assert_eq!(floats(row, "observation.state"), rec.states[i].to_vec());
            assert_eq!(floats(row, "action"), rec.actions[i].to_vec());
        }

        // video: one frame per row at i/fps, close to what was recorded.
        let (decoded, times, timescale) = decode_mp4(&dir.join(format!(
            "videos/observation.images.wrist/chunk-000/file-{e:03}.mp4"
        )));
        assert_eq!(decoded.len() as i64, n, "video frames vs rows");
        for (i, t) in times.iter().enumerate() {
            let seconds = *t as f64 / f64::from(timescale);
            assert!(
                (seconds - i as f64 / 30.0).abs() < 1e-9,
                "frame {i} at {seconds} s"
            );
        }
        for (i, (got, want)) in decoded.iter().zip(&rec.frames).enumerate() {
            let mut abs = 0f64;
            let mut sq = 0f64;
            for (a, b) in got.iter().zip(want) {
                let d = f64::from(*a) - f64::from(*b);
                abs += d.abs();
                sq += d * d;
            }
            let len = got.len() as f64;
            let psnr = 10.0 * (255.0f64 * 255.0 / (sq / len).max(1e-9)).log10();
            worst_abs = worst_abs.max(abs / len);
            worst_psnr = worst_psnr.min(psnr);
            assert!(
                abs / len <= MEAN_ABS_TOLERANCE,
                "episode {e} frame {i}: mean abs {}",
                abs / len
            );
            assert!(
                psnr >= MIN_PSNR_DB,
                "episode {e} frame {i}: PSNR {psnr:.1} dB"
            );
        }
        index += n;
    }
    eprintln!("video: worst mean abs error {worst_abs:.2}/255, worst PSNR {worst_psnr:.1} dB");
    // Nothing of the discarded episode, and no temporary file, remains.
    let leftovers: Vec<_> = walk(&dir)
        .into_iter()
        .filter(|p| {
            p.to_string_lossy().contains("file-002") || p.extension().is_some_and(|x| x == "tmp")
        })
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn out_dir_follows_the_recording_rules() {
    let root = tempfile::tempdir().unwrap();
    let full = root.path().join("full");
    std::fs::create_dir(&full).unwrap();
    std::fs::write(full.join("x"), b"x").unwrap();
    let file = root.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    let link = root.path().join("link");
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    std::os::unix::fs::symlink(&empty, &link).unwrap();
    for (p, why) in [
        (&full, "not empty"),
        (&file, "not a directory"),
        (&link, "symbolic link"),
    ] {
        match DatasetWriter::create(p, config()) {
            Err(e @ DatasetError::Unsafe { .. }) => assert!(e.to_string().contains(why), "{e}"),
            other => panic!("{p:?}: {other:?}"),
        }
    }
    assert!(
        std::fs::read_dir(&empty).unwrap().next().is_none(),
        "nothing written through the link"
    );
    DatasetWriter::create(&empty, config()).unwrap();
    assert!(empty.join("meta/info.json").is_file());
}

#[test]
fn bad_steps_are_refused_and_the_episode_goes_on() {
    let root = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(root.path().join("d"), config()).unwrap();
    let frame = vec![7u8; W * H * 3];
    let ok = Step {
        frame: &frame,
        state: &[0.0; 36],
        action: &[0.0; 6],
        mode: 0,
    };
    assert!(matches!(w.push(&ok), Err(DatasetError::Sequence(_))));
    w.begin_episode().unwrap();
    let short = Step {
        frame: &frame[1..],
        ..ok
    };
    assert!(matches!(w.push(&short), Err(DatasetError::Step(_))));
    let mut nan = [0.0; 6];
    nan[2] = f32::NAN;
    assert!(matches!(
        w.push(&Step { action: &nan, ..ok }),
        Err(DatasetError::Step(_))
    ));
    w.push(&ok).unwrap();
    assert_eq!(w.end_episode().unwrap().unwrap().frames, 1);
    // An empty episode is dropped, not published.
    w.begin_episode().unwrap();
    assert_eq!(w.end_episode().unwrap(), None);
    assert_eq!(w.episodes(), 1);
    assert!(
        DatasetWriter::create(
            root.path().join("o"),
            DatasetConfig {
                width: 81,
                ..config()
            }
        )
        .is_err()
    );
}
