"""The checkpoint contract (MODEL.md, "Checkpoint file") on the PyTorch side:
write the decoder as safetensors with its metadata, read any valid contract
file back into a `VTMDecoder`, and convert a plain state_dict.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .config import INT_KEYS, ModelConfig
from .errors import UserError
from .model import VTMDecoder

NORM_KEYS = ("norm.proprio_mean", "norm.proprio_std", "norm.action_mean", "norm.action_std")
ALLOWED_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def is_batch_count(key: str) -> bool:
    return key.endswith("num_batches_tracked")


def expected_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Every contract key and its shape (from the PyTorch module itself)."""
    with torch.device("meta"):
        model = VTMDecoder(cfg)
    return {k: tuple(v.shape) for k, v in model.state_dict().items() if not is_batch_count(k)}


def check_tensors(origin: str, cfg: ModelConfig, tensors: dict[str, torch.Tensor]) -> None:
    """The contract's load rules: no missing or unknown key, shapes as the
    metadata says, F32/F16/BF16 only (norm.* F32 where `strict_norm_dtype`),
    finite values, positive std. `*num_batches_tracked` is accepted at an
    existing BatchNorm prefix only."""
    shapes = expected_shapes(cfg)
    bn_prefixes = {k[: -len("running_mean")] for k in shapes if k.endswith("running_mean")}
    for key, t in tensors.items():
        if is_batch_count(key):
            prefix = key[: -len("num_batches_tracked")]
            if prefix not in bn_prefixes or t.dim() != 0 or t.dtype.is_floating_point:
                raise UserError(f"{origin}: key {key}: expected an integer scalar at a BatchNorm prefix")
            continue
        if key not in shapes:
            raise UserError(f"{origin}: unknown key {key} (not in the checkpoint contract)")
        if tuple(t.shape) != shapes[key]:
            raise UserError(f"{origin}: key {key}: expected shape {list(shapes[key])}, found {list(t.shape)}")
        if t.dtype not in ALLOWED_DTYPES:
            raise UserError(f"{origin}: key {key}: expected dtype F32, F16 or BF16, found {t.dtype}")
        if not torch.isfinite(t.float()).all():
            raise UserError(f"{origin}: key {key}: contains a non-finite value")
    for key in shapes:
        if key not in tensors:
            raise UserError(f"{origin}: missing key {key} (shape {list(shapes[key])})")
    for key in ("norm.proprio_std", "norm.action_std"):
        t = tensors[key].float()
        if (t <= 0).any():
            i = int(torch.nonzero(t <= 0)[0])
            raise UserError(f"{origin}: key {key}: expected every std > 0, found {float(t[i])} at index {i}")


def read_contract(path: str | Path) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """Read and validate a contract safetensors file."""
    path = Path(path)
    origin = str(path)
    if not path.is_file():
        raise UserError(f"{origin}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
            cfg = ModelConfig.from_metadata(origin, meta)
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except SafetensorError as e:
        raise UserError(f"{origin}: not a valid safetensors file ({e})") from None
    except (OSError, ValueError) as e:
        raise UserError(f"{origin}: cannot read as safetensors ({e})") from None
    for key in NORM_KEYS:
        if key in tensors and tensors[key].dtype != torch.float32:
            raise UserError(f"{origin}: key {key}: expected dtype F32 (norm.* are always F32), found {tensors[key].dtype}")
    check_tensors(origin, cfg, tensors)
    return cfg, tensors


def decoder_from_tensors(cfg: ModelConfig, tensors: dict[str, torch.Tensor]) -> VTMDecoder:
    """A float32 `VTMDecoder` in eval mode holding `tensors` (F16/BF16 widened)."""
    model = VTMDecoder(cfg)
    sd = {k: v.float() for k, v in tensors.items() if not is_batch_count(k)}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not is_batch_count(k)]
    assert not missing and not unexpected, (missing, unexpected)  # check_tensors ran first
    return model.eval()


def load_decoder(path: str | Path) -> VTMDecoder:
    cfg, tensors = read_contract(path)
    return decoder_from_tensors(cfg, tensors)


def write_contract(decoder_state: dict[str, torch.Tensor], cfg: ModelConfig, out: str | Path, dtype: str = "f32") -> None:
    """Write the decoder's tensors (no `num_batches_tracked`) in the
    contract: `dtype` f32 or f16 for every tensor except norm.* (F32)."""
    target = {"f32": torch.float32, "f16": torch.float16}.get(dtype)
    if target is None:
        raise UserError(f"--dtype: expected f32 or f16, found {dtype!r}")
    tensors = {}
    for k, v in decoder_state.items():
        if is_batch_count(k):
            continue
        v = v.detach().to("cpu")
        v = v.float() if k in NORM_KEYS else v.to(target)
        tensors[k] = v.contiguous()
    check_tensors(str(out), cfg, tensors)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    save_file(tensors, str(tmp), metadata=cfg.to_metadata())
    tmp.replace(out)


def infer_config_from_state_dict(
    origin: str, sd: dict[str, torch.Tensor], image_hw: tuple[int, int], eps: tuple[float, float] = (1e-5, 1e-5)
) -> ModelConfig:
    """The sizes a plain decoder state_dict implies, given the frame size
    (which the tensors cannot tell apart from the history length)."""

    def shape(key: str) -> tuple[int, ...]:
        if key not in sd:
            raise UserError(f"{origin}: missing key {key} (not a VTM-VAE decoder state_dict)")
        return tuple(sd[key].shape)

    l1, d = shape("pos_embed")
    k = shape("action_queries")[0]
    z = shape("latent_proj.weight")[1]
    p_width = shape("proprio_proj.weight")[1]
    joints = shape("action_head.weight")[0]
    d_inner, n = shape("encoder.0.mixer.A_log") if "encoder.0.mixer.A_log" in sd else shape("decoder.0.mixer.A_log")
    d_conv = shape(("encoder" if "encoder.0.mixer.A_log" in sd else "decoder") + ".0.mixer.conv1d.weight")[2]
    dt_rank = shape(("encoder" if "encoder.0.mixer.A_log" in sd else "decoder") + ".0.mixer.dt_proj.weight")[1]
    n1 = len({m.group(1) for key in sd if (m := re.match(r"encoder\.(\d+)\.", key))})
    n2 = len({m.group(1) for key in sd if (m := re.match(r"decoder\.(\d+)\.", key))})
    h, w = image_hw
    grid = math.ceil(h / 32) * math.ceil(w / 32)
    history = l1 - 1 - grid
    if history < 1:
        raise UserError(
            f"{origin}: pos_embed has {l1} tokens, too few for a {h}x{w} frame ({grid} image tokens + latent + history)"
        )
    if d_inner % d != 0:
        raise UserError(f"{origin}: A_log rows {d_inner} are not a multiple of d_model {d}")
    cfg = ModelConfig(
        image_height=h,
        image_width=w,
        d_model=d,
        d_state=n,
        d_conv=d_conv,
        expand=d_inner // d,
        dt_rank=dt_rank,
        n_encoder_layers=n1,
        n_decoder_layers=n2,
        history=history,
        chunk=k,
        latent_dim=z,
        joints=joints,
        forces=p_width - joints,
        layer_norm_eps=eps[0],
        batch_norm_eps=eps[1],
    )
    return cfg.validate(origin)


__all__ = [
    "INT_KEYS",
    "check_tensors",
    "decoder_from_tensors",
    "expected_shapes",
    "infer_config_from_state_dict",
    "load_decoder",
    "read_contract",
    "write_contract",
]
