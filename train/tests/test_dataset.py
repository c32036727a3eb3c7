"""A LeRobot v3.0 dataset written by the independent test writer
(lerobot_writer.py) reads back: frames in order, states and actions exact,
the history and chunks built as the control loop and ACT build them."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from autograsp_train.config import ModelConfig
from autograsp_train.data import LeRobotDataset, split_episodes
from autograsp_train.errors import UserError
from lerobot_writer import synthetic_episodes, write_dataset

CFG = ModelConfig.tiny()  # history 4, chunk 5, 64x80


@pytest.mark.parametrize("codec", ["libx264", "mpeg4"])
def test_round_trip(tmp_path, codec):
    eps = synthetic_episodes(3, 9, CFG.image_height, CFG.image_width, seed=1)
    root = write_dataset(tmp_path / "ds", eps, codec=codec)
    ds = LeRobotDataset(root, CFG)
    assert len(ds) == 27 and len(ds.episodes) == 3 and ds.fps == 30
    frames = np.concatenate([e["frames"] for e in eps]).astype(np.int32)
    state = np.concatenate([e["state"] for e in eps])
    action = np.concatenate([e["action"] for e in eps])
    np.testing.assert_array_equal(ds.state, state)
    np.testing.assert_array_equal(ds.action, action)
    got = ds.frames.astype(np.int32)
    err = np.abs(got - frames).mean(axis=(1, 2, 3))
    print(f"{codec}: mean |decoded - written| per frame: max {err.max():.2f} of 255")
    assert err.max() < 4.0
    # Each decoded frame is nearest to the frame written at its row (no shift).
    for i in range(len(ds)):
        dist = np.abs(frames - got[i]).mean(axis=(1, 2, 3))
        assert int(dist.argmin()) == i or dist[i] == dist.min(), f"row {i} decoded as frame {dist.argmin()}"
    # Statistics come from meta/stats.json.
    np.testing.assert_allclose(ds.stats["action.mean"], action.mean(0), rtol=1e-5)
    np.testing.assert_allclose(ds.stats["action.std"], action.std(0), rtol=1e-4)


def test_episodes_spread_over_several_files(tmp_path):
    eps = synthetic_episodes(5, 6, CFG.image_height, CFG.image_width, seed=5)
    root = write_dataset(tmp_path / "ds", eps, episodes_per_file=2)
    assert len(list((root / "data/chunk-000").iterdir())) == 3
    ds = LeRobotDataset(root, CFG)
    assert [e.video_file.name for e in ds.episodes] == ["file-000.mp4"] * 2 + ["file-001.mp4"] * 2 + ["file-002.mp4"]
    np.testing.assert_array_equal(ds.action, np.concatenate([e["action"] for e in eps]))
    frames = np.concatenate([e["frames"] for e in eps]).astype(np.int32)
    for i in range(len(ds)):
        dist = np.abs(frames - ds.frames[i].astype(np.int32)).mean(axis=(1, 2, 3))
        assert dist[i] == dist.min() and dist[i] < 4.0, f"row {i}"


def test_history_and_chunks(tmp_path):
    eps = synthetic_episodes(2, 7, CFG.image_height, CFG.image_width, seed=2)
    ds = LeRobotDataset(write_dataset(tmp_path / "ds", eps), CFG)
    # Second episode, its first row (global 7): history = that sample 4 times.
    b = ds.sample(np.array([7, 8, 13, 5]))
    s1, a1 = eps[1]["state"], eps[1]["action"]
    np.testing.assert_array_equal(b["proprio"][0], np.repeat(s1[:1], 4, axis=0))
    np.testing.assert_array_equal(b["proprio"][1], np.stack([s1[0], s1[0], s1[0], s1[1]]))
    np.testing.assert_array_equal(b["actions"][0], a1[0:5])
    assert not b["pad"][0].any()
    # Last row of episode 1: chunk = its action then 4 copies of it, padded.
    np.testing.assert_array_equal(b["actions"][2], np.repeat(a1[6:7], 5, axis=0))
    assert b["pad"][2].tolist() == [False, True, True, True, True]
    np.testing.assert_array_equal(b["proprio"][2], s1[3:7])
    # Row 5 of episode 0: chunk runs past its end (rows 5, 6 valid), not into episode 1.
    a0 = eps[0]["action"]
    np.testing.assert_array_equal(b["actions"][3], np.stack([a0[5], a0[6], a0[6], a0[6], a0[6]]))
    assert b["pad"][3].tolist() == [False, False, True, True, True]
    np.testing.assert_array_equal(b["frame"][0], ds.frames[7])


def test_stats_computed_when_absent_and_constant_features_get_unit_std(tmp_path):
    eps = synthetic_episodes(2, 6, CFG.image_height, CFG.image_width, seed=3)
    for e in eps:
        e["state"][:, 10] = 4.0  # a force sensor that never changes
    ds = LeRobotDataset(write_dataset(tmp_path / "ds", eps, write_stats=False), CFG)
    state = np.concatenate([e["state"] for e in eps])
    np.testing.assert_allclose(ds.stats["observation.state.mean"], state.mean(0), rtol=1e-5)
    assert ds.stats["observation.state.std"][10] == 1.0


def test_split_holds_out_a_fifth():
    train, val = split_episodes(10, 0.2, seed=0)
    assert len(val) == 2 and sorted(train + val) == list(range(10))
    assert split_episodes(1, 0.2, 0) == ([0], [])


@pytest.fixture()
def small(tmp_path):
    eps = synthetic_episodes(2, 5, CFG.image_height, CFG.image_width, seed=4)
    return write_dataset(tmp_path / "ds", eps)


def test_wrong_state_width_is_named(small):
    info = json.loads((small / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [35]
    (small / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match=r"features.observation.state.shape: expected \[36\], found \[35\]"):
        LeRobotDataset(small, CFG)


def test_missing_column_is_named(small):
    path = small / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    pq.write_table(t.drop(["dataset_to_index"]), path)
    with pytest.raises(UserError, match="missing column 'dataset_to_index'"):
        LeRobotDataset(small, CFG)


def test_missing_video_is_named(small):
    shutil.rmtree(small / "videos")
    with pytest.raises(UserError, match="file-000.mp4: missing"):
        LeRobotDataset(small, CFG)


def test_truncated_video_is_an_error(small):
    path = small / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(UserError, match="file-000.mp4"):
        LeRobotDataset(small, CFG)


def test_wrong_version_is_named(small):
    info = json.loads((small / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (small / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="codebase_version: expected 'v3.0', found 'v2.1'"):
        LeRobotDataset(small, CFG)
