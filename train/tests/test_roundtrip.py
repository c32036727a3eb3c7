"""Export, then `autograsp infer` agrees with `autograsp_train predict` on
the same inputs, for random and for briefly trained weights, on the CPU
executor and on the GPU executor (lavapipe in CI)."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from autograsp_train.checkpoint import load_decoder, read_contract
from autograsp_train.errors import UserError
from conftest import TINY, run_train

LIMIT = 1e-4  # max |infer - predict| / max |predict|


def write_inputs(d, cfg, seed: int, latent: bool = True):
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0 : cfg.image_height, 0 : cfg.image_width]
    img = np.stack([(xx * 3 + yy) % 256, (yy * 5) % 256, rng.integers(0, 256, xx.shape)], axis=-1).astype(np.uint8)
    Image.fromarray(img).save(d / "frame.png")
    h = np.concatenate(
        [rng.uniform(0, 90, (cfg.history, cfg.joints)), rng.uniform(0, 400, (cfg.history, cfg.forces))], axis=1
    )
    (d / "proprio.csv").write_text("# joints (deg), forces\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in h) + "\n")
    args = ["--image", str(d / "frame.png"), "--proprio", str(d / "proprio.csv")]
    if latent:
        z = rng.standard_normal(cfg.latent_dim)
        (d / "latent.csv").write_text(",".join(repr(float(v)) for v in z) + "\n")
        args += ["--latent", str(d / "latent.csv")]
    return args


def infer(bin_path, ckpt, inputs, device: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.setdefault("WGPU_BACKEND", "vulkan")
    return subprocess.run(
        [str(bin_path), "infer", "--checkpoint", str(ckpt), *inputs, "--device", device, "--json"],
        capture_output=True, text=True, env=env, timeout=600,
    )


def predict(ckpt, inputs) -> dict:
    return json.loads(run_train("predict", str(ckpt), *inputs, "--json", "--threads", "1").stdout)


def compare(label, bin_path, ckpt, inputs, device: str):
    ours = predict(ckpt, inputs)
    cfg, _ = read_contract(ckpt)
    p = np.array(ours["actions"])
    assert p.shape == (cfg.chunk, cfg.joints)
    assert set(ours) == {"actions", "device", "elapsed_ms"}
    proc = infer(bin_path, ckpt, inputs, device)
    if proc.returncode != 0 and device == "gpu" and not os.environ.get("AUTOGRASP_REQUIRE_GPU"):
        msg = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
        pytest.skip(f"{label} on gpu: no usable adapter ({msg}); AUTOGRASP_REQUIRE_GPU=1 makes this a failure")
    assert proc.returncode == 0, f"autograsp infer --device {device}: {proc.stderr}"
    theirs = json.loads(proc.stdout)
    assert set(theirs) == {"actions", "device", "elapsed_ms"}
    r = np.array(theirs["actions"])
    assert r.shape == p.shape
    worst = np.abs(r - p).max()
    rel = worst / np.abs(p).max()
    print(f"{label} [{theirs['device']}]: max |infer - predict| = {worst:.3e} deg, / max |predict| = {rel:.3e} (limit {LIMIT:.0e})")
    assert rel <= LIMIT, f"{label} on {device}: {rel:.3e} > {LIMIT}"


DEVICES = pytest.mark.parametrize("device", ["cpu", "gpu"])


@DEVICES
@pytest.mark.parametrize("dtype", ["f32", "f16"])
def test_random_tiny_from_autograsp_init(autograsp_bin, tmp_path, dtype, device):
    ckpt = tmp_path / f"tiny-{dtype}.safetensors"
    subprocess.run([str(autograsp_bin), "init", "--config", "tiny", "--seed", "11", "--dtype", dtype, "--out", str(ckpt)],
                   check=True, capture_output=True)
    compare(f"random tiny {dtype}", autograsp_bin, ckpt, write_inputs(tmp_path / "in", TINY, seed=1), device)


@DEVICES
def test_random_paper_shape_from_autograsp_init(autograsp_bin, tmp_path, device):
    """The paper's shape (240x320, p = 30, k = 20, 4 + 6 blocks) at d = 64."""
    ckpt = tmp_path / "paper64.safetensors"
    subprocess.run([str(autograsp_bin), "init", "--config", "paper", "--d-model", "64", "--seed", "5", "--out", str(ckpt)],
                   check=True, capture_output=True)
    cfg, _ = read_contract(ckpt)
    assert (cfg.image_height, cfg.history, cfg.chunk, cfg.n_decoder_layers) == (240, 30, 20, 6)
    compare("random paper d=64", autograsp_bin, ckpt, write_inputs(tmp_path / "in", cfg, seed=2), device)


def test_fixture_checkpoint_predicts_the_fixture(fixtures, tmp_path):
    """predict on the tiny fixture's frame.png and proprio gives its actions."""
    case = load_file(str(fixtures / "tiny" / "case.safetensors"))
    (tmp_path / "h.csv").write_text("\n".join(",".join(repr(float(v)) for v in r) for r in case["proprio"].tolist()))
    out = predict(fixtures / "tiny" / "checkpoint.safetensors",
                  ["--image", str(fixtures / "tiny" / "frame.png"), "--proprio", str(tmp_path / "h.csv")])
    got = torch.tensor(out["actions"])
    rel = ((got - case["actions"]).abs().max() / case["actions"].abs().max()).item()
    print(f"predict tiny fixture: {rel:.3e} of max |expected|")
    assert rel <= LIMIT


@DEVICES
@pytest.mark.parametrize("dtype", ["f32", "f16"])
def test_trained_tiny_exported(autograsp_bin, tiny_run, tmp_path, dtype, device):
    out = tmp_path / f"policy-{dtype}.safetensors"
    run_train("export", str(tiny_run / "last.pt"), "--out", str(out), "--dtype", dtype)
    cfg, tensors = read_contract(out)
    assert cfg == TINY
    assert not any(k.endswith("num_batches_tracked") or k.startswith("latent_encoder") for k in tensors)
    want = torch.float16 if dtype == "f16" else torch.float32
    assert tensors["pos_embed"].dtype == want and tensors["norm.action_std"].dtype == torch.float32
    # The engine validates it too.
    subprocess.run([str(autograsp_bin), "inspect", str(out)], check=True, capture_output=True)
    # Without --latent (z = 0), and with a sampled z.
    compare(f"trained tiny {dtype} z=0", autograsp_bin, out, write_inputs(tmp_path / "in0", TINY, seed=4, latent=False), device)
    compare(f"trained tiny {dtype}", autograsp_bin, out, write_inputs(tmp_path / "in", TINY, seed=3), device)


def test_plain_state_dict_converts(fixtures, tiny_dataset, tmp_path):
    """A plain state_dict of the decoder module (an existing model) exports to
    the same tensors; with --image-size the sizes are inferred from shapes."""
    src = fixtures / "tiny" / "checkpoint.safetensors"
    model = load_decoder(src)
    sd_path = tmp_path / "decoder_state.pt"
    torch.save(model.state_dict(), sd_path)
    for extra in (["--config", "tiny"], ["--image-size", "64x80"]):
        out = tmp_path / f"converted{len(extra[1])}.safetensors"
        run_train("export", str(sd_path), "--out", str(out), *extra)
        _, a = read_contract(out)
        _, b = read_contract(src)
        for k, v in a.items():
            assert torch.equal(v, b[k].float()), k
    # Without the norm.* statistics, --norm-from takes them from a dataset.
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("norm.")}
    torch.save(sd, sd_path)
    proc = run_train("export", str(sd_path), "--out", str(tmp_path / "x.safetensors"), "--config", "tiny", check=False)
    assert proc.returncode == 2 and "missing key norm." in proc.stderr and "Traceback" not in proc.stderr
    root, eps = tiny_dataset
    out = tmp_path / "with-norm.safetensors"
    run_train("export", str(sd_path), "--out", str(out), "--config", "tiny", "--norm-from", str(root))
    _, t = read_contract(out)
    action = np.concatenate([e["action"] for e in eps])
    np.testing.assert_allclose(t["norm.action_mean"].numpy(), action.mean(0), rtol=1e-5)


def test_export_refuses_a_state_dict_of_the_wrong_size(fixtures, tmp_path):
    model = load_decoder(fixtures / "tiny" / "checkpoint.safetensors")
    sd_path = tmp_path / "decoder_state.pt"
    torch.save(model.state_dict(), sd_path)
    proc = run_train("export", str(sd_path), "--out", str(tmp_path / "x.safetensors"), "--config", "paper", check=False)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "expected shape" in proc.stderr, proc.stderr
    with pytest.raises(UserError):
        read_contract(tmp_path / "x.safetensors")


def test_bf16_checkpoint(autograsp_bin, fixtures, tmp_path):
    """The contract allows BF16 (and mixed) weights: predict widens them as the engine does."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    src = fixtures / "tiny" / "checkpoint.safetensors"
    with safe_open(str(src), "pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    mixed = {
        k: (v.to(torch.bfloat16) if v.is_floating_point() and not k.startswith("norm.") and i % 2 == 0 else v)
        for i, (k, v) in enumerate(sorted(tensors.items()))
    }
    out = tmp_path / "bf16.safetensors"
    save_file(mixed, str(out), metadata=meta)
    _, back = read_contract(out)
    assert any(v.dtype == torch.bfloat16 for v in back.values())
    compare("fixture tiny, mixed BF16/F16/F32", autograsp_bin, out, write_inputs(tmp_path / "in", TINY, seed=12), "cpu")
