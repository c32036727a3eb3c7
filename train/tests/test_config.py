"""--config: presets, JSON files, and the metadata strings the engine reads."""

from __future__ import annotations

import json

import pytest

from autograsp_train.config import EncoderConfig, ModelConfig, load_train_config
from autograsp_train.errors import UserError


def test_presets():
    tc = load_train_config("paper")
    assert (tc.model.d_model, tc.model.dt_rank, tc.model.l1, tc.model.l2) == (512, 32, 111, 131)
    assert tc.encoder == EncoderConfig(layers=4, heads=8)
    tiny = load_train_config("tiny")
    assert (tiny.model.l1, tiny.encoder.layers, tiny.encoder.heads) == (11, 1, 4)


def test_json_file_from_a_preset(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"preset": "paper", "model": {"d_model": 96, "image_height": 120, "image_width": 160},
                             "encoder": {"layers": 2}}))
    tc = load_train_config(str(f))
    assert (tc.model.d_model, tc.model.dt_rank, tc.model.feat_h, tc.model.feat_w) == (96, 6, 4, 5)
    assert (tc.encoder.layers, tc.encoder.heads) == (2, 4)  # d < 256: 4 heads


def test_full_json_file(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps(ModelConfig.tiny().to_dict()))
    assert load_train_config(str(f)).model == ModelConfig.tiny()


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"preset": "tiny", "model": {"bogus": 1}}, "unknown model key 'bogus'"),
        ({"preset": "tiny", "model": {"d_model": 10000}}, "d_model: expected at most 8192"),
        ({"preset": "tiny", "encoder": {"heads": 3}}, "heads dividing d_model = 32"),
        ({"preset": "big"}, "preset: expected 'tiny' or 'paper'"),
        ({"image_height": 64}, "model key image_width: missing"),
    ],
)
def test_bad_files_name_the_key(tmp_path, doc, message):
    f = tmp_path / "c.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(UserError) as e:
        load_train_config(str(f))
    assert message in str(e.value) and "c.json" in str(e.value)


def test_metadata_round_trip_and_format():
    meta = ModelConfig.paper().to_metadata()
    assert meta["format"] == "vtm-vae-decoder" and meta["version"] == "1"
    assert meta["layer_norm_eps"] == "1e-5" and meta["d_model"] == "512"
    assert ModelConfig.from_metadata("x", meta) == ModelConfig.paper()
    with pytest.raises(UserError, match="metadata key chunk: missing"):
        ModelConfig.from_metadata("x", {k: v for k, v in meta.items() if k != "chunk"})
