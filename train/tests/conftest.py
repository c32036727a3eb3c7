"""Shared test setup: where the fixtures and the `autograsp` binary are,
and a small LeRobot dataset plus one brief fit shared by the tests."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parents[1]
sys.path.insert(0, str(TESTS))

from lerobot_writer import synthetic_episodes, write_dataset  # noqa: E402

from autograsp_train import cli  # noqa: E402
from autograsp_train.config import ModelConfig  # noqa: E402

# The CI machine has 2 cores shared with whatever else runs; one torch
# thread per process is faster there than two contending ones.
torch.set_num_threads(1)


def fixtures_dir() -> Path:
    env = os.environ.get("AUTOGRASP_FIXTURES")
    return Path(env) if env else REPO.parent / "shared" / "fixtures"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    d = fixtures_dir()
    assert (d / "tiny" / "checkpoint.safetensors").is_file(), f"fixtures not found in {d} (set AUTOGRASP_FIXTURES)"
    return d


@pytest.fixture(scope="session")
def autograsp_bin() -> Path:
    """$AUTOGRASP_BIN, else target/debug/autograsp, built with cargo when absent."""
    env = os.environ.get("AUTOGRASP_BIN")
    if env:
        path = Path(env)
        assert path.is_file(), f"AUTOGRASP_BIN={env}: no such file"
        return path
    path = REPO / "target" / "debug" / "autograsp"
    if not path.is_file():
        cargo = shutil.which("cargo")
        assert cargo, f"{path} is missing and cargo is not on PATH to build it (set AUTOGRASP_BIN)"
        subprocess.run([cargo, "build", "--bin", "autograsp"], cwd=REPO, check=True)
    assert path.is_file(), f"{path} missing after cargo build"
    return path


def run_train(*args: str, check: bool = True, timeout: float = 600, subprocess_: bool = False) -> subprocess.CompletedProcess:
    """`autograsp_train ARGS`: in this process through `cli.main` (what
    `python -m autograsp_train` calls; importing torch once keeps the suite
    fast on 2 cores), or with `subprocess_` as a separate
    `python -m autograsp_train`, exactly as a user runs it."""
    if subprocess_:
        proc = subprocess.run(
            [sys.executable, "-m", "autograsp_train", *args], capture_output=True, text=True, timeout=timeout
        )
    else:
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = cli.main(list(args))
            except SystemExit as e:  # argparse's usage errors
                code = e.code if isinstance(e.code, int) else 2
        proc = subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())
    if check and proc.returncode != 0:
        raise AssertionError(f"autograsp_train {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


TINY = ModelConfig.tiny()
FIT_STEPS = 8


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> tuple[Path, list[dict]]:
    """Three 14-frame episodes at the tiny model's 64x80, H.264."""
    eps = synthetic_episodes(3, 14, TINY.image_height, TINY.image_width, seed=7)
    root = write_dataset(tmp_path_factory.mktemp("dataset") / "ds", eps, codec="libx264")
    return root, eps


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset, tmp_path_factory) -> Path:
    """One brief fit on the tiny config (shared by the fit and round-trip
    tests). lr 1e-3 instead of the recipe's 1e-4, so that 8 steps move the
    weights far enough for the loss test to see; the backbone's 1e-5 and the
    rest of the recipe are the defaults."""
    root, _ = tiny_dataset
    run = tmp_path_factory.mktemp("run") / "run"
    run_train(
        "fit", "--dataset", str(root), "--config", "tiny", "--out", str(run),
        "--steps", str(FIT_STEPS), "--batch", "4", "--seed", "3", "--lr", "1e-3",
        "--eval-every", "4", "--save-every", "4", "--threads", "1",
        subprocess_=True,
    )
    return run
