"""The VTM-VAE in PyTorch.

`VTMDecoder` is the policy, exactly as `shared/spec/MODEL.md` specifies it:
its `state_dict()` keys and shapes are the checkpoint contract's (plus
`*.num_batches_tracked`, which the contract ignores). `LatentEncoder` is the
VAE's encoder, used only in training. `VTMVAE` holds both.

The selective scan is a plain sequential loop over the tokens (no CUDA
kernels), so the module runs, and trains, anywhere PyTorch does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import EncoderConfig, ModelConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ---------------------------------------------------------------- ResNet-18
#: The trunk's parts in order; training can freeze a prefix of them.
TRUNK_PARTS = ("stem", "layer1", "layer2", "layer3", "layer4")


class BasicBlock(nn.Module):
    """torchvision's `BasicBlock` (same attribute names)."""

    def __init__(self, cin: int, cout: int, stride: int, eps: float):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout, eps=eps)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout, eps=eps)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout, eps=eps)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """torchvision's `resnet18` up to `layer4` (no avgpool/fc): the names
    `conv1`, `bn1`, `layer{1..4}.{0,1}.*` of the contract's `backbone.*`."""

    def __init__(self, eps: float):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64, eps=eps)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = [(64, 64, 1), (64, 128, 2), (128, 256, 2), (256, 512, 2)]
        for i, (cin, cout, stride) in enumerate(widths, start=1):
            layer = nn.Sequential(BasicBlock(cin, cout, stride, eps), BasicBlock(cout, cout, 1, eps))
            setattr(self, f"layer{i}", layer)
        # torchvision's initialisation.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def part_modules(self, part: str) -> list[nn.Module]:
        """The modules of one of `TRUNK_PARTS` (the stem is conv1, bn1 and
        the maxpool)."""
        if part == "stem":
            return [self.conv1, self.bn1]
        return [getattr(self, part)]

    def run_parts(self, x: torch.Tensor, first: int, last: int) -> torch.Tensor:
        """Runs `TRUNK_PARTS[first..=last]` on `x` (NCHW): the input of part
        `first` in, the output of part `last` out."""
        for part in TRUNK_PARTS[first : last + 1]:
            if part == "stem":
                x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
            else:
                x = getattr(self, part)(x)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.run_parts(x, 0, len(TRUNK_PARTS) - 1)


# ---------------------------------------------------------------- Mamba
def selective_scan(
    u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor
) -> torch.Tensor:
    """MODEL.md's recurrence, one token at a time.

    u, delta: [b, L, d_inner]; A: [d_inner, N]; B, C: [b, L, N]; D: [d_inner].
    s[t] = exp(delta[t]*A) * s[t-1] + delta[t]*B[t]*u[t];  y[t] = s[t]·C[t] + D*u[t].
    """
    b, L, di = u.shape
    n = A.shape[1]
    # unbind, not dA[:, t]: each slice's backward would allocate a full-size
    # zero tensor (b·L·d_inner·N) per token; unbind's is one stack.
    dA = torch.exp(delta.unsqueeze(-1) * A).unbind(1)  # L x [b, di, N]
    dBu = ((delta * u).unsqueeze(-1) * B.unsqueeze(2)).unbind(1)
    s = u.new_zeros(b, di, n)
    states = []
    for t in range(L):
        s = dA[t] * s + dBu[t]
        states.append(s)
    y = (torch.stack(states, dim=1) @ C.unsqueeze(-1)).squeeze(-1)  # b, L, di
    return y + u * D


class Mamba(nn.Module):
    """The reference Mamba layer's names and shapes (`<mamba>` in MODEL.md)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, di, n, r, k = cfg.d_model, cfg.d_inner, cfg.d_state, cfg.dt_rank, cfg.d_conv
        self.d_inner, self.d_state, self.dt_rank = di, n, r
        self.in_proj = nn.Linear(d, 2 * di, bias=False)
        self.conv1d = nn.Conv1d(di, di, k, groups=di, padding=k - 1, bias=True)
        self.x_proj = nn.Linear(di, r + 2 * n, bias=False)
        self.dt_proj = nn.Linear(r, di, bias=True)
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(di, 1))
        self.D = nn.Parameter(torch.ones(di))
        self.out_proj = nn.Linear(di, d, bias=False)
        # Mamba's initialisation: dt in [1e-3, 1e-1] log-uniform through an
        # inverse softplus in the bias, S4D-real A (above), D = 1.
        dt_std = r**-0.5
        nn.init.uniform_(self.dt_proj.weight, -dt_std, dt_std)
        dt = torch.exp(torch.rand(di) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3)).clamp(min=1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        L = x.shape[1]
        xi, g = self.in_proj(x).chunk(2, dim=-1)
        xc = self.conv1d(xi.transpose(1, 2))[..., :L].transpose(1, 2)
        u = F.silu(xc)
        dr, B, C = self.x_proj(u).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.softplus(self.dt_proj(dr), beta=1.0, threshold=20.0)
        A = -torch.exp(self.A_log)
        y = selective_scan(u, delta, A, B, C, self.D)
        return self.out_proj(y * F.silu(g))


class BidirectionalBlock(nn.Module):
    """Encoder block: `x = flip(x + Mamba(LN(x)))`."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.mixer = Mamba(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x + self.mixer(self.norm(x))).flip(1)


class PrefixBidirectionalBlock(nn.Module):
    """Decoder block: two-norm, Mamba over all L2 tokens, then a flip of the
    first L1 tokens only."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.l1 = cfg.l1
        self.norm_feat = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.norm_act = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.mixer = Mamba(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        l1 = self.l1
        u = torch.cat([self.norm_feat(x[:, :l1]), self.norm_act(x[:, l1:])], dim=1)
        x = x + self.mixer(u)
        return torch.cat([x[:, :l1].flip(1), x[:, l1:]], dim=1)


def central_aware_scan(rows: int, cols: int) -> list[tuple[int, int]]:
    """Rings from the outside in, each clockwise from its top-left corner."""
    order: list[tuple[int, int]] = []
    top, left, bottom, right = 0, 0, rows - 1, cols - 1
    while top <= bottom and left <= right:
        if top == bottom:
            order += [(top, c) for c in range(left, right + 1)]
        elif left == right:
            order += [(r, left) for r in range(top, bottom + 1)]
        else:
            order += [(top, c) for c in range(left, right + 1)]
            order += [(r, right) for r in range(top + 1, bottom + 1)]
            order += [(bottom, c) for c in range(right - 1, left - 1, -1)]
            order += [(r, left) for r in range(bottom - 1, top, -1)]
        top, left, bottom, right = top + 1, left + 1, bottom - 1, right - 1
    return order


class NormStats(nn.Module):
    """The contract's `norm.*` statistics (always F32 buffers)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        p, j = cfg.proprio_width, cfg.joints
        self.register_buffer("proprio_mean", torch.zeros(p))
        self.register_buffer("proprio_std", torch.ones(p))
        self.register_buffer("action_mean", torch.zeros(j))
        self.register_buffer("action_std", torch.ones(j))


class VTMDecoder(nn.Module):
    """The policy: MODEL.md's seven steps. `state_dict()` is the contract."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.backbone = ResNet18Trunk(cfg.batch_norm_eps)
        self.image_proj = nn.Linear(512, d)
        self.proprio_proj = nn.Linear(cfg.proprio_width, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.pos_embed = nn.Parameter(torch.randn(cfg.l1, d) * 0.02)
        self.action_queries = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.encoder = nn.ModuleList(BidirectionalBlock(cfg) for _ in range(cfg.n_encoder_layers))
        self.decoder = nn.ModuleList(PrefixBidirectionalBlock(cfg) for _ in range(cfg.n_decoder_layers))
        self.head_norm = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.action_head = nn.Linear(d, cfg.joints)
        self.norm = NormStats(cfg)
        order = central_aware_scan(cfg.feat_h, cfg.feat_w)
        self.register_buffer("_scan_rows", torch.tensor([r for r, _ in order]), persistent=False)
        self.register_buffer("_scan_cols", torch.tensor([c for _, c in order]), persistent=False)
        self.register_buffer("_img_mean", torch.tensor(IMAGENET_MEAN), persistent=False)
        self.register_buffer("_img_std", torch.tensor(IMAGENET_STD), persistent=False)

    def normalise_proprio(self, h: torch.Tensor) -> torch.Tensor:
        return (h - self.norm.proprio_mean) / self.norm.proprio_std

    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.norm.action_mean) / self.norm.action_std

    def normalise_frame(self, frame: torch.Tensor) -> torch.Tensor:
        """Step 1: frames [b, H, W, 3] (uint8, or float in 0..255) to the
        backbone's ImageNet-normalised NCHW input."""
        x = frame.to(self.pos_embed.dtype) / 255.0
        return ((x - self._img_mean) / self._img_std).permute(0, 3, 1, 2)

    def features(self, frame: torch.Tensor) -> torch.Tensor:
        """Steps 1-2: the backbone's output [b, Hf, Wf, 512] for frames
        [b, H, W, 3] (uint8, or float in 0..255)."""
        return self.backbone(self.normalise_frame(frame)).permute(0, 2, 3, 1)

    def features_from(self, x: torch.Tensor, first: int) -> torch.Tensor:
        """The backbone's output [b, Hf, Wf, 512] from the output `x` (NCHW)
        of trunk part `first - 1`: the rest of step 2, for training on a
        cached, frozen prefix of the trunk."""
        return self.backbone.run_parts(x.to(self.pos_embed.dtype), first, len(TRUNK_PARTS) - 1).permute(0, 2, 3, 1)

    def forward(
        self,
        frame: torch.Tensor | None,
        proprio: torch.Tensor,
        latent: torch.Tensor,
        trace: bool = False,
        features: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """frame: [b, H, W, 3] RGB (uint8, or float in 0..255); proprio:
        [b, p, J+F] raw units, oldest first; latent: [b, Z]. `features`
        ([b, Hf, Wf, 512], from `features(frame)`) stand in for the frame
        when the backbone is frozen and its output cached.

        Returns `actions_norm` and `actions` ([b, k, J]); with `trace`, also
        the fixtures' stages `features`, `tokens`, `encoded`, `action_tokens`.
        """
        cfg = self.cfg
        f = self.features(frame) if features is None else features.to(self.pos_embed.dtype)
        img = f[:, self._scan_rows, self._scan_cols]  # b, Hf*Wf, 512
        tokens = torch.cat(
            [
                self.latent_proj(latent).unsqueeze(1),
                self.proprio_proj(self.normalise_proprio(proprio)),
                self.image_proj(img),
            ],
            dim=1,
        )
        tokens = tokens + self.pos_embed
        x = tokens
        for blk in self.encoder:
            x = blk(x)
        encoded = x
        x = torch.cat([x, self.action_queries.expand(x.shape[0], -1, -1)], dim=1)
        for blk in self.decoder:
            x = blk(x)
        action_tokens = x[:, cfg.l1 :]
        actions_norm = self.action_head(self.head_norm(action_tokens))
        actions = actions_norm * self.norm.action_std + self.norm.action_mean
        out = {"actions_norm": actions_norm, "actions": actions}
        if trace:
            out.update(features=f, tokens=tokens, encoded=encoded, action_tokens=action_tokens)
        return out


class LatentEncoder(nn.Module):
    """The VAE's encoder (ACT's CVAE encoder): a transformer over
    `[CLS] ++ [proprio_t] ++ [a_t .. a_{t+k-1}]` (normalised, padded actions
    masked out of attention); the CLS output gives mu and log sigma^2 of z."""

    def __init__(self, cfg: ModelConfig, enc: EncoderConfig):
        super().__init__()
        d = cfg.d_model
        self.cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.proprio_in = nn.Linear(cfg.proprio_width, d)
        self.action_in = nn.Linear(cfg.joints, d)
        self.pos = nn.Parameter(torch.randn(1, 2 + cfg.chunk, d) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d, enc.heads, enc.ff_mult * d, enc.dropout, batch_first=True, norm_first=True
        )
        self.body = nn.TransformerEncoder(layer, enc.layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(d)
        self.to_latent = nn.Linear(d, 2 * cfg.latent_dim)

    def forward(
        self, proprio_norm: torch.Tensor, actions_norm: torch.Tensor, pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """proprio_norm: [b, J+F] (the newest sample); actions_norm: [b, k, J];
        pad: [b, k] bool, True where the chunk ran past the episode."""
        b = actions_norm.shape[0]
        x = torch.cat(
            [self.cls.expand(b, -1, -1), self.proprio_in(proprio_norm).unsqueeze(1), self.action_in(actions_norm)],
            dim=1,
        )
        x = x + self.pos
        mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=pad.device), pad], dim=1)
        h = self.out_norm(self.body(x, src_key_padding_mask=mask)[:, 0])
        mu, logvar = self.to_latent(h).chunk(2, dim=-1)
        return mu, logvar


class VTMVAE(nn.Module):
    """Encoder + decoder. `policy` is the exported part."""

    def __init__(self, cfg: ModelConfig, enc: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.policy = VTMDecoder(cfg)
        self.latent_encoder = LatentEncoder(cfg, enc)

    def forward(
        self,
        frame: torch.Tensor | None,
        proprio: torch.Tensor,
        actions: torch.Tensor,
        pad: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Training pass: encode the true chunk to q(z), sample z with the
        reparameterisation trick, decode. Returns the normalised prediction,
        the normalised target, mu and logvar."""
        target = self.policy.normalise_actions(actions)
        mu, logvar = self.latent_encoder(self.policy.normalise_proprio(proprio[:, -1]), target, pad)
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        out = self.policy(frame, proprio, z, features=features)
        return {"pred": out["actions_norm"], "target": target, "mu": mu, "logvar": logvar}


def vae_loss(
    out: dict[str, torch.Tensor], pad: torch.Tensor, kl_weight: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ACT's loss: L1 over the valid (unpadded) chunk entries plus
    `kl_weight` times KL(q(z) || N(0, I)) (summed over z, mean over the
    batch). Returns (total, l1, kl)."""
    valid = (~pad).unsqueeze(-1).to(out["pred"].dtype)
    l1 = ((out["pred"] - out["target"]).abs() * valid).sum() / (valid.sum() * out["pred"].shape[-1]).clamp(min=1)
    mu, logvar = out["mu"], out["logvar"]
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
    return l1 + kl_weight * kl, l1, kl
