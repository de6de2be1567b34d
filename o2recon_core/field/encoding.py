"""NeuS-style positional encoding: ``[x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)]``.

The cascade's whole point is the frequency split (3 bands for the coarse block, 6 for the fine
one), so the number of bands is the one knob that matters here.
"""

from __future__ import annotations

import torch
from torch import nn


class PositionalEncoding(nn.Module):
    """Sinusoids at octave frequencies 2^0 .. 2^(n_freqs-1), the input itself first."""

    def __init__(self, n_freqs: int, in_dims: int = 3, include_input: bool = True) -> None:
        super().__init__()
        self.n_freqs = n_freqs
        self.in_dims = in_dims
        self.include_input = include_input
        self.register_buffer("freqs", 2.0 ** torch.arange(n_freqs, dtype=torch.float32), persistent=False)

    @property
    def out_dims(self) -> int:
        return self.in_dims * (int(self.include_input) + 2 * self.n_freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [x] if self.include_input else []
        if self.n_freqs > 0:
            xf = x[..., None, :] * self.freqs[:, None]  # (..., L, D)
            # interleave per frequency: sin(f0 x), cos(f0 x), sin(f1 x), ...
            sc = torch.stack([torch.sin(xf), torch.cos(xf)], dim=-2)  # (..., L, 2, D)
            parts.append(sc.flatten(-3))
        return torch.cat(parts, dim=-1)
