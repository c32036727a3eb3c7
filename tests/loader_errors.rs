//! Every kind of bad checkpoint is rejected with an error that names the
//! problem (file, key, expected and actual value).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use autograsp_loaders::init::{NamedTensor, random_tensors, write_checkpoint};
use autograsp_loaders::{DType, LoadError, ModelConfig, ModelWeights};
use safetensors::Dtype;
use safetensors::tensor::TensorView;

fn tiny() -> ModelConfig {
    ModelConfig::tiny()
}

/// Write tensors with per-tensor dtype control and arbitrary metadata.
fn write_raw(
    path: &Path,
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    meta: HashMap<String, String>,
) {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                TensorView::new(*d, s.clone(), b).expect("valid view"),
            )
        })
        .collect();
    std::fs::write(
        path,
        safetensors::serialize(views, Some(meta)).expect("serialize"),
    )
    .expect("write");
}

fn f32_bytes(t: &NamedTensor) -> (String, Dtype, Vec<usize>, Vec<u8>) {
    (
        t.name.clone(),
        Dtype::F32,
        t.shape.clone(),
        t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

struct Case {
    _dir: tempfile::TempDir,
    path: PathBuf,
}

fn case_with(edit: impl FnOnce(&mut Vec<NamedTensor>)) -> Case {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let cfg = tiny();
    let mut tensors = random_tensors(&cfg, 7).unwrap();
    edit(&mut tensors);
    write_checkpoint(&path, &cfg, &tensors, DType::F32).unwrap();
    Case { _dir: dir, path }
}

fn load_err(path: &Path) -> String {
    match ModelWeights::load(path) {
        Ok(_) => panic!("{} loaded but should not", path.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error {msg:?} does not mention {p:?}");
    }
    println!("ok: {msg}");
}

#[test]
fn a_valid_random_checkpoint_loads() {
    let c = case_with(|_| {});
    let w = ModelWeights::load(&c.path).expect("loads");
    assert_eq!(w.config, tiny());
}

#[test]
fn missing_key() {
    let c = case_with(|t| t.retain(|t| t.name != "encoder.1.mixer.D"));
    assert_mentions(
        &load_err(&c.path),
        &[
            "model.safetensors",
            "missing tensor",
            "encoder.1.mixer.D",
            "[64]",
        ],
    );
}

#[test]
fn unknown_key() {
    let c = case_with(|t| {
        t.push(NamedTensor {
            name: "encoder.0.mixer.extra".into(),
            shape: vec![2],
            data: vec![0.0; 2],
        })
    });
    assert_mentions(
        &load_err(&c.path),
        &["unknown tensor", "encoder.0.mixer.extra"],
    );
}

#[test]
fn num_batches_tracked_is_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let cfg = tiny();
    let mut raw: Vec<_> = random_tensors(&cfg, 1)
        .unwrap()
        .iter()
        .map(f32_bytes)
        .collect();
    raw.push((
        "backbone.bn1.num_batches_tracked".into(),
        Dtype::I64,
        vec![],
        7i64.to_le_bytes().to_vec(),
    ));
    write_raw(&path, &raw, cfg.to_metadata());
    ModelWeights::load(&path).expect("num_batches_tracked ignored");
}

#[test]
fn shape_disagreeing_with_metadata() {
    let c = case_with(|t| {
        let p = t.iter_mut().find(|t| t.name == "pos_embed").unwrap();
        p.shape = vec![10, 32];
        p.data.truncate(320);
    });
    // tiny: L1 = 1 + 4 + 2·3 = 11.
    assert_mentions(
        &load_err(&c.path),
        &["pos_embed", "expected shape [11, 32]", "found [10, 32]"],
    );
}

#[test]
fn missing_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let cfg = tiny();
    let raw: Vec<_> = random_tensors(&cfg, 1)
        .unwrap()
        .iter()
        .map(f32_bytes)
        .collect();
    let mut meta = cfg.to_metadata();
    meta.remove("d_state");
    write_raw(&path, &raw, meta);
    assert_mentions(&load_err(&path), &["metadata", "missing key", "d_state"]);
    write_raw(&path, &raw, HashMap::new());
    assert_mentions(&load_err(&path), &["metadata", "missing key", "format"]);
}

#[test]
fn malformed_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let cfg = tiny();
    let raw: Vec<_> = random_tensors(&cfg, 1)
        .unwrap()
        .iter()
        .map(f32_bytes)
        .collect();
    for (key, value, expected) in [
        ("d_model", "thirty-two", "positive decimal integer"),
        ("history", "0", "positive decimal integer"),
        ("format", "onnx", "vtm-vae-decoder"),
        ("version", "2", "\"1\""),
        ("layer_norm_eps", "nan", "positive finite number"),
    ] {
        let mut meta = cfg.to_metadata();
        meta.insert(key.into(), value.into());
        write_raw(&path, &raw, meta);
        assert_mentions(&load_err(&path), &[key, expected, value]);
    }
}

#[test]
fn unsupported_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let cfg = tiny();
    let mut raw: Vec<_> = random_tensors(&cfg, 1)
        .unwrap()
        .iter()
        .map(f32_bytes)
        .collect();
    let t = raw.iter_mut().find(|t| t.0 == "latent_proj.bias").unwrap();
    t.1 = Dtype::I32;
    write_raw(&path, &raw, cfg.to_metadata());
    assert_mentions(
        &load_err(&path),
        &[
            "latent_proj.bias",
            "unsupported dtype I32",
            "F32, F16 or BF16",
        ],
    );
    // norm.* must be F32.
    let mut raw: Vec<_> = random_tensors(&cfg, 1)
        .unwrap()
        .iter()
        .map(f32_bytes)
        .collect();
    let t = raw.iter_mut().find(|t| t.0 == "norm.action_std").unwrap();
    let halves: Vec<u8> = t
        .3
        .chunks(4)
        .flat_map(|b| half::f16::from_f32(f32::from_le_bytes(b.try_into().unwrap())).to_le_bytes())
        .collect();
    t.1 = Dtype::F16;
    t.3 = halves;
    write_raw(&path, &raw, cfg.to_metadata());
    assert_mentions(
        &load_err(&path),
        &["norm.action_std", "unsupported dtype F16", "always F32"],
    );
}

#[test]
fn non_finite_value() {
    let c = case_with(|t| {
        t.iter_mut()
            .find(|t| t.name == "decoder.0.mixer.A_log")
            .unwrap()
            .data[5] = f32::NAN
    });
    assert_mentions(
        &load_err(&c.path),
        &["decoder.0.mixer.A_log", "non-finite", "index 5"],
    );
    let c = case_with(|t| {
        t.iter_mut()
            .find(|t| t.name == "backbone.conv1.weight")
            .unwrap()
            .data[0] = f32::INFINITY
    });
    assert_mentions(&load_err(&c.path), &["backbone.conv1.weight", "inf"]);
}

#[test]
fn non_positive_std() {
    let c = case_with(|t| {
        t.iter_mut()
            .find(|t| t.name == "norm.proprio_std")
            .unwrap()
            .data[3] = 0.0
    });
    assert_mentions(
        &load_err(&c.path),
        &["norm.proprio_std", "positive", "index 3"],
    );
    let c = case_with(|t| {
        t.iter_mut()
            .find(|t| t.name == "norm.action_std")
            .unwrap()
            .data[0] = -1.0
    });
    assert_mentions(&load_err(&c.path), &["norm.action_std", "-1"]);
}

/// A BatchNorm `running_var` below zero (−1, or −eps, which makes
/// `var + eps` zero) is refused like a non-positive `std`; zero (a dead
/// channel's variance) still loads.
#[test]
fn negative_running_var() {
    let key = "backbone.layer2.0.bn1.running_var";
    for bad in [-1.0f32, -1e-5] {
        let c = case_with(|t| t.iter_mut().find(|t| t.name == key).unwrap().data[5] = bad);
        assert_mentions(
            &load_err(&c.path),
            &[
                key,
                "running_var must not be negative",
                "index 5",
                &bad.to_string(),
            ],
        );
    }
    let c = case_with(|t| t.iter_mut().find(|t| t.name == key).unwrap().data[5] = 0.0);
    ModelWeights::load(&c.path).expect("a zero variance loads");
}

/// The checkpoint is read, not mapped: truncating (or rewriting) the file
/// after it was opened cannot raise SIGBUS in the loader (with a mapping,
/// this test dies of SIGBUS).
#[test]
fn truncating_the_file_after_open_is_harmless() {
    let c = case_with(|_| {});
    let ckpt = autograsp_loaders::Checkpoint::open(&c.path).unwrap();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&c.path)
        .unwrap()
        .set_len(0)
        .unwrap();
    let w = ModelWeights::from_checkpoint(&ckpt).expect("loads from the bytes read at open");
    assert_eq!(w.config, tiny());
}

/// Not a regular file: refused before any read, naming the kind, and a
/// FIFO without a writer does not block.
#[cfg(unix)]
#[test]
fn non_regular_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("pipe.safetensors");
    let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let err = ModelWeights::load(&fifo).unwrap_err();
    assert!(matches!(err, LoadError::NotRegular { .. }), "{err:?}");
    assert_mentions(
        &err.to_string(),
        &["pipe.safetensors", "checkpoint is a named pipe (FIFO)"],
    );
    assert_mentions(&load_err(dir.path()), &["checkpoint is a directory"]);
    // (Some hosts have a plain file at /dev/null; .ci/run repairs it.)
    use std::os::unix::fs::FileTypeExt;
    if std::fs::metadata("/dev/null").is_ok_and(|m| m.file_type().is_char_device()) {
        assert_mentions(
            &load_err(Path::new("/dev/null")),
            &["checkpoint is a character device"],
        );
    }
    if Path::new("/proc/self/environ").exists() {
        assert_mentions(
            &load_err(Path::new("/proc/self/environ")),
            &["a /proc pseudo-file"],
        );
    }
}

#[test]
fn truncated_file() {
    let c = case_with(|_| {});
    let bytes = std::fs::read(&c.path).unwrap();
    std::fs::write(&c.path, &bytes[..bytes.len() - 100]).unwrap();
    assert_mentions(&load_err(&c.path), &["truncated", "declares"]);
}

#[test]
fn header_length_beyond_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let mut bytes = 1_000_000u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{\"a\":1}");
    std::fs::write(&path, bytes).unwrap();
    assert_mentions(
        &load_err(&path),
        &["header length 1000000", "beyond the file (15 bytes)"],
    );
}

#[test]
fn not_a_safetensors_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    std::fs::write(&path, b"abc").unwrap();
    assert_mentions(&load_err(&path), &["not a safetensors file", "3 bytes"]);
    let mut bytes = 5u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"hello world");
    std::fs::write(&path, bytes).unwrap();
    assert_mentions(
        &load_err(&path),
        &["not a safetensors file", "not a JSON object"],
    );
    let missing = dir.path().join("absent.safetensors");
    assert_mentions(&load_err(&missing), &["absent.safetensors", "No such file"]);
}

#[test]
fn error_variants_are_typed() {
    let c = case_with(|t| t.retain(|t| t.name != "head_norm.bias"));
    match ModelWeights::load(&c.path) {
        Err(LoadError::MissingTensor { key, expected, .. }) => {
            assert_eq!(key, "head_norm.bias");
            assert_eq!(expected, vec![32]);
        }
        other => panic!("unexpected {other:?}"),
    }
}

#[test]
fn frames_and_csv_errors_name_the_problem() {
    use autograsp_loaders::{csv, frame};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("h.csv");
    std::fs::write(&p, "1,2,3\n4,5,6\n").unwrap();
    assert_eq!(
        csv::read_matrix(&p, 2, 3).unwrap(),
        vec![1., 2., 3., 4., 5., 6.]
    );
    assert_mentions(
        &csv::read_matrix(&p, 3, 3).unwrap_err().to_string(),
        &["h.csv", "expected 3 rows", "found 2"],
    );
    assert_mentions(
        &csv::read_matrix(&p, 2, 4).unwrap_err().to_string(),
        &["line 1", "expected 4 columns, found 3"],
    );
    std::fs::write(&p, "1,2,x\n").unwrap();
    assert_mentions(
        &csv::read_matrix(&p, 1, 3).unwrap_err().to_string(),
        &["line 1, column 3", "\"x\" is not a number"],
    );
    std::fs::write(&p, "1,inf,3\n").unwrap();
    assert_mentions(
        &csv::read_matrix(&p, 1, 3).unwrap_err().to_string(),
        &["column 2", "not finite"],
    );
    let img = dir.path().join("f.png");
    std::fs::write(&img, b"not a png").unwrap();
    assert_mentions(
        &frame::load_frame(&img, 8, 8).unwrap_err().to_string(),
        &["f.png", "cannot read image"],
    );
}
