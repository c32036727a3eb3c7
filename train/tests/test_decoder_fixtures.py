"""The PyTorch decoder against the independent PyTorch fixtures
(shared/fixtures), at every stage MODEL.md names, as tests/cpu_fixtures.rs
checks the Rust executors."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from autograsp_train.checkpoint import expected_shapes, load_decoder, read_contract
from autograsp_train.config import ModelConfig
from autograsp_train.errors import UserError
from autograsp_train.model import VTMDecoder, central_aware_scan

STAGES = ("features", "tokens", "encoded", "action_tokens", "actions_norm", "actions")
LIMIT = 1e-4  # of max |expected|, the fixtures' stated agreement


def rel_err(got: torch.Tensor, expected: torch.Tensor) -> float:
    scale = expected.abs().max().item()
    worst = (got - expected).abs().max().item()
    return worst / scale if scale > 0 else worst


@pytest.mark.parametrize("name", ["tiny", "paper256"])
def test_every_stage_matches_fixture(fixtures, name):
    d = fixtures / name
    model = load_decoder(d / "checkpoint.safetensors")
    case = load_file(str(d / "case.safetensors"))
    with torch.no_grad():
        out = model(case["image"][None], case["proprio"][None], case["latent"][None], trace=True)
    for stage in STAGES:
        got, exp = out[stage][0], case[stage]
        assert tuple(got.shape) == tuple(exp.shape), f"{name}/{stage}: shape {tuple(got.shape)} != {tuple(exp.shape)}"
        err = rel_err(got, exp)
        print(f"pytorch {name}/{stage}: max error / max |expected| = {err:.3e} (limit {LIMIT:.0e})")
        assert err <= LIMIT, f"{name}/{stage}: {err:.3e} > {LIMIT}"


@pytest.mark.parametrize("name", ["tiny", "paper256"])
def test_scan_order_matches_fixture_metadata(fixtures, name):
    with safe_open(str(fixtures / name / "case.safetensors"), "pt") as f:
        order = json.loads(f.metadata()["scan_order"])
    cfg, _ = read_contract(fixtures / name / "checkpoint.safetensors")
    assert [tuple(rc) for rc in order] == central_aware_scan(cfg.feat_h, cfg.feat_w)


def test_scan_order_rings():
    # MODEL.md: 8x10 is rings of 32, 24, 16, 8 cells; one-row/one-column rings walked once.
    order = central_aware_scan(8, 10)
    assert len(order) == 80 and len(set(order)) == 80
    assert order[:11] == [(0, c) for c in range(10)] + [(1, 9)]
    assert order[32] == (1, 1)
    assert central_aware_scan(3, 1) == [(0, 0), (1, 0), (2, 0)]
    assert central_aware_scan(3, 3)[-1] == (1, 1)


@pytest.mark.parametrize("name", ["tiny", "paper256"])
def test_state_dict_is_the_contract(fixtures, name):
    """The module's state_dict keys and shapes are exactly the fixture
    checkpoint's (which carries num_batches_tracked, as PyTorch writes it)."""
    with safe_open(str(fixtures / name / "checkpoint.safetensors"), "pt") as f:
        cfg = ModelConfig.from_metadata(name, f.metadata())
        theirs = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    ours = {k: tuple(v.shape) for k, v in VTMDecoder(cfg).state_dict().items()}
    assert ours == theirs
    assert set(expected_shapes(cfg)) == {k for k in theirs if not k.endswith("num_batches_tracked")}


def test_presets_match_the_fixture_sizes(fixtures):
    cfg, _ = read_contract(fixtures / "tiny" / "checkpoint.safetensors")
    assert cfg == ModelConfig.tiny()
    cfg, _ = read_contract(fixtures / "paper256" / "checkpoint.safetensors")
    assert cfg == ModelConfig.paper(256)
    assert ModelConfig.paper().to_metadata()["layer_norm_eps"] == "1e-5"


def _rewrite(src, dst, edit):
    with safe_open(str(src), "pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    edit(meta, tensors)
    save_file(tensors, str(dst), metadata=meta)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m, t: t.pop("head_norm.weight"), "missing key head_norm.weight"),
        (lambda m, t: t.__setitem__("extra.weight", torch.zeros(1)), "unknown key extra.weight"),
        (lambda m, t: t.__setitem__("action_queries", torch.zeros(4, 32)), "key action_queries: expected shape [5, 32], found [4, 32]"),
        (lambda m, t: t["norm.action_std"].__setitem__(2, 0.0), "key norm.action_std: expected every std > 0"),
        (lambda m, t: t["pos_embed"].__setitem__((0, 0), float("nan")), "key pos_embed: contains a non-finite value"),
        (lambda m, t: m.__setitem__("format", "other"), "metadata key format: expected 'vtm-vae-decoder'"),
        (lambda m, t: m.__setitem__("d_model", "3x"), "metadata key d_model: expected a decimal integer"),
        (lambda m, t: t.__setitem__("norm.action_mean", t["norm.action_mean"].half()), "key norm.action_mean: expected dtype F32"),
    ],
)
def test_contract_violations_name_the_key(fixtures, tmp_path, edit, message):
    bad = tmp_path / "bad.safetensors"
    _rewrite(fixtures / "tiny" / "checkpoint.safetensors", bad, edit)
    with pytest.raises(UserError) as e:
        read_contract(bad)
    assert message in str(e.value)
    assert str(bad) in str(e.value)
