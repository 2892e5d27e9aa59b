"""The local cross-attention of RPANet ("Network Architecture"): each query pixel attends to a dilated k x k field.

For query pixel ``o`` and field offsets ``delta_j`` (``j = 1 .. k^2``, multiples of the dilation):

    y_o = sum_j softmax_j(q_o . k_{o + delta_j} / sqrt(c)) (v_{o + delta_j} + r_j)

``Q`` comes from one view and ``K``, ``V`` from the other through 1 x 1 convolutions; ``r`` is the learnable
relative embedding of each offset (the paper's ``r_{o,p}``, a "flow from o to p"). Offsets falling outside the
feature map are masked out of the softmax.

Convention: feature maps are (B, C, H, W); offset ``j`` is ``(dy, dx) = dilation * (j // k - k // 2,
j % k - k // 2)`` in feature pixels (row-major over the field).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rp2build.errors import ShapeError


class LocalCrossAttention(nn.Module):
    """Cross-attention over a local, dilated field.

    Args:
        query_channels: channels of the query features.
        key_channels: channels of the key / value features.
        dim: channels of ``Q`` and ``K``.
        value_dim: channels of ``V`` and of the output.
        field: ``k``, odd.
        dilation: spacing of the field, feature pixels.
        relative_embedding: add the learnable ``r_j`` to the values (off: the paper's "w/o RE").
    """

    def __init__(
        self,
        query_channels: int,
        key_channels: int,
        dim: int = 16,
        value_dim: int = 32,
        field: int = 9,
        dilation: int = 1,
        relative_embedding: bool = True,
    ):
        super().__init__()
        if field < 1 or field % 2 != 1:
            raise ShapeError(f"attention field must be a positive odd number, got {field}")
        if dilation < 1:
            raise ShapeError(f"attention dilation must be >= 1, got {dilation}")
        self.field, self.dilation, self.dim = field, dilation, dim
        self.to_q = nn.Conv2d(query_channels, dim, 1)
        self.to_k = nn.Conv2d(key_channels, dim, 1)
        self.to_v = nn.Conv2d(key_channels, value_dim, 1)
        self.relative = nn.Parameter(torch.zeros(field * field, value_dim)) if relative_embedding else None
        half = field // 2
        offsets = [(dilation * (a - half), dilation * (b - half)) for a in range(field) for b in range(field)]
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.float32), persistent=False)

    def forward(self, query: torch.Tensor, other: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Attend from ``query`` (B, Cq, H, W) into ``other`` (B, Ck, H, W).

        Returns:
            ``(y, attention)``: (B, value_dim, H, W) and (B, k^2, H, W) (softmax weights, sum 1 over axis 1).
        """
        if query.shape[0] != other.shape[0] or query.shape[-2:] != other.shape[-2:]:
            raise ShapeError(f"attention: query {tuple(query.shape)} and other {tuple(other.shape)} differ in B, H, W")
        b, _, h, w = query.shape
        q = self.to_q(query)
        pad = self.dilation * (self.field // 2)
        k = F.pad(self.to_k(other), (pad, pad, pad, pad))
        v = F.pad(self.to_v(other), (pad, pad, pad, pad))
        ones = F.pad(query.new_ones(1, 1, h, w), (pad, pad, pad, pad))
        scale = self.dim**-0.5
        sims, valid = [], []
        for dy, dx in self.offsets.tolist():
            ys, xs = pad + int(dy), pad + int(dx)
            sims.append((q * k[:, :, ys : ys + h, xs : xs + w]).sum(1) * scale)
            valid.append(ones[:, 0, ys : ys + h, xs : xs + w])
        sim = torch.stack(sims, 1)
        mask = torch.stack(valid, 1) > 0
        attention = torch.softmax(sim.masked_fill(~mask, torch.finfo(sim.dtype).min), dim=1)
        y = torch.zeros(b, v.shape[1], h, w, dtype=v.dtype, device=v.device)
        for j, (dy, dx) in enumerate(self.offsets.tolist()):
            ys, xs = pad + int(dy), pad + int(dx)
            y = y + attention[:, j : j + 1] * v[:, :, ys : ys + h, xs : xs + w]
        if self.relative is not None:
            y = y + torch.einsum("bjhw,jc->bchw", attention, self.relative)
        return y, attention

    def expected_offset(self, attention: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W) attention-weighted mean offset ``(dx, dy)`` in feature pixels (a soft match)."""
        off = self.offsets[:, [1, 0]].to(attention.dtype)
        return torch.einsum("bjhw,jc->bchw", attention, off)
