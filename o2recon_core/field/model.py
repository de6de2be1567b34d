"""The trained field: SDF network, colour network and NeuS's learned sharpness, in one module.

One module so that a checkpoint is one state dict and the renderer and mesh extraction query
the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.sdf import GradientMethod, sdf_and_gradient


class SingleVariance(nn.Module):
    """NeuS's global inverse standard deviation ``s = exp(10 v)``; larger s = sharper surface."""

    def __init__(self, init: float = 0.3) -> None:
        super().__init__()
        self.variance = nn.Parameter(torch.tensor(float(init)))

    def inv_s(self) -> torch.Tensor:
        return torch.exp(self.variance * 10.0).clamp(1e-6, 1e6)


@dataclass
class FieldSamples:
    sdf: torch.Tensor  # (P,)
    gradient: torch.Tensor  # (P, 3)
    color: torch.Tensor  # (P, 3)


class NeuSField(nn.Module):
    def __init__(self, sdf: nn.Module, color: ColorNetwork, variance: SingleVariance,
                 gradient_method: GradientMethod = "autograd", fd_eps: float = 5e-3) -> None:
        super().__init__()
        self.sdf = sdf
        self.color = color
        self.variance = variance
        self.gradient_method: GradientMethod = gradient_method
        self.fd_eps = fd_eps

    def sdf_only(self, x: torch.Tensor) -> torch.Tensor:
        return self.sdf(x)[0]

    def query(self, x: torch.Tensor, view_dirs: torch.Tensor, create_graph: bool = True) -> FieldSamples:
        """SDF, gradient and colour at points `x` (P, 3) seen along unit directions `view_dirs`."""
        s, feat, grad = sdf_and_gradient(self.sdf, x, self.gradient_method, create_graph, self.fd_eps)
        return FieldSamples(s, grad, self.color(x, view_dirs, grad, feat))
