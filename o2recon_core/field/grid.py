"""Multi-resolution dense feature grid over [-1, 1]^3 (GO-Surf / instant-NSR style, not hashed).

Positional encoding with a few octaves cannot hold centimetre detail (6 bands: shortest
wavelength ~1/5 of the bounding sphere's radius); a grid stores it locally, where there is data,
and leaves untouched cells at their near-zero init. Interpolation is a hand-written trilinear
gather rather than `grid_sample`: it is differentiable twice (so the eikonal and normal losses
can use autograd gradients) and, with all levels in one table, one gather serves every level.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

# the 8 cell corners as 0/1 offsets along x, y, z (z fastest, as the table's rows)
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def level_resolutions(n_levels: int, min_res: int, max_res: int) -> list[int]:
    """Geometric progression of vertices per axis from `min_res` to `max_res` (instant-NGP)."""
    if n_levels == 1:
        return [max_res]
    growth = (max_res / min_res) ** (1.0 / (n_levels - 1))
    return [round(min_res * growth ** i) for i in range(n_levels)]


class FeatureGrid(nn.Module):
    """`n_levels` dense grids of `features` channels; maps points (P, 3) to (P, n_levels * features).

    Level l has R_l vertices per axis spanning [-1, 1] (vertex i at -1 + 2 i / (R_l - 1), as
    `grid_sample(align_corners=True)`); points outside are clamped to the cube. All levels share one
    (sum R_l^3, features) parameter so a single index gathers the 8 corners of every level.
    """

    def __init__(self, n_levels: int = 6, min_res: int = 16, max_res: int = 128, features: int = 2,
                 init_std: float = 1e-4) -> None:
        super().__init__()
        if not 2 <= min_res <= max_res:
            raise ValueError(f"grid resolutions {min_res}..{max_res}: need 2 <= min <= max vertices per axis")
        self.resolutions = level_resolutions(n_levels, min_res, max_res)
        self.features = features
        sizes = [r ** 3 for r in self.resolutions]
        self.table = nn.Parameter(torch.randn(sum(sizes), features) * init_std)
        res = torch.tensor(self.resolutions)
        self.register_buffer("res", res, persistent=False)
        # row of each level's 8 corners relative to a cell's lower corner, level start included: (L, 8)
        level_start = torch.cumsum(torch.tensor([0] + sizes[:-1]), 0)
        corner_rows = (_CORNERS[:, 0] * res[:, None] + _CORNERS[:, 1]) * res[:, None] + _CORNERS[:, 2]
        self.register_buffer("corner_rows", corner_rows + level_start[:, None], persistent=False)

    @property
    def out_dims(self) -> int:
        return len(self.resolutions) * self.features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        res = self.res.to(x.dtype)
        pos = (x.clamp(-1.0, 1.0)[:, None, :] + 1.0) * 0.5 * (res[:, None] - 1.0)  # (P, L, 3) in vertex units
        base = torch.minimum(pos.detach().floor(), res[:, None] - 2.0)  # lower corner; keeps base + 1 in range
        frac = (pos - base)[..., None]  # (P, L, 3, 1); carries the gradient w.r.t. x
        b = base.long()
        lower = (b[..., 0] * self.res + b[..., 1]) * self.res + b[..., 2]  # (P, L): the lower corner's row
        rows = lower[..., None] + self.corner_rows  # (P, L, 8)
        v = self.table.index_select(0, rows.flatten()).reshape(*rows.shape[:2], 2, 2, 2, self.features)
        # lerp along z, then y, then x: ~2x faster on CPU (double backward included) than
        # weighting the 8 corners by products of (1 - f, f) and summing
        v = v[:, :, :, :, 0] + frac[:, :, None, None, 2] * (v[:, :, :, :, 1] - v[:, :, :, :, 0])
        v = v[:, :, :, 0] + frac[:, :, None, 1] * (v[:, :, :, 1] - v[:, :, :, 0])
        v = v[:, :, 0] + frac[:, :, 0] * (v[:, :, 1] - v[:, :, 0])
        return v.flatten(1)


def param_groups(module: nn.Module, grid_lr_scale: float) -> list[tuple[dict[str, Any], float]]:
    """`module`'s parameters as (optimiser param group, learning-rate scale) pairs.

    Grid entries each see a handful of points per step, so they want a larger step than the
    MLP weights (instant-NGP trains its grid at 1e-2): their group's scale is `grid_lr_scale`.
    Their group also asks for the fused Adam kernel: the default one's separate passes (its sqrt
    above all) over millions of entries took 0.2 s of a 0.46 s fast-preset iteration on CPU.
    Without grids this is one group of `parameters()` in order with the default kernel, as a plain
    ``Adam(module.parameters())`` has, so runs and checkpoints from before grids are unchanged.
    """
    in_grids = {id(p) for m in module.modules() if isinstance(m, FeatureGrid) for p in m.parameters()}
    rest = [p for p in module.parameters() if id(p) not in in_grids]
    grids = [p for p in module.parameters() if id(p) in in_grids]
    return [({"params": rest}, 1.0)] + ([({"params": grids, "fused": True}, grid_lr_scale)] if grids else [])
