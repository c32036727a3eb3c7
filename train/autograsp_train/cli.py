"""`python -m autograsp_train {fit,export,predict}`.

Every error from bad input is one line on stderr and exit code 2; a bug
prints its traceback and exits 70 (as the `autograsp` binary does).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
import traceback
from pathlib import Path

from .errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        sys.stderr.write(f"error: {self.prog}: {message} (see --help)\n")
        sys.exit(2)


def _positive_int(name: str):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a positive integer, found {s!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name}: expected a positive integer, found {s!r}")
        return v

    return parse


def _nonneg_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, found {s!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, found {s!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="autograsp_train", description="Train, export and run the VTM-VAE policy for autograsp.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    f = sub.add_parser("fit", help="train on a LeRobot v3.0 dataset (ACT recipe)")
    f.add_argument("--dataset", required=True, action="append", metavar="DIR",
                   help="a LeRobot v3.0 dataset (e.g. from `autograsp collect`); repeat it to train on several as one")
    f.add_argument("--config", required=True, metavar="tiny|paper|FILE", help="model sizes: a preset or a JSON file")
    f.add_argument("--out", required=True, metavar="RUN", help="run directory (checkpoints, loss.csv, last.pt)")
    f.add_argument("--steps", type=_positive_int("--steps"), default=2000)
    f.add_argument("--batch", type=_positive_int("--batch"), default=8)
    f.add_argument("--seed", type=_nonneg_int, default=0)
    f.add_argument("--lr", type=float, default=1e-4, help="learning rate outside the backbone (1e-4)")
    f.add_argument("--lr-backbone", type=float, default=1e-5, help="learning rate of backbone.* (1e-5)")
    f.add_argument("--weight-decay", type=float, default=1e-4)
    f.add_argument("--kl-weight", type=float, default=10.0)
    f.add_argument("--val-fraction", type=float, default=0.2, help="episodes held out for validation (0.2)")
    f.add_argument("--eval-every", type=_positive_int("--eval-every"), default=100)
    f.add_argument("--save-every", type=_positive_int("--save-every"), default=1000)
    f.add_argument("--threads", type=_nonneg_int, default=0, help="torch CPU threads (0: torch's default)")
    f.add_argument("--freeze-backbone", action="store_true",
                   help="keep the backbone at its initial weights (BatchNorm statistics fitted to the frames) "
                        "and train the rest on its cached output: one backbone pass per frame in all")
    f.add_argument("--freeze-backbone-until", metavar="PART", default="",
                   choices=["stem", "layer1", "layer2", "layer3", "layer4"],
                   help="freeze the backbone up to and including PART (stem, layer1 .. layer4; layer4 is "
                        "--freeze-backbone): BatchNorm statistics fitted to the frames, PART's output cached, "
                        "and the later layers trained on it at --lr-backbone")
    f.add_argument("--anchor-stride", type=_positive_int("--anchor-stride"), default=1,
                   help="train on every n-th frame of each episode (histories and chunks still use every frame)")
    f.add_argument("--device", choices=["cpu", "cuda", "auto"], default="cpu",
                   help="where to train (auto: cuda when torch sees one); cuda is untested here")

    e = sub.add_parser("export", help="write the decoder as a checkpoint-contract safetensors file")
    e.add_argument("checkpoint", metavar="RUN/last.pt", help="a fit checkpoint, or a plain state_dict of the decoder (.pt)")
    e.add_argument("--out", required=True, metavar="FILE")
    e.add_argument("--dtype", choices=["f32", "f16"], default="f32", help="weights' dtype (norm.* stay F32)")
    e.add_argument("--config", metavar="tiny|paper|FILE", help="for a plain state_dict: the model sizes to check it against")
    e.add_argument("--image-size", metavar="HxW", help="for a plain state_dict without --config: the frame size, e.g. 240x320")
    e.add_argument("--norm-from", metavar="DIR", help="for a state_dict without norm.*: a LeRobot dataset whose meta/stats.json gives them")

    r = sub.add_parser("predict", help="run a contract checkpoint in PyTorch on one frame and history")
    r.add_argument("checkpoint", metavar="CKPT", help="a checkpoint in the contract (safetensors)")
    r.add_argument("--image", required=True, metavar="FILE", help="PNG or JPEG (resized bilinearly to the model size)")
    r.add_argument("--proprio", required=True, metavar="CSV", help="p rows (oldest first) of J+F numbers")
    lat = r.add_mutually_exclusive_group()
    lat.add_argument("--latent", metavar="CSV", help="one row of Z numbers (default: zeros)")
    lat.add_argument("--sample-latent", type=_nonneg_int, metavar="SEED", help="z ~ N(0, I) from torch's generator with this seed")
    r.add_argument("--json", action="store_true", help='print {"actions", "device", "elapsed_ms"} as `autograsp infer --json` does')
    r.add_argument("--threads", type=_nonneg_int, default=0)
    return p


def cmd_fit(a) -> None:
    from .config import load_train_config
    from .train import Recipe, fit

    tc = load_train_config(a.config)
    for name, v in (("--lr", a.lr), ("--lr-backbone", a.lr_backbone), ("--weight-decay", a.weight_decay), ("--kl-weight", a.kl_weight)):
        if not (v >= 0 and v < float("inf")):
            raise UserError(f"{name}: expected a finite number >= 0, found {v}")
    if not (0 <= a.val_fraction < 1):
        raise UserError(f"--val-fraction: expected 0 <= f < 1, found {a.val_fraction}")
    recipe = Recipe(
        steps=a.steps,
        batch=a.batch,
        lr=a.lr,
        lr_backbone=a.lr_backbone,
        weight_decay=a.weight_decay,
        kl_weight=a.kl_weight,
        seed=a.seed,
        val_fraction=a.val_fraction,
        eval_every=a.eval_every,
        save_every=a.save_every,
        threads=a.threads,
        device=a.device,
        freeze_backbone=a.freeze_backbone,
        freeze_until=a.freeze_backbone_until,
        anchor_stride=a.anchor_stride,
    )
    fit(a.dataset, tc, a.out, recipe)


def _strip_prefix(sd: dict) -> dict:
    for prefix in ("module.", "policy."):
        if sd and all(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix) :]: v for k, v in sd.items()}
    return sd


def _stats_norm(root: str, cfg) -> dict:
    import numpy as np
    import torch

    path = Path(root) / "meta/stats.json"
    if not path.is_file():
        raise UserError(f"--norm-from {root}: {path} missing")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as ex:
        raise UserError(f"{path}: not valid JSON ({ex})") from None
    from .data import ACTION_KEY, MIN_STD, STATE_KEY

    out = {}
    for key, name, width in ((STATE_KEY, "proprio", cfg.proprio_width), (ACTION_KEY, "action", cfg.joints)):
        entry = doc.get(key)
        if not isinstance(entry, dict) or "mean" not in entry or "std" not in entry:
            raise UserError(f"{path}: key {key}: expected an object with mean and std")
        mean = np.asarray(entry["mean"], dtype=np.float64).reshape(-1)
        std = np.asarray(entry["std"], dtype=np.float64).reshape(-1)
        if mean.size != width or std.size != width:
            raise UserError(f"{path}: {key}.mean/std: expected {width} values each, found {mean.size} and {std.size}")
        std = np.where(std < MIN_STD, 1.0, std)
        out[f"norm.{name}_mean"] = torch.tensor(mean, dtype=torch.float32)
        out[f"norm.{name}_std"] = torch.tensor(std, dtype=torch.float32)
    return out


def cmd_export(a) -> None:
    import torch

    from .checkpoint import infer_config_from_state_dict, write_contract
    from .config import load_train_config
    from .train import RUN_FORMAT, load_run_checkpoint

    path = Path(a.checkpoint)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as ex:
        first = str(ex).splitlines()[0] if str(ex) else ""
        raise UserError(f"{path}: not a PyTorch checkpoint or state_dict ({type(ex).__name__}: {first})") from None
    if isinstance(obj, dict) and obj.get("format") == RUN_FORMAT:
        tc, ck = load_run_checkpoint(path)
        cfg = tc.model
        sd = {k[len("policy.") :]: v for k, v in ck["model"].items() if k.startswith("policy.")}
        source = f"fit checkpoint, step {ck['step']}"
    elif isinstance(obj, dict) and obj and all(isinstance(k, str) and torch.is_tensor(v) for k, v in obj.items()):
        sd = _strip_prefix(obj)
        sd = {k: v for k, v in sd.items() if not k.startswith("latent_encoder.")}
        if a.config:
            cfg = load_train_config(a.config).model
        elif a.image_size:
            m = re.fullmatch(r"(\d+)[x,](\d+)", a.image_size)
            if not m:
                raise UserError(f"--image-size: expected HxW such as 240x320, found {a.image_size!r}")
            cfg = infer_config_from_state_dict(str(path), sd, (int(m.group(1)), int(m.group(2))))
        else:
            raise UserError(
                f"{path}: a plain state_dict does not say the frame size: pass --config tiny|paper|FILE or --image-size HxW"
            )
        if a.norm_from:
            sd.update(_stats_norm(a.norm_from, cfg))
        source = "plain state_dict"
    else:
        raise UserError(
            f"{path}: expected a fit checkpoint (format {RUN_FORMAT!r}) or a state_dict of tensors, found {type(obj).__name__}"
        )
    write_contract(sd, cfg, a.out, a.dtype)
    n = sum(v.numel() for k, v in sd.items() if not k.endswith("num_batches_tracked"))
    print(f"exported {a.out}: {source}, {n} parameters, {a.dtype}", file=sys.stderr)


def read_csv_matrix(path: str, rows: int, cols: int) -> list[list[float]]:
    """The same rules as the engine's CSV reader: blank and `#` lines
    skipped, exactly `rows` rows of `cols` finite numbers."""
    import math

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file")
    if p.stat().st_size > 32 << 20:
        raise UserError(f"{p}: larger than the 32 MiB a CSV file may be")
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise UserError(f"{p}: not UTF-8 text") from None
    out: list[list[float]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != cols:
            raise UserError(f"{p}: line {line_no}: expected {cols} columns, found {len(cells)}")
        row = []
        for c, cell in enumerate(cells, start=1):
            try:
                v = float(cell)
            except ValueError:
                raise UserError(f"{p}: line {line_no}, column {c}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise UserError(f"{p}: line {line_no}, column {c}: {cell!r} is not finite")
            row.append(v)
        out.append(row)
    if len(out) != rows:
        raise UserError(f"{p}: expected {rows} rows of {cols} values, found {len(out)} rows")
    return out


def read_frame(path: str, height: int, width: int):
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file")
    try:
        with Image.open(p) as im:
            if im.format not in ("PNG", "JPEG"):
                raise UserError(f"{p}: expected a PNG or JPEG image, found {im.format}")
            im = im.convert("RGB")
            if im.size != (width, height):
                im = im.resize((width, height), Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8)
    except (UnidentifiedImageError, OSError) as ex:
        raise UserError(f"{p}: not a readable PNG or JPEG image ({ex})") from None


def cmd_predict(a) -> None:
    import torch

    from .checkpoint import load_decoder

    if a.threads:
        torch.set_num_threads(a.threads)
    model = load_decoder(a.checkpoint)
    cfg = model.cfg
    frame = torch.from_numpy(read_frame(a.image, cfg.image_height, cfg.image_width).copy())
    proprio = torch.tensor(read_csv_matrix(a.proprio, cfg.history, cfg.proprio_width), dtype=torch.float32)
    if a.latent:
        z = torch.tensor(read_csv_matrix(a.latent, 1, cfg.latent_dim)[0], dtype=torch.float32)
    elif a.sample_latent is not None:
        z = torch.randn(cfg.latent_dim, generator=torch.Generator().manual_seed(a.sample_latent))
    else:
        z = torch.zeros(cfg.latent_dim)
    start = time.perf_counter()
    with torch.no_grad():
        actions = model(frame[None], proprio[None], z[None])["actions"][0]
    elapsed_ms = (time.perf_counter() - start) * 1e3
    rows = [[float(v) for v in row] for row in actions.tolist()]
    if a.json:
        print(json.dumps({"actions": rows, "device": "pytorch-cpu", "elapsed_ms": elapsed_ms}))
    else:
        print(f"device: pytorch-cpu   inference: {elapsed_ms:.1f} ms")
        print("step    index   middle     ring    pinky  thumb-f  thumb-r   (degrees)")
        for i, row in enumerate(rows):
            print(f"{i:>4} " + " ".join(f"{v:>8.2f}" for v in row))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        {"fit": cmd_fit, "export": cmd_export, "predict": cmd_predict}[args.command](args)
    except UserError as ex:
        sys.stderr.write(f"error: {ex}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
    except Exception:  # a bug, not bad input
        traceback.print_exc()
        sys.stderr.write("error: internal error (a bug in autograsp_train; the traceback is above)\n")
        return 70
    return 0


if __name__ == "__main__":
    sys.exit(main())
