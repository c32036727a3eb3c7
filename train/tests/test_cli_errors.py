"""Bad input at the command line: one line on stderr naming the file/key,
exit code 2, no traceback."""

from __future__ import annotations

import json

import pytest

from conftest import run_train
from lerobot_writer import synthetic_episodes, write_dataset


def one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_fit_missing_dataset(tmp_path):
    # As a user runs it: a separate `python -m autograsp_train`.
    one_line_error(run_train("fit", "--dataset", str(tmp_path / "nope"), "--config", "tiny", "--out", str(tmp_path / "r"),
                             check=False, subprocess_=True),
                   "nope", "no such directory")


def test_fit_bad_config_file(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"preset": "tiny", "model": {"d_state": 0}}))
    one_line_error(run_train("fit", "--dataset", str(tmp_path), "--config", str(cfg), "--out", str(tmp_path / "r"), check=False),
                   "c.json", "d_state", "found 0")
    cfg.write_text("{not json")
    one_line_error(run_train("fit", "--dataset", str(tmp_path), "--config", str(cfg), "--out", str(tmp_path / "r"), check=False),
                   "c.json", "not a JSON config")
    one_line_error(run_train("fit", "--dataset", str(tmp_path), "--config", "huge", "--out", str(tmp_path / "r"), check=False),
                   "--config huge")


def test_fit_dataset_of_the_wrong_frame_count(tmp_path):
    eps = synthetic_episodes(1, 4, 64, 80, seed=0)
    root = write_dataset(tmp_path / "ds", eps)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [7]
    (root / "meta/info.json").write_text(json.dumps(info))
    one_line_error(run_train("fit", "--dataset", str(root), "--config", "tiny", "--out", str(tmp_path / "r"), check=False),
                   "info.json", "features.action.shape", "expected [6], found [7]")


def test_bad_usage_is_one_line():
    one_line_error(run_train("fit", "--steps", "0", check=False, subprocess_=True), "--steps")
    one_line_error(run_train("predict", check=False), "required")


def test_predict_bad_inputs(fixtures, tmp_path):
    ckpt = str(fixtures / "tiny" / "checkpoint.safetensors")
    frame = str(fixtures / "tiny" / "frame.png")
    h = tmp_path / "h.csv"
    h.write_text("1,2,3\n")
    one_line_error(run_train("predict", ckpt, "--image", frame, "--proprio", str(h), check=False),
                   "h.csv", "line 1: expected 36 columns, found 3")
    h.write_text("\n".join(",".join(["0"] * 36) for _ in range(3)))
    one_line_error(run_train("predict", ckpt, "--image", frame, "--proprio", str(h), check=False),
                   "h.csv", "expected 4 rows of 36 values, found 3 rows")
    h.write_text("\n".join(",".join(["0"] * 35 + ["x"]) for _ in range(4)))
    one_line_error(run_train("predict", ckpt, "--image", frame, "--proprio", str(h), check=False),
                   "column 36", "'x' is not a number")
    h.write_text("\n".join(",".join(["0"] * 36) for _ in range(4)))
    not_image = tmp_path / "f.png"
    not_image.write_text("hello")
    one_line_error(run_train("predict", ckpt, "--image", str(not_image), "--proprio", str(h), check=False), "f.png")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{}")
    one_line_error(run_train("predict", str(bad), "--image", frame, "--proprio", str(h), check=False), "bad.safetensors")


def test_export_bad_inputs(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    one_line_error(run_train("export", str(junk), "--out", str(tmp_path / "o.safetensors"), check=False), "junk.pt")
    one_line_error(run_train("export", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o.safetensors"), check=False),
                   "none.pt", "no such file")


def test_fit_cuda_without_cuda(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the error under test cannot happen")
    one_line_error(run_train("fit", "--dataset", str(tmp_path), "--config", "tiny", "--out", str(tmp_path / "r"),
                             "--device", "cuda", check=False), "--device cuda", "no CUDA device")
