//! Checkpoints that `inspect` calls valid run on every executor: odd but
//! valid shapes (a 1×1 frame, one token of history, one state, one conv
//! tap, one joint...) give a finite result through `autograsp infer` on the
//! CPU and, where an adapter exists, the GPU; never a panic, an abort or a
//! non-finite success.

use std::path::Path;
use std::process::{Command, Output};

use autograsp_loaders::{DType, ModelConfig};

fn autograsp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(args)
        .env("AUTOGRASP_LOG", "warn")
        .output()
        .expect("autograsp runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The odd shapes, each a variation of the `tiny` configuration.
fn odd_configs() -> Vec<(&'static str, ModelConfig)> {
    let tiny = ModelConfig::tiny();
    let with = |f: &dyn Fn(&mut ModelConfig)| {
        let mut c = tiny.clone();
        f(&mut c);
        c
    };
    vec![
        (
            "1x1 frame, one state, one tap, expand 1, dt_rank 1",
            with(&|c| {
                c.image_height = 1;
                c.image_width = 1;
                c.d_state = 1;
                c.d_conv = 1;
                c.expand = 1;
                c.dt_rank = 1;
            }),
        ),
        (
            "3x3 frame, history 1, chunk 1, latent 1, one block each",
            with(&|c| {
                c.image_height = 3;
                c.image_width = 3;
                c.history = 1;
                c.chunk = 1;
                c.latent_dim = 1;
                c.n_encoder_layers = 1;
                c.n_decoder_layers = 1;
            }),
        ),
        (
            "2x40 frame, d_model 4",
            with(&|c| {
                c.image_height = 2;
                c.image_width = 40;
                c.d_model = 4;
                c.dt_rank = 1;
            }),
        ),
        (
            "40x2 frame, one joint, one force",
            with(&|c| {
                c.image_height = 40;
                c.image_width = 2;
                c.joints = 1;
                c.forces = 1;
            }),
        ),
        (
            "7x9 frame, d_model 1",
            with(&|c| {
                c.image_height = 7;
                c.image_width = 9;
                c.d_model = 1;
                c.dt_rank = 1;
            }),
        ),
    ]
}

fn write_inputs(dir: &Path, cfg: &ModelConfig) -> (String, String) {
    let frame = dir.join("frame.png");
    let img = image::RgbImage::from_fn(5, 4, |x, y| {
        image::Rgb([(x * 50) as u8, (y * 60) as u8, 90])
    });
    img.save(&frame).unwrap();
    let width = cfg.proprio_width();
    let values: Vec<f32> = (0..cfg.history * width)
        .map(|i| (i % 7) as f32 * 3.5)
        .collect();
    let proprio = dir.join("proprio.csv");
    std::fs::write(
        &proprio,
        autograsp_loaders::csv::format_matrix(&values, width),
    )
    .unwrap();
    (
        frame.to_string_lossy().into_owned(),
        proprio.to_string_lossy().into_owned(),
    )
}

/// `infer --json` succeeded with `chunk × joints` finite numbers.
fn assert_finite_actions(what: &str, out: &Output, cfg: &ModelConfig) {
    assert_eq!(
        out.status.code(),
        Some(0),
        "{what}: exit code; stderr: {}",
        text(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{what}: not JSON ({e}): {}", text(&out.stdout)));
    let rows = json["actions"].as_array().expect("actions array");
    assert_eq!(rows.len(), cfg.chunk, "{what}: rows");
    for row in rows {
        let row = row.as_array().expect("row array");
        assert_eq!(row.len(), cfg.joints, "{what}: joints per row");
        for v in row {
            assert!(
                v.as_f64().is_some_and(f64::is_finite),
                "{what}: non-finite action {v}"
            );
        }
    }
}

fn gpu_required() -> bool {
    std::env::var("AUTOGRASP_REQUIRE_GPU").is_ok_and(|v| v.trim() == "1")
}

#[test]
fn odd_valid_checkpoints_run_on_the_cpu_and_the_gpu() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (what, cfg)) in odd_configs().into_iter().enumerate() {
        let ckpt = dir.path().join(format!("odd{i}.safetensors"));
        autograsp_loaders::init::write_random_checkpoint(&ckpt, &cfg, 7 + i as u64, DType::F32)
            .unwrap_or_else(|e| panic!("{what}: init: {e}"));
        let ckpt = ckpt.to_string_lossy().into_owned();
        let inspect = autograsp(&["inspect", &ckpt]);
        assert_eq!(
            inspect.status.code(),
            Some(0),
            "{what}: inspect: {}",
            text(&inspect.stderr)
        );
        assert!(
            text(&inspect.stdout).contains("validation: OK"),
            "{what}: {}",
            text(&inspect.stdout)
        );
        let case = dir.path().join(format!("case{i}"));
        std::fs::create_dir(&case).unwrap();
        let (frame, proprio) = write_inputs(&case, &cfg);
        for device in ["cpu", "gpu"] {
            let out = autograsp(&[
                "infer",
                "--checkpoint",
                &ckpt,
                "--image",
                &frame,
                "--proprio",
                &proprio,
                "--sample-latent",
                "3",
                "--device",
                device,
                "--json",
            ]);
            let err = text(&out.stderr);
            if device == "gpu"
                && !gpu_required()
                && out.status.code() == Some(2)
                && err.contains("GPU")
            {
                eprintln!("SKIPPED {what} on the gpu: {}", err.trim());
                continue;
            }
            assert_finite_actions(&format!("{what} ({device})"), &out, &cfg);
        }
    }
}
