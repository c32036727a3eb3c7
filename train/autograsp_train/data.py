"""Reading a LeRobot v3.0 dataset (the layout `autograsp collect` writes)
into training samples.

Layout (lerobot's `CODEBASE_VERSION = "v3.0"`):

    meta/info.json                      fps, features, path templates
    meta/stats.json                     per-feature mean/std/min/max
    meta/tasks.parquet                  task strings -> task_index
    meta/episodes/chunk-*/file-*.parquet one row per episode: offsets into
                                        the data and video files
    data/chunk-*/file-*.parquet         one row per frame
    videos/<key>/chunk-*/file-*.mp4     many episodes per file

A sample at dataset row `i` (episode rows `[from, to)`) is
- the frame of row `i` (decoded from the episode's video at
  `from_timestamp + timestamp`),
- the proprio history: `observation.state` of rows `i-p+1 .. i`, the
  episode's first row repeated where that runs before `from` (as the control
  loop's `ProprioHistory` does at the start of a trial),
- the action chunk: `action` of rows `i .. i+k-1`, past `to - 1` padded with
  the episode's last action and marked in `pad` (ACT's `is_pad`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .config import ModelConfig
from .errors import UserError

VIDEO_KEY = "observation.images.wrist"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
# A std below this is treated as "constant feature": normalising by it would
# blow noise up (a force sensor that never fired has std 0), so it becomes 1.
MIN_STD = 1e-3


@dataclass
class Episode:
    index: int
    start: int  # first global row (dataset_from_index), as a position in the arrays below
    stop: int  # one past the last row
    video_file: Path
    video_from_timestamp: float


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise UserError(f"{path}: missing (expected a LeRobot v3.0 dataset file)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object")
    return doc


def _read_parquet(path: Path):
    if not path.is_file():
        raise UserError(f"{path}: missing (expected a LeRobot v3.0 parquet file)")
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for bad files
        raise UserError(f"{path}: not a readable parquet file ({e})") from None


def _column(table, name: str, path: Path) -> np.ndarray:
    if name not in table.column_names:
        raise UserError(f"{path}: missing column {name!r} (found {table.column_names})")
    return table.column(name)


def _vectors(table, name: str, width: int, path: Path) -> np.ndarray:
    import pyarrow as pa
    import pyarrow.compute as pc

    col = _column(table, name, path).combine_chunks()
    if col.null_count:
        raise UserError(f"{path}: column {name!r} has {col.null_count} null rows")
    if not (pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type)):
        raise UserError(f"{path}: column {name!r}: expected lists of {width} numbers, found type {col.type}")
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    if len(lengths) and not (lengths == width).all():
        bad = int(np.nonzero(lengths != width)[0][0])
        raise UserError(f"{path}: column {name!r}, row {bad}: expected {width} values, found {int(lengths[bad])}")
    flat = pc.list_flatten(col).to_numpy(zero_copy_only=False)
    try:
        arr = np.asarray(flat, dtype=np.float32).reshape(-1, width)
    except (ValueError, TypeError):
        raise UserError(f"{path}: column {name!r}: expected numbers") from None
    if not np.isfinite(arr).all():
        raise UserError(f"{path}: column {name!r}: contains a non-finite value")
    return arr


class LeRobotDataset:
    """The frames, states and actions of a LeRobot v3.0 dataset, in memory
    (frames optionally in a memory-mapped cache file)."""

    def __init__(
        self,
        root: str | Path,
        cfg: ModelConfig,
        video_key: str = VIDEO_KEY,
        cache_dir: str | Path | None = None,
        log=None,
    ):
        self.root = Path(root)
        self.cfg = cfg
        self.video_key = video_key
        log = log or (lambda msg: None)
        if not self.root.is_dir():
            raise UserError(f"--dataset {self.root}: no such directory")
        info_path = self.root / "meta/info.json"
        info = _read_json(info_path)
        version = info.get("codebase_version")
        if not (isinstance(version, str) and version.startswith("v3")):
            raise UserError(f"{info_path}: key codebase_version: expected 'v3.0', found {version!r}")
        fps = info.get("fps")
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or fps <= 0:
            raise UserError(f"{info_path}: key fps: expected a positive number, found {fps!r}")
        self.fps = float(fps)
        features = info.get("features")
        if not isinstance(features, dict):
            raise UserError(f"{info_path}: key features: expected an object")
        self._check_feature(info_path, features, STATE_KEY, [cfg.proprio_width])
        self._check_feature(info_path, features, ACTION_KEY, [cfg.joints])
        vid = features.get(video_key)
        if not isinstance(vid, dict) or vid.get("dtype") != "video":
            raise UserError(
                f"{info_path}: features.{video_key}: expected a video feature, found {None if vid is None else vid.get('dtype')!r}"
            )
        shape = vid.get("shape")
        if not (isinstance(shape, list) and len(shape) == 3 and shape[2] == 3):
            raise UserError(f"{info_path}: features.{video_key}.shape: expected [height, width, 3], found {shape!r}")
        self.video_hw = (int(shape[0]), int(shape[1]))
        data_tmpl = info.get("data_path", DEFAULT_DATA_PATH)
        video_tmpl = info.get("video_path", DEFAULT_VIDEO_PATH)

        # Episodes.
        ep_files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise UserError(f"{self.root / 'meta/episodes'}: no chunk-*/file-*.parquet (expected the episodes table)")
        rows = []
        for path in ep_files:
            t = _read_parquet(path)
            cols = {
                "episode_index": _column(t, "episode_index", path).to_pylist(),
                "from": _column(t, "dataset_from_index", path).to_pylist(),
                "to": _column(t, "dataset_to_index", path).to_pylist(),
                "data_chunk": _column(t, "data/chunk_index", path).to_pylist(),
                "data_file": _column(t, "data/file_index", path).to_pylist(),
                "v_chunk": _column(t, f"videos/{video_key}/chunk_index", path).to_pylist(),
                "v_file": _column(t, f"videos/{video_key}/file_index", path).to_pylist(),
                "v_from": _column(t, f"videos/{video_key}/from_timestamp", path).to_pylist(),
            }
            for i in range(t.num_rows):
                rows.append({k: v[i] for k, v in cols.items()} | {"_path": path})
        rows.sort(key=lambda r: r["episode_index"])
        if not rows:
            raise UserError(f"{ep_files[0]}: no episodes")

        # Frame rows from every data file the episodes name.
        data_files = sorted({(r["data_chunk"], r["data_file"]) for r in rows})
        parts = []
        for chunk, file in data_files:
            path = self.root / data_tmpl.format(chunk_index=chunk, file_index=file)
            t = _read_parquet(path)
            parts.append(
                (
                    _column(t, "index", path).to_numpy().astype(np.int64),
                    _column(t, "episode_index", path).to_numpy().astype(np.int64),
                    _column(t, "frame_index", path).to_numpy().astype(np.int64),
                    _column(t, "timestamp", path).to_numpy().astype(np.float64),
                    _vectors(t, STATE_KEY, cfg.proprio_width, path),
                    _vectors(t, ACTION_KEY, cfg.joints, path),
                )
            )
        index, ep_idx, frame_idx, ts, state, action = (np.concatenate(c) for c in zip(*parts))
        order = np.argsort(index, kind="stable")
        index, ep_idx, frame_idx, ts, state, action = (a[order] for a in (index, ep_idx, frame_idx, ts, state, action))
        self.global_index = index
        self.state = state
        self.action = action
        self.timestamp = ts
        pos_of = {int(g): i for i, g in enumerate(index)}

        self.episodes: list[Episode] = []
        for r in rows:
            path = r["_path"]
            a, b = int(r["from"]), int(r["to"])
            if b <= a:
                raise UserError(f"{path}: episode {r['episode_index']}: dataset_to_index {b} <= dataset_from_index {a}")
            if a not in pos_of or (b - 1) not in pos_of:
                raise UserError(
                    f"{path}: episode {r['episode_index']}: rows {a}..{b} are not in the data files (index column)"
                )
            start, stop = pos_of[a], pos_of[b - 1] + 1
            if stop - start != b - a or not (ep_idx[start:stop] == r["episode_index"]).all():
                raise UserError(
                    f"{path}: episode {r['episode_index']}: data rows {a}..{b} are not one contiguous run of that episode"
                )
            expect = np.arange(b - a)
            if not (frame_idx[start:stop] == expect).all():
                raise UserError(f"{path}: episode {r['episode_index']}: frame_index is not 0..{b - a - 1}")
            drift = np.abs(ts[start:stop] - expect / self.fps).max()
            if drift > 1e-4 + 0.5 / self.fps:
                raise UserError(
                    f"{path}: episode {r['episode_index']}: timestamp is not frame_index / fps (off by {drift:.4f} s)"
                )
            video = self.root / video_tmpl.format(
                video_key=video_key, chunk_index=int(r["v_chunk"]), file_index=int(r["v_file"])
            )
            self.episodes.append(Episode(int(r["episode_index"]), start, stop, video, float(r["v_from"])))

        self.stats = self._load_stats(log)
        self.frames = self._decode_frames(cache_dir, log)
        # Which episode every row belongs to (position in self.episodes).
        self.row_episode = np.full(len(index), -1, dtype=np.int64)
        for e_pos, ep in enumerate(self.episodes):
            self.row_episode[ep.start : ep.stop] = e_pos

    # ---------------------------------------------------------------- meta
    @staticmethod
    def _check_feature(path: Path, features: dict, key: str, shape: list[int]) -> None:
        f = features.get(key)
        if not isinstance(f, dict):
            raise UserError(f"{path}: features.{key}: missing")
        if f.get("shape") != shape:
            raise UserError(f"{path}: features.{key}.shape: expected {shape}, found {f.get('shape')!r}")
        if f.get("dtype") not in ("float32", "float64"):
            raise UserError(f"{path}: features.{key}.dtype: expected float32, found {f.get('dtype')!r}")

    def _load_stats(self, log) -> dict[str, np.ndarray]:
        """Mean and std of the state and action: meta/stats.json where it has
        them, else computed from the data rows."""
        path = self.root / "meta/stats.json"
        doc = _read_json(path) if path.is_file() else {}
        out = {}
        for key, data, width in ((STATE_KEY, self.state, self.cfg.proprio_width), (ACTION_KEY, self.action, self.cfg.joints)):
            entry = doc.get(key)
            if isinstance(entry, dict) and "mean" in entry and "std" in entry:
                mean = np.asarray(entry["mean"], dtype=np.float64).reshape(-1)
                std = np.asarray(entry["std"], dtype=np.float64).reshape(-1)
                if mean.shape != (width,) or std.shape != (width,):
                    raise UserError(
                        f"{path}: {key}.mean/std: expected {width} values each, found {mean.size} and {std.size}"
                    )
                if not (np.isfinite(mean).all() and np.isfinite(std).all()):
                    raise UserError(f"{path}: {key}.mean/std: contains a non-finite value")
            else:
                log(f"{path}: no {key} mean/std; computing them from the data")
                mean = data.astype(np.float64).mean(0)
                std = data.astype(np.float64).std(0)
            std = np.where(std < MIN_STD, 1.0, std)
            out[key + ".mean"] = mean.astype(np.float32)
            out[key + ".std"] = std.astype(np.float32)
        return out

    # ---------------------------------------------------------------- video
    def _decode_frames(self, cache_dir, log) -> np.ndarray:
        import av  # PyAV: bundles its own FFmpeg

        h, w = self.cfg.image_height, self.cfg.image_width
        n = len(self.global_index)
        if cache_dir is not None:
            cache_dir = Path(cache_dir)
            cache_dir.mkdir(parents=True, exist_ok=True)
            frames = np.lib.format.open_memmap(cache_dir / "frames.npy", mode="w+", dtype=np.uint8, shape=(n, h, w, 3))
        else:
            frames = np.empty((n, h, w, 3), dtype=np.uint8)
        by_file: dict[Path, list[Episode]] = {}
        for ep in self.episodes:
            by_file.setdefault(ep.video_file, []).append(ep)
        resized_note = False
        for path, eps in by_file.items():
            if not path.is_file():
                raise UserError(f"{path}: missing (the video of episode {eps[0].index})")
            # Wanted frame time (s) -> row position.
            wanted: dict[int, list[int]] = {}
            for ep in eps:
                for row in range(ep.start, ep.stop):
                    t = ep.video_from_timestamp + self.timestamp[row]
                    wanted.setdefault(int(round(t * self.fps)), []).append(row)
            filled = 0
            try:
                with av.open(str(path)) as container:
                    stream = container.streams.video[0]
                    for frame in container.decode(stream):
                        if frame.pts is None:
                            continue
                        slot = int(round(float(frame.pts * stream.time_base) * self.fps))
                        targets = wanted.pop(slot, None)
                        if targets is None:
                            continue
                        img = frame.to_ndarray(format="rgb24")
                        if img.shape[:2] != (h, w):
                            if not resized_note:
                                log(f"{path}: frames are {img.shape[1]}x{img.shape[0]}, resizing to the model's {w}x{h}")
                                resized_note = True
                            img = _resize(img, h, w)
                        for row in targets:
                            frames[row] = img
                            filled += 1
            except av.error.FFmpegError as e:
                raise UserError(f"{path}: cannot decode the video ({e})") from None
            if wanted:
                slot = min(wanted)
                raise UserError(
                    f"{path}: no frame at {slot / self.fps:.4f} s (needed by row {wanted[slot][0]}); "
                    f"{len(wanted)} frame times missing"
                )
        return frames

    # ---------------------------------------------------------------- samples
    def __len__(self) -> int:
        return len(self.global_index)

    def sample(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The batch for these row positions: frame [b,H,W,3] u8, proprio
        [b,p,P], actions [b,k,J], pad [b,k] bool."""
        p, k = self.cfg.history, self.cfg.chunk
        rows = np.asarray(rows, dtype=np.int64)
        starts = np.array([self.episodes[e].start for e in self.row_episode[rows]])
        stops = np.array([self.episodes[e].stop for e in self.row_episode[rows]])
        hist = rows[:, None] + np.arange(-p + 1, 1)[None, :]
        hist = np.maximum(hist, starts[:, None])
        fut = rows[:, None] + np.arange(k)[None, :]
        pad = fut >= stops[:, None]
        fut = np.minimum(fut, stops[:, None] - 1)
        return {
            "frame": self.frames[rows],
            "proprio": self.state[hist],
            "actions": self.action[fut],
            "pad": pad,
        }

    def episode_rows(self, episode_positions) -> np.ndarray:
        return np.concatenate([np.arange(self.episodes[e].start, self.episodes[e].stop) for e in episode_positions])


def _resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Area averaging (PIL's BOX filter): each model pixel the mean of the
    camera pixels it covers, as `autograsp eval` resizes its rendered
    wrist view (`area_resize`), so training and evaluation see the same
    frames."""
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((w, h), Image.BOX))


class ConcatDataset:
    """Several LeRobot v3.0 datasets (e.g. `collect` runs with different
    seeds) as one: episodes in the order given, rows numbered across them.
    The normalisation statistics are computed from all their rows."""

    def __init__(self, parts: list[LeRobotDataset]):
        if not parts:
            raise UserError("--dataset: expected at least one dataset")
        fps = {p.fps for p in parts}
        if len(fps) != 1:
            raise UserError(f"--dataset: the datasets have different fps {sorted(fps)}; expected one rate")
        self.parts = parts
        self.fps = parts[0].fps
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.episode_of = [(i, e) for i, p in enumerate(parts) for e in range(len(p.episodes))]
        self.episodes = [parts[i].episodes[e] for i, e in self.episode_of]
        if len(parts) == 1:
            self.stats = parts[0].stats
        else:
            self.stats = {}
            for key, attr in ((STATE_KEY, "state"), (ACTION_KEY, "action")):
                data = np.concatenate([getattr(p, attr) for p in parts]).astype(np.float64)
                std = data.std(0)
                self.stats[key + ".mean"] = data.mean(0).astype(np.float32)
                self.stats[key + ".std"] = np.where(std < MIN_STD, 1.0, std).astype(np.float32)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def sample(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        rows = np.asarray(rows, dtype=np.int64)
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        out: dict[str, np.ndarray] | None = None
        for i in np.unique(part):
            sel = np.nonzero(part == i)[0]
            b = self.parts[i].sample(rows[sel] - self.offsets[i])
            if out is None:
                out = {k: np.empty((len(rows),) + v.shape[1:], dtype=v.dtype) for k, v in b.items()}
            for k, v in b.items():
                out[k][sel] = v
        assert out is not None
        return out

    def episode_rows(self, episode_positions) -> np.ndarray:
        return np.concatenate(
            [
                self.parts[i].episode_rows([e]) + self.offsets[i]
                for i, e in (self.episode_of[p] for p in episode_positions)
            ]
        )


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """ACT holds out about 20 % of the episodes for validation; with one
    episode there is nothing to hold out."""
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = max(1, int(math.floor(n * val_fraction))) if n >= 2 and val_fraction > 0 else 0
    return sorted(order[n_val:]), sorted(order[:n_val])
