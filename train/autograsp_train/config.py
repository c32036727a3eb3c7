"""Model sizes: the checkpoint contract's metadata keys (MODEL.md, "Sizes").

`ModelConfig` mirrors the Rust `ModelConfig` (loaders/src/config.rs): the
same keys, the same `tiny` and `paper` presets and the same metadata
strings, so a checkpoint written here loads there and the other way round.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from .errors import UserError

FORMAT = "vtm-vae-decoder"
VERSION = "1"

INT_KEYS = (
    "image_height",
    "image_width",
    "d_model",
    "d_state",
    "d_conv",
    "expand",
    "dt_rank",
    "n_encoder_layers",
    "n_decoder_layers",
    "history",
    "chunk",
    "latent_dim",
    "joints",
    "forces",
)
FLOAT_KEYS = ("layer_norm_eps", "batch_norm_eps")

# The Rust loader's bounds (loaders/src/config.rs), checked here too so a
# config this package accepts is one the engine loads.
LIMITS = {
    "image_height": 4096,
    "image_width": 4096,
    "d_model": 8192,
    "d_state": 256,
    "d_conv": 64,
    "expand": 16,
    "n_encoder_layers": 64,
    "n_decoder_layers": 64,
    "history": 4096,
    "chunk": 4096,
    "latent_dim": 4096,
    "joints": 64,
    "forces": 256,
}


@dataclass(frozen=True)
class ModelConfig:
    image_height: int
    image_width: int
    d_model: int
    d_state: int
    d_conv: int
    expand: int
    dt_rank: int
    n_encoder_layers: int
    n_decoder_layers: int
    history: int
    chunk: int
    latent_dim: int
    joints: int
    forces: int
    layer_norm_eps: float = 1e-5
    batch_norm_eps: float = 1e-5

    # ---- presets -------------------------------------------------------
    @staticmethod
    def paper(d_model: int = 512) -> "ModelConfig":
        return ModelConfig(
            image_height=240,
            image_width=320,
            d_model=d_model,
            d_state=16,
            d_conv=4,
            expand=2,
            dt_rank=math.ceil(d_model / 16),
            n_encoder_layers=4,
            n_decoder_layers=6,
            history=30,
            chunk=20,
            latent_dim=32,
            joints=6,
            forces=30,
        )

    @staticmethod
    def tiny() -> "ModelConfig":
        return ModelConfig(
            image_height=64,
            image_width=80,
            d_model=32,
            d_state=8,
            d_conv=4,
            expand=2,
            dt_rank=2,
            n_encoder_layers=2,
            n_decoder_layers=2,
            history=4,
            chunk=5,
            latent_dim=8,
            joints=6,
            forces=30,
        )

    # ---- derived sizes -------------------------------------------------
    @property
    def feat_h(self) -> int:
        return -(-self.image_height // 32)

    @property
    def feat_w(self) -> int:
        return -(-self.image_width // 32)

    @property
    def l1(self) -> int:
        return 1 + self.history + self.feat_h * self.feat_w

    @property
    def l2(self) -> int:
        return self.l1 + self.chunk

    @property
    def d_inner(self) -> int:
        return self.expand * self.d_model

    @property
    def proprio_width(self) -> int:
        return self.joints + self.forces

    # ---- validation and (de)serialisation ------------------------------
    def validate(self, origin: str) -> "ModelConfig":
        for key in INT_KEYS:
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise UserError(f"{origin}: key {key}: expected an integer >= 1, found {v!r}")
            limit = LIMITS.get(key)
            if limit is not None and v > limit:
                raise UserError(f"{origin}: key {key}: expected at most {limit}, found {v}")
        if self.dt_rank > self.d_model:
            raise UserError(
                f"{origin}: key dt_rank: expected at most d_model = {self.d_model}, found {self.dt_rank}"
            )
        for key in FLOAT_KEYS:
            v = getattr(self, key)
            if not (isinstance(v, float) and math.isfinite(v) and v > 0):
                raise UserError(f"{origin}: key {key}: expected a positive finite number, found {v!r}")
        return self

    def to_metadata(self) -> dict[str, str]:
        meta = {k: str(getattr(self, k)) for k in INT_KEYS}
        meta["format"] = FORMAT
        meta["version"] = VERSION
        for k in FLOAT_KEYS:
            meta[k] = _format_eps(getattr(self, k))
        return meta

    @staticmethod
    def from_metadata(origin: str, meta: dict[str, str] | None) -> "ModelConfig":
        if meta is None:
            raise UserError(f"{origin}: no __metadata__: expected format = {FORMAT!r} and the model sizes")
        fmt = meta.get("format")
        if fmt != FORMAT:
            raise UserError(f"{origin}: metadata key format: expected {FORMAT!r}, found {fmt!r}")
        ver = meta.get("version")
        if ver != VERSION:
            raise UserError(f"{origin}: metadata key version: expected {VERSION!r}, found {ver!r}")
        values: dict[str, object] = {}
        for key in INT_KEYS:
            raw = meta.get(key)
            if raw is None:
                raise UserError(f"{origin}: metadata key {key}: missing (expected a decimal integer)")
            if not raw.isdigit():
                raise UserError(f"{origin}: metadata key {key}: expected a decimal integer, found {raw!r}")
            values[key] = int(raw)
        for key in FLOAT_KEYS:
            raw = meta.get(key)
            if raw is None:
                raise UserError(f"{origin}: metadata key {key}: missing (expected a number such as 1e-5)")
            try:
                values[key] = float(raw)
            except ValueError:
                raise UserError(f"{origin}: metadata key {key}: expected a number, found {raw!r}") from None
        return ModelConfig(**values).validate(origin)  # type: ignore[arg-type]

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(origin: str, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(ModelConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"{origin}: unknown model key {unknown[0]!r} (expected one of {sorted(known)})")
        missing = [k for k in INT_KEYS if k not in d]
        if missing:
            raise UserError(f"{origin}: model key {missing[0]}: missing")
        vals = dict(d)
        for k in FLOAT_KEYS:
            if k in vals:
                if isinstance(vals[k], bool) or not isinstance(vals[k], (int, float)):
                    raise UserError(f"{origin}: model key {k}: expected a number, found {vals[k]!r}")
                vals[k] = float(vals[k])
        return ModelConfig(**vals).validate(origin)


def _format_eps(v: float) -> str:
    # Rust's `{:e}` formatting: "1e-5", "2.5e-6".
    mant, exp = f"{v:e}".split("e")
    mant = mant.rstrip("0").rstrip(".")
    return f"{mant}e{int(exp)}"


@dataclass(frozen=True)
class EncoderConfig:
    """The VAE's latent encoder (training only; never exported).

    A transformer over `[CLS] ++ [proprio_t] ++ [a_t .. a_{t+k-1}]`, ACT's
    CVAE encoder: width `d_model`, `layers` blocks of `heads` heads.
    """

    layers: int = 4
    heads: int = 8
    ff_mult: int = 4
    dropout: float = 0.1

    @staticmethod
    def for_model(cfg: ModelConfig) -> "EncoderConfig":
        if cfg.d_model >= 256:
            return EncoderConfig(layers=4, heads=8)
        heads = 4 if cfg.d_model % 4 == 0 else 1
        return EncoderConfig(layers=1, heads=heads)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig
    encoder: EncoderConfig


def load_train_config(spec: str) -> TrainConfig:
    """`tiny`, `paper`, or a JSON file `{"model": {...}, "encoder": {...}}`
    (or the model keys at the top level); a `"preset"` key starts from a
    preset and the other keys override it."""
    if spec == "tiny":
        m = ModelConfig.tiny()
        return TrainConfig(m, EncoderConfig.for_model(m))
    if spec == "paper":
        m = ModelConfig.paper()
        return TrainConfig(m, EncoderConfig.for_model(m))
    path = Path(spec)
    if not path.is_file():
        raise UserError(f"--config {spec}: expected tiny, paper or a JSON file, and no such file exists")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a JSON config ({e})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object, found {type(doc).__name__}")
    model_doc = doc.get("model", {k: v for k, v in doc.items() if k not in ("encoder", "preset")})
    if not isinstance(model_doc, dict):
        raise UserError(f"{path}: key model: expected an object")
    preset = doc.get("preset")
    if preset is not None:
        if preset not in ("tiny", "paper"):
            raise UserError(f"{path}: key preset: expected 'tiny' or 'paper', found {preset!r}")
        base = (ModelConfig.tiny() if preset == "tiny" else ModelConfig.paper()).to_dict()
        if "d_model" in model_doc and "dt_rank" not in model_doc:
            base["dt_rank"] = math.ceil(model_doc["d_model"] / 16) if isinstance(model_doc["d_model"], int) else None
        base.update(model_doc)
        model_doc = base
    m = ModelConfig.from_dict(str(path), model_doc)
    enc_doc = doc.get("encoder", {})
    if not isinstance(enc_doc, dict):
        raise UserError(f"{path}: key encoder: expected an object")
    base_enc = EncoderConfig.for_model(m).to_dict()
    unknown = sorted(set(enc_doc) - set(base_enc))
    if unknown:
        raise UserError(f"{path}: unknown encoder key {unknown[0]!r} (expected one of {sorted(base_enc)})")
    base_enc.update(enc_doc)
    enc = EncoderConfig(**base_enc)
    if enc.layers < 1 or enc.heads < 1 or m.d_model % enc.heads != 0:
        raise UserError(
            f"{path}: encoder: expected layers >= 1 and heads dividing d_model = {m.d_model}, "
            f"found layers = {enc.layers}, heads = {enc.heads}"
        )
    return TrainConfig(m, enc)
