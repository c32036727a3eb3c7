//! Hostile inputs to the loaders are bounded: every metadata size has a
//! documented limit, derived sizes are checked, CSVs and frames are read with
//! size limits, image formats come from the content, truncated images are
//! refused, BatchNorm counters are checked, and each error names its cause
//! once.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use autograsp_loaders::config::{
    INT_KEYS, INT_LIMITS, MAX_ACTIVATION_BYTES, MAX_BLOCKS, MAX_EXPAND, MAX_HISTORY,
    MAX_IMAGE_SIDE, MAX_PARAMETERS,
};
use autograsp_loaders::init::{self, NamedTensor};
use autograsp_loaders::{ConfigError, DType, LoadError, ModelConfig, ModelWeights, csv, frame};
use proptest::prelude::*;
use safetensors::Dtype;
use safetensors::tensor::TensorView;

/// The tiny model's random tensors, built once per test binary.
fn tiny_tensors() -> &'static [NamedTensor] {
    static T: OnceLock<Vec<NamedTensor>> = OnceLock::new();
    T.get_or_init(|| init::random_tensors(&ModelConfig::tiny(), 5).unwrap())
}

type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

fn f32_raw(t: &NamedTensor) -> RawTensor {
    (
        t.name.clone(),
        Dtype::F32,
        t.shape.clone(),
        t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

/// Write `tensors` with arbitrary `meta` to `path`.
fn write_raw(path: &Path, tensors: &[RawTensor], meta: HashMap<String, String>) {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
}

/// The tiny model's tensors under tiny's metadata with `edits` applied.
fn tiny_file_with_meta(dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    let path = dir.join("model.safetensors");
    let mut meta = ModelConfig::tiny().to_metadata();
    for (k, v) in edits {
        meta.insert(k.to_string(), v.to_string());
    }
    let raw: Vec<_> = tiny_tensors().iter().map(f32_raw).collect();
    write_raw(&path, &raw, meta);
    path
}

fn load_err(path: &Path) -> LoadError {
    match ModelWeights::load(path) {
        Ok(_) => panic!("{} loaded but should not", path.display()),
        Err(e) => e,
    }
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error {msg:?} does not mention {p:?}");
    }
    println!("ok: {msg}");
}

/// The error chain as src/main.rs prints it.
fn chain(err: &(dyn std::error::Error + 'static)) -> String {
    autograsp_loaders::error_chain(err)
}

// ---------------------------------------------------------------- sizes --

#[test]
fn history_of_2_pow_64_minus_1_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(dir.path(), &[("history", "18446744073709551615")]);
    let msg = load_err(&path).to_string();
    assert_mentions(
        &msg,
        &[
            "model.safetensors",
            "history",
            "18446744073709551615",
            &MAX_HISTORY.to_string(),
        ],
    );
    // One more than u64 is not an integer the loader can hold at all.
    let path = tiny_file_with_meta(dir.path(), &[("history", "18446744073709551616")]);
    assert_mentions(
        &load_err(&path).to_string(),
        &[
            "history",
            "18446744073709551616",
            "positive decimal integer",
        ],
    );
}

#[test]
fn expand_of_2_pow_63_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(dir.path(), &[("expand", "9223372036854775808")]);
    assert_mentions(
        &load_err(&path).to_string(),
        &["expand", "9223372036854775808", &MAX_EXPAND.to_string()],
    );
}

#[test]
fn a_100000_square_frame_with_d_model_1_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(
        dir.path(),
        &[
            ("image_height", "100000"),
            ("image_width", "100000"),
            ("d_model", "1"),
            ("dt_rank", "1"),
        ],
    );
    assert_mentions(
        &load_err(&path).to_string(),
        &["image_height", "100000", &MAX_IMAGE_SIDE.to_string()],
    );
}

#[test]
fn n_encoder_layers_of_10_pow_12_is_an_immediate_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(dir.path(), &[("n_encoder_layers", "1000000000000")]);
    match load_err(&path) {
        LoadError::BadMetadata { key, actual, .. } => {
            assert_eq!(
                (key.as_str(), actual.as_str()),
                ("n_encoder_layers", "1000000000000")
            )
        }
        other => panic!("unexpected {other:?}"),
    }
    assert_mentions(
        &load_err(&path).to_string(),
        &["n_encoder_layers", &MAX_BLOCKS.to_string()],
    );
    // Built in code, the same configuration is refused before the tensor
    // list is built.
    let cfg = ModelConfig {
        n_encoder_layers: 1_000_000_000_000,
        ..ModelConfig::tiny()
    };
    assert!(matches!(
        init::random_tensors(&cfg, 0),
        Err(ConfigError::OutOfRange {
            key: "n_encoder_layers",
            max: MAX_BLOCKS,
            ..
        })
    ));
}

#[test]
fn every_key_is_refused_one_past_its_limit_and_at_zero() {
    for (i, (key, max)) in INT_KEYS.iter().zip(INT_LIMITS).enumerate() {
        for bad in [max + 1, 0] {
            let mut meta = ModelConfig::tiny().to_metadata();
            meta.insert(key.to_string(), bad.to_string());
            let msg = ModelConfig::from_metadata(Path::new("m.safetensors"), Some(&meta))
                .unwrap_err()
                .to_string();
            assert_mentions(&msg, &[key, &bad.to_string(), &max.to_string()]);
            // The same check holds for a configuration built in code.
            let mut values = ModelConfig::tiny().int_values();
            values[i] = bad;
            let cfg = config_from(values);
            let err = cfg.validate().unwrap_err();
            assert!(
                matches!(err, ConfigError::OutOfRange { key: k, .. } if k == *key),
                "{key}: {err}"
            );
        }
    }
}

fn config_from(v: [usize; 14]) -> ModelConfig {
    ModelConfig {
        image_height: v[0],
        image_width: v[1],
        d_model: v[2],
        d_state: v[3],
        d_conv: v[4],
        expand: v[5],
        dt_rank: v[6],
        n_encoder_layers: v[7],
        n_decoder_layers: v[8],
        history: v[9],
        chunk: v[10],
        latent_dim: v[11],
        joints: v[12],
        forces: v[13],
        ..ModelConfig::tiny()
    }
}

#[test]
fn derived_sizes_use_checked_arithmetic() {
    // Unvalidated values that wrapped before: d_inner = 2^63·32 was 0 and
    // L1 = 1 + (2^64-1) + 6 was 6. Now each is an overflow naming its keys.
    let cases = [
        (
            ModelConfig {
                expand: 1 << 63,
                ..ModelConfig::tiny()
            },
            "d_inner",
            "expand = 9223372036854775808",
        ),
        (
            ModelConfig {
                history: usize::MAX,
                ..ModelConfig::tiny()
            },
            "L1",
            "history = 18446744073709551615",
        ),
        (
            ModelConfig {
                image_height: usize::MAX,
                image_width: usize::MAX,
                ..ModelConfig::tiny()
            },
            "image token count",
            "image_width = 18446744073709551615",
        ),
        (
            ModelConfig {
                joints: usize::MAX,
                ..ModelConfig::tiny()
            },
            "proprioception width",
            "joints = 18446744073709551615",
        ),
    ];
    for (cfg, what, inputs) in cases {
        let err = cfg.derived().unwrap_err();
        assert!(matches!(err, ConfigError::Overflow { .. }), "{err:?}");
        assert_mentions(&err.to_string(), &[what, inputs, "overflows"]);
        // The plain accessors saturate rather than wrap to a small size.
        assert!(cfg.l2() >= cfg.l1() && cfg.d_inner() >= cfg.expand.min(cfg.d_model));
    }
}

#[test]
fn dt_rank_is_at_most_d_model() {
    let cfg = ModelConfig {
        d_model: 8,
        dt_rank: 9,
        ..ModelConfig::tiny()
    };
    let msg = cfg.validate().unwrap_err().to_string();
    assert_mentions(&msg, &["dt_rank", "9", "1..=8", "d_model"]);
    assert!(ModelConfig { dt_rank: 8, ..cfg }.validate().is_ok());
}

#[test]
fn planned_activations_are_bounded() {
    // Within every per-key limit, but the stem output alone is
    // 64 × 2048 × 2048 floats (1 GiB) and the step plans four such buffers.
    let cfg = ModelConfig {
        image_height: 4096,
        image_width: 4096,
        ..ModelConfig::tiny().with_d_model(1)
    };
    let msg = cfg.validate().unwrap_err().to_string();
    assert_mentions(
        &msg,
        &[
            "planned activation bytes",
            &MAX_ACTIVATION_BYTES.to_string(),
            "image_height = 4096",
            "largest backbone activation 268435456 floats",
        ],
    );
    // Also when read from a file: the metadata is refused before any tensor.
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(
        dir.path(),
        &[
            ("image_height", "4096"),
            ("image_width", "4096"),
            ("d_model", "1"),
            ("dt_rank", "1"),
        ],
    );
    assert!(matches!(
        load_err(&path),
        LoadError::Config {
            error: ConfigError::TooLarge { .. },
            ..
        }
    ));
    // A 2048×2048 frame plans about 1.1 GiB and is accepted.
    let ok = ModelConfig {
        image_height: 2048,
        image_width: 2048,
        ..ModelConfig::tiny()
    };
    let sizes = ok.validate().unwrap();
    assert_eq!(sizes.largest_backbone_activation, 64 * 1024 * 1024);
    assert!(sizes.activation_bytes <= MAX_ACTIVATION_BYTES);
    // Long sequences with wide layers: L2 × 6·d_inner dominates.
    let seq = ModelConfig {
        history: 4096,
        chunk: 4096,
        expand: 16,
        n_encoder_layers: 1,
        n_decoder_layers: 1,
        ..ModelConfig::tiny().with_d_model(1024)
    };
    assert_mentions(
        &seq.validate().unwrap_err().to_string(),
        &["planned activation bytes", "history = 4096"],
    );
}

#[test]
fn parameter_count_is_bounded() {
    let cfg = ModelConfig {
        expand: 16,
        n_encoder_layers: 64,
        ..ModelConfig::tiny().with_d_model(4096)
    };
    assert_mentions(
        &cfg.validate().unwrap_err().to_string(),
        &[
            "parameter count",
            &MAX_PARAMETERS.to_string(),
            "d_model = 4096",
        ],
    );
}

#[test]
fn real_models_are_within_the_limits() {
    for cfg in [
        ModelConfig::paper(),
        ModelConfig::tiny(),
        ModelConfig::paper_with_d_model(2048),
        ModelConfig {
            image_height: 480,
            image_width: 640,
            history: 200,
            chunk: 100,
            ..ModelConfig::paper()
        },
    ] {
        let s = cfg.validate().unwrap_or_else(|e| panic!("{cfg:?}: {e}"));
        assert_eq!((s.l1, s.l2, s.d_inner), (cfg.l1(), cfg.l2(), cfg.d_inner()));
    }
}

#[test]
fn init_refuses_an_out_of_range_config_naming_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("big.safetensors");
    let cfg = ModelConfig::tiny().with_d_model(100_000);
    let msg = init::write_random_checkpoint(&out, &cfg, 0, DType::F32)
        .unwrap_err()
        .to_string();
    assert_mentions(&msg, &["big.safetensors", "d_model", "100000", "8192"]);
    assert!(!out.exists());
}

// ------------------------------------------------------------- property --

/// Integer-like strings: small, huge, negative, zero, signed, padded with
/// whitespace or leading zeros, beyond u64.
fn integer_string() -> impl Strategy<Value = String> {
    prop_oneof![
        (0u64..=5000).prop_map(|v| v.to_string()),
        any::<u64>().prop_map(|v| v.to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<u128>().prop_map(|v| v.to_string()),
        "[ \t]{0,2}[+-]?0{0,4}[0-9]{1,30}[ \t]{0,2}",
        "[+-]?[0-9]{0,3}[ .eE_x-]?[0-9]{0,3}",
    ]
}

/// The value a string parses to when the loaders accept it.
fn accepted_value(raw: &str) -> Option<usize> {
    raw.trim().parse::<usize>().ok()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn any_integer_string_in_any_size_key_is_an_error_or_valid(
        key in 0..INT_KEYS.len(),
        raw in integer_string(),
    ) {
        let key_name = INT_KEYS[key];
        let mut meta = ModelConfig::tiny().to_metadata();
        meta.insert(key_name.into(), raw.clone());
        match ModelConfig::from_metadata(Path::new("m.safetensors"), Some(&meta)) {
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains(key_name), "{msg:?} does not name {key_name}");
                prop_assert!(msg.contains("m.safetensors"), "{msg:?}");
            }
            Ok(cfg) => {
                let sizes = cfg.validate();
                prop_assert!(sizes.is_ok(), "accepted but invalid: {:?}", sizes);
                let v = accepted_value(&raw);
                prop_assert_eq!(Some(cfg.int_values()[key]), v);
                prop_assert!(v.is_some_and(|v| (1..=INT_LIMITS[key]).contains(&v)));
                // The tensor list is consistent with the planned count.
                let listed: usize = autograsp_loaders::layout::expected_tensors(&cfg)
                    .unwrap()
                    .iter()
                    .map(|t| t.shape.iter().product::<usize>())
                    .sum();
                prop_assert_eq!(listed, sizes.unwrap().parameters);
            }
        }
    }
}

/// Small values in the shapes a checkpoint writer might emit.
fn small_integer_string() -> impl Strategy<Value = String> {
    (1usize..=48, "[ ]{0,1}", "0{0,2}", "[+]{0,1}")
        .prop_map(|(v, pad, zeros, sign)| format!("{pad}{sign}{zeros}{v}{pad}"))
}

proptest! {
    // Every case builds, serialises and reloads a full model (an 11-million
    // parameter backbone): a handful keeps the test to a few seconds.
    #![proptest_config(ProptestConfig::with_cases(4))]

    #[test]
    fn a_valid_config_builds_and_loads_back(
        key in 0..INT_KEYS.len(),
        raw in small_integer_string(),
    ) {
        let mut meta = ModelConfig::tiny().to_metadata();
        meta.insert(INT_KEYS[key].into(), raw);
        let Ok(cfg) = ModelConfig::from_metadata(Path::new("m"), Some(&meta)) else {
            // Only dt_rank > d_model can fail here; that is covered above.
            return Ok(());
        };
        let planned = cfg.validate().unwrap().parameters;
        let w = init::random_weights(&cfg, 9, DType::F16)
            .unwrap_or_else(|e| panic!("{cfg:?}: {e}"));
        prop_assert_eq!(&w.config, &cfg);
        let loaded: usize = w.parameter_counts.iter().map(|(_, n)| n).sum();
        prop_assert_eq!(loaded, planned);
        prop_assert_eq!(w.encoder.len(), cfg.n_encoder_layers);
        prop_assert_eq!(w.pos_embed.shape.clone(), vec![cfg.l1(), cfg.d_model]);
    }
}

// ----------------------------------------------------------------- CSVs --

#[cfg(unix)]
#[test]
fn dev_zero_as_a_csv_is_a_quick_clear_error() {
    // Refused from its kind, before a byte is read.
    let err = csv::read_proprio("/dev/zero", 30, 36).unwrap_err();
    assert!(matches!(err, LoadError::NotRegular { .. }), "{err:?}");
    assert_mentions(
        &err.to_string(),
        &[
            "/dev/zero",
            "CSV file is a character device",
            "not a regular file",
        ],
    );
}

#[test]
fn an_oversized_csv_is_refused_from_its_length() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.csv");
    // A sparse file: its length is over the limit, nothing is read.
    let f = std::fs::File::create(&p).unwrap();
    f.set_len(csv::MAX_CSV_BYTES + 1).unwrap();
    assert_mentions(
        &csv::read_matrix(&p, 1, 1).unwrap_err().to_string(),
        &["big.csv", "larger than the limit"],
    );
    f.set_len(0).unwrap();
    std::fs::write(&p, "1,2\n").unwrap();
    assert_eq!(csv::read_matrix(&p, 1, 2).unwrap(), vec![1.0, 2.0]);
}

#[test]
fn a_huge_row_count_does_not_allocate_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("h.csv");
    std::fs::write(&p, "1,2\n3,4\n").unwrap();
    // Counts whose product overflows, and counts that only a huge
    // allocation could hold: each is a row-count error, not a panic.
    assert_mentions(
        &csv::read_matrix(&p, usize::MAX, 2).unwrap_err().to_string(),
        &["h.csv", "more cells than can be addressed"],
    );
    assert_mentions(
        &csv::read_matrix(&p, usize::MAX / 2, 2)
            .unwrap_err()
            .to_string(),
        &["h.csv", "found 2 rows"],
    );
    assert_mentions(
        &csv::read_matrix(&p, 1 << 40, 2).unwrap_err().to_string(),
        &["expected 1099511627776 rows", "found 2 rows"],
    );
}

#[test]
fn a_csv_that_is_not_text_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bin.csv");
    std::fs::write(&p, [b'1', b',', 0xFF, 0xFE]).unwrap();
    assert_mentions(
        &csv::read_matrix(&p, 1, 2).unwrap_err().to_string(),
        &["bin.csv", "not UTF-8", "offset 2"],
    );
}

// --------------------------------------------------------------- frames --

fn encoded(format: image::ImageFormat, w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 9) as u8, (y * 13) as u8, ((x + y) * 5) as u8])
    });
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format)
        .unwrap();
    out
}

#[test]
fn formats_are_detected_from_content() {
    let dir = tempfile::tempdir().unwrap();
    let png_as_jpg = dir.path().join("frame.jpg");
    std::fs::write(&png_as_jpg, encoded(image::ImageFormat::Png, 20, 10)).unwrap();
    let f = frame::load_frame(&png_as_jpg, 20, 10).expect("a PNG named .jpg loads");
    assert_eq!((f.width, f.height), (20, 10));
    assert_eq!(&f.data[..3], &[0, 0, 0]);
    assert_eq!(&f.data[3..6], &[9, 0, 5]);
    let jpg_as_png = dir.path().join("frame.png");
    std::fs::write(&jpg_as_png, encoded(image::ImageFormat::Jpeg, 32, 16)).unwrap();
    let f = frame::load_frame(&jpg_as_png, 32, 16).expect("a JPEG named .png loads");
    assert_eq!(f.data.len(), 32 * 16 * 3);
    // Anything else is an error naming the file, whatever its name.
    for (name, bytes) in [
        ("gif.png", b"GIF89a\x01\x00\x01\x00".to_vec()),
        ("empty.jpg", Vec::new()),
        ("bmp.jpeg", b"BM\x00\x00".to_vec()),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        assert_mentions(
            &frame::load_frame(&p, 8, 8).unwrap_err().to_string(),
            &[name, "not a PNG or JPEG"],
        );
    }
}

#[test]
fn truncated_images_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    for (name, format) in [
        ("half.jpg", image::ImageFormat::Jpeg),
        ("half.png", image::ImageFormat::Png),
    ] {
        let whole = encoded(format, 64, 48);
        let p = dir.path().join(name);
        std::fs::write(&p, &whole).unwrap();
        frame::load_frame(&p, 64, 48).expect("the whole file loads");
        std::fs::write(&p, &whole[..whole.len() / 2]).unwrap();
        assert_mentions(
            &frame::load_frame(&p, 64, 48).unwrap_err().to_string(),
            &[name, "truncated"],
        );
        // Cut inside the header, and missing only the last byte: still
        // "truncated", on one line.
        for cut in [20, whole.len() - 1] {
            std::fs::write(&p, &whole[..cut]).unwrap();
            let msg = frame::load_frame(&p, 64, 48).unwrap_err().to_string();
            assert_mentions(&msg, &[name, "truncated"]);
            assert!(!msg.contains('\n'), "{msg:?}");
        }
        // Missing only the last byte is still truncated.
        std::fs::write(&p, &whole[..whole.len() - 1]).unwrap();
        assert_mentions(
            &frame::load_frame(&p, 64, 48).unwrap_err().to_string(),
            &[name, "truncated"],
        );
    }
}

/// CRC-32 (ISO-HDLC), as PNG chunks carry.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A PNG whose header claims `w×h` RGB8 pixels, with a few bytes of image
/// data: only the header tells how big it would be.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut c = (data.len() as u32).to_be_bytes().to_vec();
        c.extend_from_slice(kind);
        c.extend_from_slice(data);
        let mut crc_in = kind.to_vec();
        crc_in.extend_from_slice(data);
        c.extend_from_slice(&crc32(&crc_in).to_be_bytes());
        c
    };
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend(chunk(b"IHDR", &ihdr));
    out.extend(chunk(
        b"IDAT",
        &[0x78, 0x9C, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    ));
    out.extend(chunk(b"IEND", &[]));
    out
}

#[test]
fn oversized_frames_are_refused_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.png");
    for (w, h) in [
        (frame::MAX_FRAME_SIDE + 1, 1),
        (1, 100_000),
        // Each side within the limit, the pixel count above it.
        (8000, 8000),
    ] {
        std::fs::write(&p, png_claiming(w, h)).unwrap();
        let msg = frame::load_frame(&p, 8, 8).unwrap_err().to_string();
        assert_mentions(&msg, &["huge.png", &format!("{w}×{h}"), "not decoded"]);
    }
    // A real frame one pixel over the side limit.
    std::fs::write(
        &p,
        encoded(image::ImageFormat::Png, frame::MAX_FRAME_SIDE + 1, 1),
    )
    .unwrap();
    assert_mentions(
        &frame::load_frame(&p, 8, 8).unwrap_err().to_string(),
        &["8193×1", "exceeds the frame limit"],
    );
    // An image file over the byte limit is refused from its length.
    let big = dir.path().join("big.jpg");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(frame::MAX_FRAME_FILE_BYTES + 1).unwrap();
    assert_mentions(
        &frame::load_frame(&big, 8, 8).unwrap_err().to_string(),
        &["big.jpg", "image file larger than the limit"],
    );
}

#[cfg(unix)]
#[test]
fn dev_zero_as_a_frame_is_a_clear_error() {
    assert_mentions(
        &frame::load_frame("/dev/zero", 8, 8)
            .unwrap_err()
            .to_string(),
        &["/dev/zero", "image file is a character device"],
    );
}

// ------------------------------------------------- num_batches_tracked --

fn tiny_with_extra(dir: &Path, extra: RawTensor) -> PathBuf {
    let path = dir.join("counter.safetensors");
    let mut raw: Vec<_> = tiny_tensors().iter().map(f32_raw).collect();
    raw.push(extra);
    write_raw(&path, &raw, ModelConfig::tiny().to_metadata());
    path
}

#[test]
fn batch_norm_counters_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let accepted = [
        (
            "backbone.bn1.num_batches_tracked",
            Dtype::I64,
            vec![],
            7i64.to_le_bytes().to_vec(),
        ),
        (
            "backbone.layer3.0.downsample.1.num_batches_tracked",
            Dtype::I32,
            vec![1],
            3i32.to_le_bytes().to_vec(),
        ),
    ];
    for (name, dtype, shape, bytes) in accepted {
        let p = tiny_with_extra(dir.path(), (name.into(), dtype, shape, bytes));
        ModelWeights::load(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let scalar = |name: &str, dtype, shape: Vec<usize>, bytes: Vec<u8>| -> RawTensor {
        (name.to_string(), dtype, shape, bytes)
    };
    let refused = [
        (
            scalar(
                "backbone.bn1.num_batches_tracked",
                Dtype::F32,
                vec![],
                1f32.to_le_bytes().to_vec(),
            ),
            "I64 or I32",
        ),
        (
            scalar(
                "backbone.bn1.num_batches_tracked",
                Dtype::I64,
                vec![2],
                vec![0; 16],
            ),
            "shape [2]",
        ),
        (
            scalar(
                "backbone.bn9.num_batches_tracked",
                Dtype::I64,
                vec![],
                vec![0; 8],
            ),
            "not a BatchNorm layer",
        ),
        (
            scalar(
                "backbone.conv1.num_batches_tracked",
                Dtype::I64,
                vec![],
                vec![0; 8],
            ),
            "not a BatchNorm layer",
        ),
        (
            scalar(
                "encoder.0.norm.num_batches_tracked",
                Dtype::I64,
                vec![],
                vec![0; 8],
            ),
            "not a BatchNorm layer",
        ),
        (
            scalar("num_batches_tracked", Dtype::I64, vec![], vec![0; 8]),
            "unknown tensor",
        ),
    ];
    for (tensor, why) in refused {
        let name = tensor.0.clone();
        let p = tiny_with_extra(dir.path(), tensor);
        assert_mentions(
            &load_err(&p).to_string(),
            &["counter.safetensors", &format!("`{name}`"), why],
        );
    }
}

// ----------------------------------------------------- one-line errors --

#[test]
fn a_missing_file_names_its_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent");
    let errors: [LoadError; 3] = [
        ModelWeights::load(missing.with_extension("safetensors")).unwrap_err(),
        csv::read_proprio(missing.with_extension("csv"), 30, 36).unwrap_err(),
        frame::load_frame(missing.with_extension("png"), 8, 8).unwrap_err(),
    ];
    for err in errors {
        let text = chain(&err);
        assert_eq!(text.matches("os error 2").count(), 1, "{text}");
        assert_mentions(&text, &["absent."]);
    }
}

#[test]
fn config_errors_print_once() {
    let dir = tempfile::tempdir().unwrap();
    let path = tiny_file_with_meta(dir.path(), &[("d_conv", "65")]);
    let err = load_err(&path);
    let text = chain(&err);
    assert_eq!(text.matches("d_conv").count(), 1, "{text}");
    assert_eq!(text, err.to_string());
}

// ------------------------------------------------------------- inspect --

/// `autograsp inspect FILE`: (exit code, stdout, stderr).
fn inspect(path: &Path) -> (Option<i32>, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["inspect", path.to_str().unwrap()])
        .env("AUTOGRASP_LOG", "warn")
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn inspect_fails_configs_that_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    for (edits, key) in [
        (&[("history", "18446744073709551615")][..], "history"),
        (&[("expand", "9223372036854775808")][..], "expand"),
        (
            &[("n_encoder_layers", "1000000000000")][..],
            "n_encoder_layers",
        ),
        (
            &[
                ("image_height", "4096"),
                ("image_width", "4096"),
                ("d_model", "1"),
                ("dt_rank", "1"),
            ][..],
            "planned activation bytes",
        ),
    ] {
        let path = tiny_file_with_meta(dir.path(), edits);
        let (code, out, err) = inspect(&path);
        assert_eq!(code, Some(2), "{edits:?}: {out}{err}");
        assert!(out.contains("validation: FAILED"), "{out}");
        assert!(!out.contains("validation: OK"), "{out}");
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert_mentions(lines[0], &["error: ", "model.safetensors", key]);
    }
    let (code, out, _) = inspect(&tiny_file_with_meta(dir.path(), &[]));
    assert_eq!(code, Some(0));
    assert!(out.contains("validation: OK"), "{out}");
    let (code, _, err) = inspect(&dir.path().join("absent.safetensors"));
    assert_eq!(code, Some(2));
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
}
