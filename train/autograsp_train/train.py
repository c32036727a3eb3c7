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
from .data import ACTION_KEY, STATE_KEY, LeRobotDataset, split_episodes
from .errors import UserError
from .model import VTMVAE, vae_loss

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


def _param_groups(model: VTMVAE, r: Recipe) -> list[dict]:
    backbone, rest = [], []
    for name, p in model.named_parameters():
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


def fit(dataset_dir: str, tc: TrainConfig, out: str, recipe: Recipe, log=None) -> dict:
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
    ds = LeRobotDataset(dataset_dir, cfg, cache_dir=run / "cache", log=log)
    train_eps, val_eps = split_episodes(len(ds.episodes), recipe.val_fraction, recipe.seed)
    train_rows = ds.episode_rows(train_eps)
    val_rows = ds.episode_rows(val_eps) if val_eps else None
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
    opt = torch.optim.AdamW(_param_groups(model, recipe), weight_decay=recipe.weight_decay)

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
                b = _batch_to_torch(ds.sample(vr[i : i + recipe.batch]), device)
                # z = 0 (the prior's mean), as at inference.
                z = torch.zeros(len(b["frame"]), cfg.latent_dim, device=device)
                pred = model.policy(b["frame"], b["proprio"], z)["actions_norm"]
                target = model.policy.normalise_actions(b["actions"])
                valid = (~b["pad"]).unsqueeze(-1).float()
                total += float(((pred - target).abs() * valid).sum())
                count += float(valid.sum()) * cfg.joints
        model.train()
        return total / max(count, 1.0)

    # The initial weights too, so a run can be compared with where it began.
    save_run_checkpoint(run / "checkpoints" / "step-0.pt", model, opt, 0, tc, recipe, str(dataset_dir))
    history = []
    model.train()
    start = time.time()
    last_ck = None
    for step in range(1, recipe.steps + 1):
        rows = rng.choice(train_rows, size=recipe.batch, replace=len(train_rows) < recipe.batch)
        b = _batch_to_torch(ds.sample(rows), device)
        out_ = model(b["frame"], b["proprio"], b["actions"], b["pad"])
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
