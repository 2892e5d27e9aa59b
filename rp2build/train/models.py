"""RPANet in miniature and the GammaNet baseline: gamma maps from a homography-aligned pair.

- :class:`RPANet`: a CNN encoder shared by ``I_t`` and ``I_s^w`` (stop-gradient on the warped branch, the
  paper's "DE"), the local cross-attention of :mod:`rp2build.train.attention` (Q from the target features, K and
  V from the warped-source features), and a fusion head (a small U-Net) that outputs gamma from the target
  features, the attended values and the attention's expected offset (a soft match, 2 channels).
- :class:`GammaNet`: the same encoder on the stacked pair (6 channels) and the same head, no cross-attention.
- :class:`TargetNet`: the same encoder on the target image alone and the same head (a baseline that cannot see
  parallax: whatever it scores comes from the appearance and layout of one image).

Convention: inputs are (B, 3, H, W) RGB in [0, 1] at the training scale; the encoder ends at 1/4 (the
attention works there: at the default scale 0.25 a feature pixel is 16 pixels of the stored 960 x 512 image,
and a 9 x 9 field reaches +-64 of them), the head goes down to 1/16 and back up to the input resolution with
skips from the encoder at 1/2 and 1 (bilinear upsampling with pixel-centre alignment, ``align_corners=False``:
``u' = (u + 0.5) s - 0.5``), and gamma comes out at (H, W). The last layer starts at zero, so an untrained
network predicts gamma = 0 (the road everywhere: the homography alone). Both images are standardised with the
target's per-channel mean and standard deviation before the encoder (:func:`_normalise`).

Query side: the paper takes Q from the source features. Here Q comes from the target, so that the attended
output lives on the target pixel grid, where gamma and ``u_res`` are defined (``docs/geometry.md``); the match of
target pixel ``p_t`` sits at ``p_t + u_res`` in ``I_s^w``, within the field.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from rp2build.train.attention import LocalCrossAttention

#: Floor of the per-image standard deviation in :func:`_normalise` (a flat image is not blown up).
_MIN_STD = 0.02
#: Gamma of the road is 0 and of most objects well below 1; the output layer is scaled down by this.
_GAMMA_SCALE = 0.1


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ELU(inplace=True))


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class Encoder(nn.Module):
    """(B, in_ch, H, W) -> features at 1 (B, c/2, H, W), 1/2 (B, c, H/2, W/2) and 1/4 (B, 2c, H/4, W/4)."""

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        c = channels
        self.to_full = _conv(in_channels, c // 2)
        self.to_half = nn.Sequential(_conv(c // 2, c, 2), _conv(c, c))
        self.to_quarter = nn.Sequential(_conv(c, 2 * c, 2), _conv(2 * c, 2 * c))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        full = self.to_full(x)
        half = self.to_half(full)
        return full, half, self.to_quarter(half)


class GammaHead(nn.Module):
    """Feature fusion: features at 1/4 (B, in_ch), the encoder's skips at 1/2 (B, c) and 1 (B, c/2) -> gamma.

    A U-Net from 1/4 down to 1/16 and back up to the input resolution, where gamma (B, 1, H, W) is predicted (so
    that the far road, a few rows near the horizon, is not blurred with what stands on it).
    """

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        c = channels
        self.fuse = nn.Sequential(_conv(in_channels, 2 * c), _conv(2 * c, 2 * c))
        self.down1 = nn.Sequential(_conv(2 * c, 2 * c, 2), _conv(2 * c, 2 * c))
        self.down2 = nn.Sequential(_conv(2 * c, 2 * c, 2), _conv(2 * c, 2 * c))
        self.up1 = nn.Sequential(_conv(4 * c, 2 * c), _conv(2 * c, 2 * c))
        self.up0 = nn.Sequential(_conv(4 * c, 2 * c), _conv(2 * c, 2 * c))
        self.up_half = nn.Sequential(_conv(3 * c, c), _conv(c, c))
        self.up_full = nn.Sequential(_conv(c + c // 2, c // 2), _conv(c // 2, c // 2))
        self.out = nn.Conv2d(c // 2, 1, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, skip_half: torch.Tensor, skip_full: torch.Tensor) -> torch.Tensor:
        x0 = self.fuse(x)
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        y1 = self.up1(torch.cat([_up(x2, x1), x1], 1))
        y0 = self.up0(torch.cat([_up(y1, x0), x0], 1))
        yh = self.up_half(torch.cat([_up(y0, skip_half), skip_half], 1))
        yf = self.up_full(torch.cat([_up(yh, skip_full), skip_full], 1))
        return _GAMMA_SCALE * self.out(yf)


def _normalise(target: torch.Tensor, warped: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both images standardised with the target's per-channel mean and standard deviation (per sample).

    The same affine map for both keeps their photometric relation; it removes the global brightness, contrast
    and colour cast of a scene (dusk, rain), which carry no geometry.
    """
    mean = target.mean(dim=(2, 3), keepdim=True)
    std = target.std(dim=(2, 3), keepdim=True).clamp(min=_MIN_STD)
    return (target - mean) / std, (warped - mean) / std


@dataclass(frozen=True)
class ModelSpec:
    """What a checkpoint needs to rebuild its network."""

    model: Literal["rpanet", "gammanet", "targetnet"] = "rpanet"
    channels: int = 32
    attention_field: int = 9
    attention_dilation: int = 1
    attention_dim: int = 16
    relative_embedding: bool = True
    stop_gradient: bool = True

    def as_dict(self) -> dict:
        return asdict(self)


class RPANet(nn.Module):
    """Shared encoder, cross-attention, fusion head. ``forward(I_t, I_s^w) -> gamma`` (B, 1, H, W)."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        c = spec.channels
        self.encoder = Encoder(3, c)
        self.attention = LocalCrossAttention(
            2 * c, 2 * c, spec.attention_dim, c, spec.attention_field, spec.attention_dilation, spec.relative_embedding
        )
        self.head = GammaHead(3 * c + 2, c)

    def forward(self, target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        target, warped = _normalise(target, warped)
        full_t, half_t, f_t = self.encoder(target)
        if self.spec.stop_gradient:
            with torch.no_grad():
                f_w = self.encoder(warped)[2]
        else:
            f_w = self.encoder(warped)[2]
        y, attention = self.attention(f_t, f_w)
        soft_offset = self.attention.expected_offset(attention)
        return self.head(torch.cat([f_t, y, soft_offset], 1), half_t, full_t)


class GammaNet(nn.Module):
    """The encoder on the stacked pair (6 channels), the same head, no cross-attention."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.encoder = Encoder(6, spec.channels)
        self.head = GammaHead(2 * spec.channels, spec.channels)

    def forward(self, target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        full, half, quarter = self.encoder(torch.cat(_normalise(target, warped), 1))
        return self.head(quarter, half, full)


class TargetNet(nn.Module):
    """The encoder on the target image alone (3 channels), the same head; ``forward(I_t, I_s^w)`` ignores ``I_s^w``."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.encoder = Encoder(3, spec.channels)
        self.head = GammaHead(2 * spec.channels, spec.channels)

    def forward(self, target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        full, half, quarter = self.encoder(_normalise(target, target)[0])
        return self.head(quarter, half, full)


def make_model(spec: ModelSpec) -> nn.Module:
    """The network of a spec (``rpanet``, ``gammanet`` or ``targetnet``)."""
    return {"rpanet": RPANet, "gammanet": GammaNet, "targetnet": TargetNet}[spec.model](spec)
