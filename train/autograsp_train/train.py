"""`fit`: the ACT recipe on a LeRobot v3.0 dataset.

L1 on the normalised action chunk (padded steps masked out) + 10 x KL,
AdamW (lr 1e-5 for `policy.backbone.*`, 1e-4 for everything else, weight
decay 1e-4), batches of random rows of the training episodes. Writes

    RUN/config.json                the model and encoder sizes, the recipe
    RUN/loss.csv                   step, loss, l1, kl, val_l1, lr, elapsed_s
    RUN/checkpoints/step-N.pt      every --save-every steps and at the end
    RUN/last.pt                    the latest of them
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import EncoderConfig, ModelConfig, TrainConfig
from .data import ACTION_KEY, STATE_KEY, ConcatDataset, LeRobotDataset, split_episodes
from .errors import UserError
from .model import TRUNK_PARTS, VTMVAE, vae_loss

RUN_FORMAT = "autograsp-train-run"


@dataclass
class Recipe:
    steps: int = 2000
    batch: int = 8
    lr: float = 1e-4
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    kl_weight: float = 10.0
    seed: int = 0
    val_fraction: float = 0.2
    eval_every: int = 100
    save_every: int = 1000
    threads: int = 0
    device: str = "cpu"
    # Keep the backbone at its initial weights (only its BatchNorm
    # statistics are fitted to the training frames) and train the rest on
    # its cached output: a from-scratch ResNet-18 at lr 1e-5 barely moves
    # in a CPU-sized run anyway, and this costs one forward pass per frame.
    freeze_backbone: bool = False
    # Or freeze only the trunk up to and including this part (one of
    # `TRUNK_PARTS`: "stem", "layer1" .. "layer4"; "layer4" is the whole
    # backbone, as `freeze_backbone`): its output is cached, and the later
    # parts train at `lr_backbone` on it. A from-scratch ResNet's last
    # layer learns the task's visual cue (the object between the fingers)
    # for a quarter of the backbone's cost at these frame sizes.
    freeze_until: str = ""
    bn_frames: int = 1024
    # Train on every n-th frame of each episode only (the history and the
    # chunk still come from every frame): fewer backbone passes to cache.
    anchor_stride: int = 1


def frozen_parts(r: Recipe) -> int:
    """How many of `TRUNK_PARTS` the recipe freezes (0: none)."""
    if r.freeze_backbone and r.freeze_until not in ("", TRUNK_PARTS[-1]):
        raise UserError(f"--freeze-backbone and --freeze-backbone-until {r.freeze_until}: give one of them")
    if r.freeze_backbone:
        return len(TRUNK_PARTS)
    if r.freeze_until == "":
        return 0
    if r.freeze_until not in TRUNK_PARTS:
        raise UserError(f"--freeze-backbone-until: expected one of {', '.join(TRUNK_PARTS)}, found {r.freeze_until!r}")
    return TRUNK_PARTS.index(r.freeze_until) + 1


def _param_groups(model: VTMVAE, r: Recipe) -> list[dict]:
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (backbone if name.startswith("policy.backbone.") else rest).append(p)
    return [
        {"params": backbone, "lr": r.lr_backbone},
        {"params": rest, "lr": r.lr},
    ]


def _batch_to_torch(b: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {
        "frame": torch.from_numpy(np.ascontiguousarray(b["frame"])).to(device),
        "proprio": torch.from_numpy(b["proprio"]).to(device),
        "actions": torch.from_numpy(b["actions"]).to(device),
        "pad": torch.from_numpy(b["pad"]).to(device),
    }


def calibrate_batch_norm(model: VTMVAE, ds, rows: np.ndarray, n: int, seed: int, device, log, frozen: int = len(TRUNK_PARTS)) -> None:
    """Fits the backbone's BatchNorm running statistics to `n` random
    training frames (cumulative averages over batches of 64, no gradient),
    then freezes the first `frozen` trunk parts: the frozen part normalises
    what it sees; the parts after it train on from these statistics."""
    bb = model.policy.backbone
    bns = [m for m in bb.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    pick = np.random.default_rng(seed + 3).choice(rows, size=min(n, len(rows)), replace=False)
    t0 = time.time()
    bb.train()
    with torch.no_grad():
        for i in range(0, len(pick), 64):
            frames = torch.from_numpy(np.ascontiguousarray(ds.sample(pick[i : i + 64])["frame"])).to(device)
            model.policy.features(frames)
    bb.eval()
    for m in bns:
        m.momentum = 0.1
    for part in TRUNK_PARTS[:frozen]:
        for mod in bb.part_modules(part):
            for p in mod.parameters():
                p.requires_grad_(False)
    what = "backbone" if frozen == len(TRUNK_PARTS) else f"backbone up to {TRUNK_PARTS[frozen - 1]}"
    log(f"{what} frozen: BatchNorm statistics fitted to {len(pick)} frames in {time.time() - t0:.1f} s")


def set_train_mode(model: VTMVAE, training: bool, frozen: int) -> None:
    """Training mode for the trained parts; the frozen trunk parts stay in
    eval mode (their BatchNorm statistics fixed)."""
    model.train(training)
    for part in TRUNK_PARTS[:frozen]:
        for mod in model.policy.backbone.part_modules(part):
            mod.eval()


def cache_features(model: VTMVAE, ds, rows: np.ndarray, device, log, frozen: int = len(TRUNK_PARTS)) -> np.ndarray:
    """The frozen trunk prefix's output for `rows`, F16 indexed by row
    (other rows are left unset: only `rows` are sampled): the backbone's
    features [n, Hf, Wf, 512] when it is frozen whole, else the NCHW output
    of part `frozen - 1`."""
    bb = model.policy.backbone
    bb.eval()
    out = None
    t0 = time.time()
    with torch.no_grad():
        for i in range(0, len(rows), 128):
            r = rows[i : i + 128]
            frames = torch.from_numpy(np.ascontiguousarray(ds.sample(r)["frame"])).to(device)
            y = bb.run_parts(model.policy.normalise_frame(frames), 0, frozen - 1)
            if frozen == len(TRUNK_PARTS):
                y = y.permute(0, 2, 3, 1)
            y = y.cpu().numpy().astype(np.float16)
            if out is None:
                out = np.empty((len(ds),) + y.shape[1:], dtype=np.float16)
            out[r] = y
    what = "backbone" if frozen == len(TRUNK_PARTS) else TRUNK_PARTS[frozen - 1]
    shape = "x".join(str(v) for v in out.shape[1:]) if out is not None else "-"
    log(f"{what} output ({shape}) cached for {len(rows)} frames in {time.time() - t0:.1f} s")
    return out


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: torch sees no CUDA device (use --device cpu)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"--device: expected cpu, cuda or auto, found {name!r}")
    return torch.device(name)


def save_run_checkpoint(path: Path, model: VTMVAE, opt, step: int, tc: TrainConfig, recipe: Recipe, dataset: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "format": RUN_FORMAT,
            "step": step,
            "model_config": tc.model.to_dict(),
            "encoder_config": tc.encoder.to_dict(),
            "recipe": recipe.__dict__,
            "dataset": dataset,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
        },
        tmp,
    )
    os.replace(tmp, path)


def load_run_checkpoint(path: str | Path) -> tuple[TrainConfig, dict]:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"{path}: not a PyTorch checkpoint ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or ck.get("format") != RUN_FORMAT:
        raise UserError(f"{path}: key format: expected {RUN_FORMAT!r}")
    model = ModelConfig.from_dict(str(path), ck["model_config"])
    enc = EncoderConfig(**ck["encoder_config"])
    return TrainConfig(model, enc), ck


def fit(dataset_dir: str | list[str], tc: TrainConfig, out: str, recipe: Recipe, log=None) -> dict:
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if recipe.steps < 1 or recipe.batch < 1:
        raise UserError(f"--steps and --batch: expected >= 1, found {recipe.steps} and {recipe.batch}")
    device = resolve_device(recipe.device)
    if recipe.threads > 0:
        torch.set_num_threads(recipe.threads)
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(recipe.seed)
    rng = np.random.default_rng(recipe.seed)
    cfg = tc.model

    t0 = time.time()
    dirs = [dataset_dir] if isinstance(dataset_dir, (str, Path)) else list(dataset_dir)
    if len(dirs) == 1:
        ds = LeRobotDataset(dirs[0], cfg, cache_dir=run / "cache", log=log)
    else:
        ds = ConcatDataset([LeRobotDataset(d, cfg, cache_dir=run / "cache" / str(i), log=log) for i, d in enumerate(dirs)])
    dataset_dir = ",".join(str(d) for d in dirs)
    train_eps, val_eps = split_episodes(len(ds.episodes), recipe.val_fraction, recipe.seed)
    if recipe.anchor_stride < 1:
        raise UserError(f"--anchor-stride: expected >= 1, found {recipe.anchor_stride}")
    train_rows = ds.episode_rows(train_eps)[:: recipe.anchor_stride]
    val_rows = ds.episode_rows(val_eps)[:: recipe.anchor_stride] if val_eps else None
    log(
        f"dataset {dataset_dir}: {len(ds.episodes)} episodes, {len(ds)} frames at {ds.fps:g} fps; "
        f"{len(train_eps)} for training, {len(val_eps)} held out; loaded in {time.time() - t0:.1f} s"
    )

    model = VTMVAE(cfg, tc.encoder)
    with torch.no_grad():
        n = model.policy.norm
        n.proprio_mean.copy_(torch.from_numpy(ds.stats[STATE_KEY + ".mean"]))
        n.proprio_std.copy_(torch.from_numpy(ds.stats[STATE_KEY + ".std"]))
        n.action_mean.copy_(torch.from_numpy(ds.stats[ACTION_KEY + ".mean"]))
        n.action_std.copy_(torch.from_numpy(ds.stats[ACTION_KEY + ".std"]))
    model.to(device)
    feats = None
    frozen = frozen_parts(recipe)
    if frozen:
        calibrate_batch_norm(model, ds, train_rows, recipe.bn_frames, recipe.seed, device, log, frozen)
        feats = cache_features(model, ds, np.sort(np.concatenate([train_rows] + ([val_rows] if val_rows is not None else []))), device, log, frozen)
    groups = [g for g in _param_groups(model, recipe) if g["params"]]
    opt = torch.optim.AdamW(groups, weight_decay=recipe.weight_decay)

    def batch(rows: np.ndarray) -> dict[str, torch.Tensor]:
        b = _batch_to_torch(ds.sample(rows), device)
        if feats is None:
            b["features"] = None
        else:
            cached = torch.from_numpy(feats[rows].astype(np.float32)).to(device)
            b["features"] = cached if frozen == len(TRUNK_PARTS) else model.policy.features_from(cached, frozen)
        return b

    (run / "config.json").write_text(
        json.dumps(
            {"model": cfg.to_dict(), "encoder": tc.encoder.to_dict(), "recipe": recipe.__dict__, "dataset": str(dataset_dir)},
            indent=2,
        )
    )
    loss_path = run / "loss.csv"
    fields = ["step", "loss", "l1", "kl", "val_l1", "lr", "elapsed_s"]
    csv_file = loss_path.open("w", newline="")
    writer = csv.writer(csv_file)
    writer.writerow(fields)

    try:
        from tqdm import tqdm

        bar = tqdm(total=recipe.steps, desc="fit", unit="step", disable=None, dynamic_ncols=True)
    except ImportError:  # tqdm is a dependency; this only guards odd installs
        bar = None

    def validate() -> float:
        if val_rows is None:
            return float("nan")
        model.eval()
        vr = np.random.default_rng(recipe.seed + 2).choice(val_rows, size=min(len(val_rows), 4 * recipe.batch), replace=False)
        total, count = 0.0, 0
        with torch.no_grad():
            for i in range(0, len(vr), recipe.batch):
                b = batch(vr[i : i + recipe.batch])
                # z = 0 (the prior's mean), as at inference.
                z = torch.zeros(len(b["frame"]), cfg.latent_dim, device=device)
                pred = model.policy(b["frame"], b["proprio"], z, features=b["features"])["actions_norm"]
                target = model.policy.normalise_actions(b["actions"])
                valid = (~b["pad"]).unsqueeze(-1).float()
                total += float(((pred - target).abs() * valid).sum())
                count += float(valid.sum()) * cfg.joints
        set_train_mode(model, True, frozen)
        return total / max(count, 1.0)

    # The initial weights too, so a run can be compared with where it began.
    save_run_checkpoint(run / "checkpoints" / "step-0.pt", model, opt, 0, tc, recipe, str(dataset_dir))
    history = []
    set_train_mode(model, True, frozen)
    start = time.time()
    last_ck = None
    for step in range(1, recipe.steps + 1):
        rows = rng.choice(train_rows, size=recipe.batch, replace=len(train_rows) < recipe.batch)
        b = batch(rows)
        out_ = model(b["frame"], b["proprio"], b["actions"], b["pad"], features=b["features"])
        loss, l1, kl = vae_loss(out_, b["pad"], recipe.kl_weight)
        if not torch.isfinite(loss):
            raise UserError(f"step {step}: the loss is not finite ({loss.item()}); lower --lr or check the dataset")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        val = validate() if (step % recipe.eval_every == 0 or step == recipe.steps) else float("nan")
        row = [step, loss.item(), l1.item(), kl.item(), val, recipe.lr, time.time() - start]
        writer.writerow([f"{v:.6g}" if isinstance(v, float) and not math.isnan(v) else ("" if isinstance(v, float) else v) for v in row])
        csv_file.flush()
        history.append(row)
        if bar is not None:
            bar.set_postfix(loss=f"{row[1]:.4f}", l1=f"{row[2]:.4f}", kl=f"{row[3]:.4f}")
            bar.update(1)
        if step % recipe.save_every == 0 or step == recipe.steps:
            last_ck = run / "checkpoints" / f"step-{step}.pt"
            save_run_checkpoint(last_ck, model, opt, step, tc, recipe, str(dataset_dir))
    if bar is not None:
        bar.close()
    csv_file.close()
    last = run / "last.pt"
    tmp = last.with_name("last.pt.tmp")
    tmp.write_bytes(last_ck.read_bytes())
    os.replace(tmp, last)
    elapsed = time.time() - start
    first_l1, final_l1 = history[0][2], history[-1][2]
    log(
        f"fit: {recipe.steps} steps in {elapsed:.1f} s ({elapsed / recipe.steps:.3f} s/step); "
        f"l1 {first_l1:.4f} -> {final_l1:.4f}; checkpoint {last}"
    )
    return {"steps": recipe.steps, "elapsed_s": elapsed, "history": history, "last": str(last)}
