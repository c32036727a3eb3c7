"""A brief fit on the tiny config: the files a run leaves, the recipe, and
a loss that goes down."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import termios

import numpy as np
import torch

from autograsp_train.data import LeRobotDataset
from autograsp_train.model import VTMVAE, vae_loss
from autograsp_train.train import load_run_checkpoint
from conftest import FIT_STEPS, TINY


def _l1_at_zero_latent(ck_path, ds) -> float:
    """Masked L1 (normalised units) of the decoder at z = 0 over every row."""
    tc, ck = load_run_checkpoint(ck_path)
    model = VTMVAE(tc.model, tc.encoder)
    model.load_state_dict(ck["model"])
    model.eval()
    b = ds.sample(np.arange(len(ds)))
    with torch.no_grad():
        pred = model.policy(torch.from_numpy(b["frame"]), torch.from_numpy(b["proprio"]), torch.zeros(len(ds), TINY.latent_dim))
        out = {
            "pred": pred["actions_norm"],
            "target": model.policy.normalise_actions(torch.from_numpy(b["actions"])),
            "mu": torch.zeros(1, TINY.latent_dim),
            "logvar": torch.zeros(1, TINY.latent_dim),
        }
        _, l1, kl = vae_loss(out, torch.from_numpy(b["pad"]), 10.0)
    assert kl.item() == 0.0
    return l1.item()


def test_fit_leaves_checkpoints_and_a_loss_curve(tiny_run):
    names = sorted(p.name for p in (tiny_run / "checkpoints").iterdir())
    assert names == ["step-0.pt", "step-4.pt", f"step-{FIT_STEPS}.pt"]
    assert (tiny_run / "last.pt").read_bytes() == (tiny_run / "checkpoints" / f"step-{FIT_STEPS}.pt").read_bytes()
    with (tiny_run / "loss.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(1, FIT_STEPS + 1))
    assert all(float(r["loss"]) > 0 and float(r["kl"]) >= 0 for r in rows)
    # 1 of the 3 episodes is held out; validated every 4 steps.
    assert [bool(r["val_l1"]) for r in rows] == [(s % 4 == 0) for s in range(1, FIT_STEPS + 1)]
    cfg = json.loads((tiny_run / "config.json").read_text())
    assert cfg["model"]["d_model"] == TINY.d_model
    r = cfg["recipe"]
    assert (r["lr_backbone"], r["weight_decay"], r["kl_weight"], r["batch"]) == (1e-5, 1e-4, 10.0, 4)


def test_fit_lowers_the_loss(tiny_run, tiny_dataset):
    root, _ = tiny_dataset
    ds = LeRobotDataset(root, TINY)
    before = _l1_at_zero_latent(tiny_run / "checkpoints" / "step-0.pt", ds)
    after = _l1_at_zero_latent(tiny_run / "last.pt", ds)
    with (tiny_run / "loss.csv").open() as f:
        loss = [float(r["loss"]) for r in csv.DictReader(f)]
    print(f"L1 at z = 0 over the dataset: {before:.4f} before, {after:.4f} after {FIT_STEPS} steps; "
          f"training loss {loss[0]:.3f} -> {loss[-1]:.3f}")
    assert after < 0.9 * before
    assert np.mean(loss[-3:]) < np.mean(loss[:3])


def test_normalisation_statistics_come_from_the_dataset(tiny_run, tiny_dataset):
    root, eps = tiny_dataset
    _, ck = load_run_checkpoint(tiny_run / "last.pt")
    sd = ck["model"]
    action = np.concatenate([e["action"] for e in eps])
    state = np.concatenate([e["state"] for e in eps])
    np.testing.assert_allclose(sd["policy.norm.action_mean"].numpy(), action.mean(0), rtol=1e-5)
    np.testing.assert_allclose(sd["policy.norm.action_std"].numpy(), action.std(0), rtol=1e-4)
    np.testing.assert_allclose(sd["policy.norm.proprio_mean"].numpy(), state.mean(0), rtol=1e-4, atol=1e-4)


def test_progress_bar_on_a_terminal(tiny_dataset, tmp_path):
    """On a terminal, fit draws a tqdm bar; to a pipe it prints no bar."""
    root, _ = tiny_dataset
    args = [sys.executable, "-m", "autograsp_train", "fit", "--dataset", str(root), "--config", "tiny",
            "--threads", "1", "--out", str(tmp_path / "run"), "--steps", "2", "--batch", "2"]
    pid, fd = pty.fork()
    if pid == 0:  # the child: give its terminal a size (a new pty has 0 columns)
        fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        os.execv(sys.executable, args)
    out = b""
    while True:
        try:
            chunk = os.read(fd, 4096)
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    _, status = os.waitpid(pid, 0)
    text = out.decode(errors="replace")
    assert os.waitstatus_to_exitcode(status) == 0, text
    assert "2/2" in text and ("step/s" in text or "s/step" in text), text
    piped = subprocess.run(args[:-6] + ["--out", str(tmp_path / "run2"), "--steps", "2", "--batch", "2"],
                           capture_output=True, text=True)
    assert piped.returncode == 0, piped.stderr
    assert "2/2" not in piped.stderr and "fit: 2 steps" in piped.stderr


def test_fit_on_two_datasets_with_a_frozen_backbone(tiny_dataset, tmp_path):
    """`--dataset` twice trains on both as one; `--freeze-backbone` keeps
    the backbone's weights where they started (only its BatchNorm
    statistics move, to the frames') while the rest trains."""
    from conftest import run_train

    root, _ = tiny_dataset
    run = tmp_path / "run"
    run_train(
        "fit", "--dataset", str(root), "--dataset", str(root), "--config", "tiny", "--out", str(run),
        "--steps", "4", "--batch", "4", "--seed", "1", "--lr", "1e-3", "--threads", "1",
        "--freeze-backbone", "--anchor-stride", "2", "--save-every", "4",
    )
    _, first = load_run_checkpoint(run / "checkpoints" / "step-0.pt")
    _, last = load_run_checkpoint(run / "last.pt")
    a, b = first["model"], last["model"]
    assert torch.equal(a["policy.backbone.conv1.weight"], b["policy.backbone.conv1.weight"])
    assert torch.equal(a["policy.backbone.layer4.1.bn2.weight"], b["policy.backbone.layer4.1.bn2.weight"])
    # Fitted BatchNorm statistics (they start at mean 0, var 1).
    assert not torch.allclose(b["policy.backbone.bn1.running_mean"], torch.zeros(64))
    assert not torch.equal(a["policy.action_head.weight"], b["policy.action_head.weight"])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["recipe"]["freeze_backbone"] is True
    assert cfg["dataset"] == f"{root},{root}"


def test_fit_with_the_backbone_frozen_up_to_layer3_trains_layer4_only(tiny_dataset, tmp_path):
    """`--freeze-backbone-until layer3` keeps the stem and layers 1-3 where
    they started (BatchNorm statistics fitted) and trains layer4 on their
    cached output, at --lr-backbone."""
    from conftest import run_train

    root, _ = tiny_dataset
    run = tmp_path / "run"
    run_train(
        "fit", "--dataset", str(root), "--config", "tiny", "--out", str(run),
        "--steps", "3", "--batch", "4", "--seed", "1", "--lr", "1e-3", "--lr-backbone", "1e-3",
        "--threads", "1", "--freeze-backbone-until", "layer3", "--save-every", "3",
    )
    _, first = load_run_checkpoint(run / "checkpoints" / "step-0.pt")
    _, last = load_run_checkpoint(run / "last.pt")
    a, b = first["model"], last["model"]
    for key in ("conv1.weight", "layer1.0.conv1.weight", "layer3.1.conv2.weight", "layer3.1.bn2.weight",
                "layer3.1.bn2.running_var"):
        assert torch.equal(a[f"policy.backbone.{key}"], b[f"policy.backbone.{key}"]), key
    assert not torch.allclose(b["policy.backbone.layer3.1.bn2.running_mean"], torch.zeros(256))
    for key in ("layer4.0.conv1.weight", "layer4.1.conv2.weight", "layer4.1.bn2.weight"):
        assert not torch.equal(a[f"policy.backbone.{key}"], b[f"policy.backbone.{key}"]), key
    assert not torch.equal(a["policy.action_head.weight"], b["policy.action_head.weight"])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["recipe"]["freeze_until"] == "layer3"


def test_fit_refuses_both_freeze_options(tiny_dataset, tmp_path):
    from conftest import run_train

    root, _ = tiny_dataset
    r = run_train(
        "fit", "--dataset", str(root), "--config", "tiny", "--out", str(tmp_path / "run"), "--steps", "1",
        "--freeze-backbone", "--freeze-backbone-until", "layer2", check=False,
    )
    assert r.returncode != 0
    assert "give one of them" in r.stderr and "Traceback" not in r.stderr
