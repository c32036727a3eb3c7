"""A dataset that `autograsp collect` writes (the scripted demonstrator on
the simulated hand) reads back, trains, exports and runs in the engine."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from autograsp_train.config import ModelConfig
from autograsp_train.data import LeRobotDataset
from conftest import TINY, run_train
from test_roundtrip import compare, write_inputs


@pytest.fixture(scope="module")
def collected(autograsp_bin, tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    proc = subprocess.run(
        [str(autograsp_bin), "collect", "--hand", "sim", "--synthetic", "--teleop", "scripted",
         "--out", str(out), "--episodes", "2", "--episode-seconds", "1", "--seed", "4"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out


def test_collect_dataset_reads_back(collected):
    info = json.loads((collected / "meta/info.json").read_text())
    fps = info["fps"]
    ds = LeRobotDataset(collected, ModelConfig.paper())
    assert len(ds.episodes) == 2 and len(ds) == info["total_frames"]
    assert fps <= len(ds) <= 2 * fps  # 1 s episodes (a dropped step under load loses a frame)
    assert ds.frames.shape == (len(ds), 240, 320, 3)
    assert ds.frames.std() > 1.0  # real pictures, not a blank fill
    b = ds.sample(np.array([0, len(ds) - 1]))
    assert b["proprio"].shape == (2, 30, 36) and b["actions"].shape == (2, 20, 6)
    assert b["pad"][1].tolist() == [False] + [True] * 19


def test_fit_export_infer_on_a_collect_dataset(collected, autograsp_bin, tmp_path):
    run = tmp_path / "run"
    run_train("fit", "--dataset", str(collected), "--config", "tiny", "--out", str(run),
              "--steps", "2", "--batch", "2", "--threads", "1")
    policy = tmp_path / "policy.safetensors"
    run_train("export", str(run / "last.pt"), "--out", str(policy))
    compare("tiny trained on collect's dataset", autograsp_bin, policy, write_inputs(tmp_path / "in", TINY, seed=9), "cpu")
