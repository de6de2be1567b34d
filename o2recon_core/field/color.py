"""IDR-style colour branch: radiance from position, view direction, SDF gradient and feature."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from o2recon_core.field.encoding import PositionalEncoding


class ColorNetwork(nn.Module):
    """``sigmoid(MLP([x, PE(view dir), gradient, feature]))``; the gradient input lets the colour
    branch explain shading by orientation instead of bending the geometry."""

    def __init__(self, feature_dims: int = 64, hidden: int = 64, n_layers: int = 2, view_freqs: int = 4,
                 use_weight_norm: bool = True) -> None:
        super().__init__()
        self.pe_view = PositionalEncoding(view_freqs)
        width = 3 + self.pe_view.out_dims + 3 + feature_dims
        layers: list[nn.Module] = []
        for _ in range(n_layers):
            lin = nn.Linear(width, hidden)
            layers += [weight_norm(lin) if use_weight_norm else lin, nn.ReLU()]
            width = hidden
        out = nn.Linear(width, 3)
        layers += [weight_norm(out) if use_weight_norm else out, nn.Sigmoid()]
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, view_dirs: torch.Tensor, gradients: torch.Tensor,
                features: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([x, self.pe_view(view_dirs), gradients, features], dim=-1))
