"""A small, independent writer of LeRobot v3.0 datasets for the tests,
written from the published format (lerobot 0.4.x, `CODEBASE_VERSION =
"v3.0"`), not from the reader in `autograsp_train.data`:

    meta/info.json, meta/stats.json, meta/tasks.parquet,
    meta/episodes/chunk-000/file-000.parquet,
    data/chunk-000/file-000.parquet,
    videos/observation.images.wrist/chunk-000/file-000.mp4

Episodes share one data file and one video file (H.264 yuv420p through
PyAV, or mpeg4), as lerobot packs them; `episodes_per_file` spreads them
over several files (file-000, file-001, ...), each video starting at 0 s. `synthetic_episodes` makes a scene
whose actions depend on the image and the proprioception, so a model can
learn something from it.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

VIDEO_KEY = "observation.images.wrist"
JOINT_NAMES = ["index", "middle", "ring", "pinky", "thumb_flexor", "thumb_rotator"]


def synthetic_episodes(n: int, length: int, height: int, width: int, seed: int) -> list[dict]:
    """`n` episodes of `length` frames: a coloured disc approaches the camera
    centre (it grows), the hand closes in proportion, forces rise once the
    fingers pass 40 degrees, then the disc recedes and the hand opens."""
    rng = np.random.default_rng(seed)
    eps = []
    yy, xx = np.mgrid[0:height, 0:width]
    for _ in range(n):
        colour = rng.integers(40, 255, size=3)
        cy = height / 2 + rng.uniform(-0.15, 0.15) * height
        cx = width / 2 + rng.uniform(-0.15, 0.15) * width
        phase = np.sin(np.linspace(0, np.pi, length)) ** 2  # 0 -> 1 -> 0
        frames = np.empty((length, height, width, 3), dtype=np.uint8)
        action = np.empty((length, 6), dtype=np.float32)
        state = np.empty((length, 36), dtype=np.float32)
        joints = np.full(6, 5.0)
        for t in range(length):
            r = 3 + phase[t] * 0.4 * min(height, width)
            img = np.full((height, width, 3), 90, dtype=np.uint8)
            img[((yy - cy) ** 2 + (xx - cx) ** 2) <= r * r] = colour
            frames[t] = img
            target = 5.0 + 80.0 * phase[t] * np.array([1.0, 1.0, 0.9, 0.8, 0.7, 0.3])
            action[t] = target
            joints = joints + 0.5 * (target - joints)  # the hand lags its command
            forces = np.clip(joints.mean() - 40.0, 0, None) * rng.uniform(0.8, 1.2, size=30)
            state[t, :6] = joints
            state[t, 6:] = forces
        eps.append({"frames": frames, "state": state, "action": action})
    return eps


def _stats(x: np.ndarray) -> dict:
    x = x.astype(np.float64)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [int(x.shape[0])],
    }


def write_dataset(root: str | Path, episodes: list[dict], fps: int = 30, codec: str = "libx264",
                  task: str = "grasp and release", write_stats: bool = True,
                  episodes_per_file: int | None = None) -> Path:
    root = Path(root)
    h, w = episodes[0]["frames"].shape[1:3]
    for sub in ("meta/episodes/chunk-000", "data/chunk-000", f"videos/{VIDEO_KEY}/chunk-000"):
        (root / sub).mkdir(parents=True, exist_ok=True)

    per_file = episodes_per_file or len(episodes)
    file_of = [e // per_file for e in range(len(episodes))]

    # ---- video: the episodes of each file back to back
    for f in sorted(set(file_of)):
        video_path = root / f"videos/{VIDEO_KEY}/chunk-000/file-{f:03d}.mp4"
        with av.open(str(video_path), mode="w") as out:
            stream = out.add_stream(codec, rate=fps)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            stream.time_base = Fraction(1, fps)
            if codec == "libx264":
                stream.options = {"crf": "10", "g": "2"}
            else:
                stream.bit_rate = 4_000_000
            pts = 0
            for e, ep in enumerate(episodes):
                if file_of[e] != f:
                    continue
                for img in ep["frames"]:
                    frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                    frame.pts = pts
                    frame.time_base = Fraction(1, fps)
                    pts += 1
                    for packet in stream.encode(frame):
                        out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)

    # ---- frame rows, one data file per video file
    names = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")
    cols_of = {f: {k: [] for k in names} for f in set(file_of)}
    ep_rows = []
    index = 0
    video_t = {f: 0.0 for f in set(file_of)}
    for e, ep in enumerate(episodes):
        n = len(ep["frames"])
        f = file_of[e]
        cols = cols_of[f]
        ep_rows.append(
            {
                "episode_index": e,
                "tasks": [task],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": f,
                "dataset_from_index": index,
                "dataset_to_index": index + n,
                f"videos/{VIDEO_KEY}/chunk_index": 0,
                f"videos/{VIDEO_KEY}/file_index": f,
                f"videos/{VIDEO_KEY}/from_timestamp": video_t[f],
                f"videos/{VIDEO_KEY}/to_timestamp": video_t[f] + n / fps,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        for t in range(n):
            cols["observation.state"].append(ep["state"][t].tolist())
            cols["action"].append(ep["action"][t].tolist())
            cols["timestamp"].append(t / fps)
            cols["frame_index"].append(t)
            cols["episode_index"].append(e)
            cols["index"].append(index)
            cols["task_index"].append(0)
            index += 1
        video_t[f] += n / fps
    for f, cols in cols_of.items():
        table = pa.table(
            {
                "observation.state": pa.array(cols["observation.state"], type=pa.list_(pa.float32(), 36)),
                "action": pa.array(cols["action"], type=pa.list_(pa.float32(), 6)),
                "timestamp": pa.array(cols["timestamp"], type=pa.float32()),
                "frame_index": pa.array(cols["frame_index"], type=pa.int64()),
                "episode_index": pa.array(cols["episode_index"], type=pa.int64()),
                "index": pa.array(cols["index"], type=pa.int64()),
                "task_index": pa.array(cols["task_index"], type=pa.int64()),
            }
        )
        pq.write_table(table, root / f"data/chunk-000/file-{f:03d}.parquet")
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": [task]}), root / "meta/tasks.parquet")

    state = np.concatenate([ep["state"] for ep in episodes])
    action = np.concatenate([ep["action"] for ep in episodes])
    frames = np.concatenate([ep["frames"] for ep in episodes]).reshape(-1, 3) / 255.0
    if write_stats:
        img_stats = _stats(frames)
        img_stats = {k: ([[[v]] for v in vals] if k != "count" else vals) for k, vals in img_stats.items()}
        stats = {
            "observation.state": _stats(state),
            "action": _stats(action),
            VIDEO_KEY: img_stats,
        }
        (root / "meta/stats.json").write_text(json.dumps(stats, indent=2))

    scalar = {"shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "psyonic_ability_hand",
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            VIDEO_KEY: {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": "h264" if codec == "libx264" else codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            },
            "observation.state": {
                "dtype": "float32",
                "shape": [36],
                "names": [f"{j}_deg" for j in JOINT_NAMES] + [f"force_{i}" for i in range(30)],
            },
            "action": {"dtype": "float32", "shape": [6], "names": [f"{j}_deg" for j in JOINT_NAMES]},
            "timestamp": {"dtype": "float32", **scalar},
            "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar},
            "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return root
