"""SDF networks: the paper's cascaded coarse/fine SDF and a plain single MLP for the ablation.

Both map normalised points (P, 3) to an SDF (P,) and a feature (P, F) for the colour branch, and
start as a sphere of radius 0.5 (geometric initialisation, Atzmon & Lipman / IDR / NeuS), so an
untrained field already renders a plausible object-sized blob.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from o2recon_core.field.encoding import PositionalEncoding

GradientMethod = Literal["autograd", "finite_difference"]


class SDFNetwork(Protocol):
    feature_dims: int

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


def _maybe_weight_norm(layer: nn.Linear, enabled: bool) -> nn.Module:
    return weight_norm(layer) if enabled else layer


class GeometricMLP(nn.Module):
    """IDR/NeuS SDF MLP: Softplus(beta=100), skip connections, sphere initialisation.

    `in_dims` is the encoded width; only its first 3 entries (the raw coordinates) get non-zero
    initial weights, so the network starts as ``|x| - radius`` whatever the encoding.
    """

    def __init__(self, in_dims: int, hidden: int, n_layers: int, out_dims: int, skip_in: tuple[int, ...],
                 radius: float = 0.5, use_weight_norm: bool = True) -> None:
        super().__init__()
        dims = [in_dims] + [hidden] * n_layers + [out_dims]
        self.skip_in = tuple(skip_in)
        layers = []
        for i in range(len(dims) - 1):
            out = dims[i + 1] - dims[0] if (i + 1) in self.skip_in else dims[i + 1]
            lin = nn.Linear(dims[i], out)
            last = i == len(dims) - 2
            with torch.no_grad():
                if last:
                    nn.init.normal_(lin.weight, mean=math.sqrt(math.pi) / math.sqrt(dims[i]), std=1e-4)
                    nn.init.constant_(lin.bias, -radius)
                else:
                    nn.init.constant_(lin.bias, 0.0)
                    nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0) / math.sqrt(out))
                    if i == 0:
                        lin.weight[:, 3:] = 0.0
                    elif i in self.skip_in:
                        lin.weight[:, -(dims[0] - 3):] = 0.0
            layers.append(_maybe_weight_norm(lin, use_weight_norm))
        self.layers = nn.ModuleList(layers)
        self.act = nn.Softplus(beta=100)

    def forward(self, encoded: torch.Tensor) -> torch.Tensor:
        h = encoded
        for i, layer in enumerate(self.layers):
            if i in self.skip_in:
                h = torch.cat([h, encoded], dim=-1) / math.sqrt(2.0)
            h = layer(h)
            if i < len(self.layers) - 1:
                h = self.act(h)
        return h


class CascadedSDF(nn.Module):
    """Coarse block (low frequencies, shallow) plus a fine block predicting SDF/feature residuals.

    Stage 1 trains the coarse block alone (`fine_enabled` False: the fine block is not even
    evaluated); stage 2 adds ``f_fine([fine_encoding(x), coarse feature])`` to both outputs. The
    fine encoding is the paper's 6-band `PositionalEncoding` by default, or a `FeatureGrid` for
    detail finer than its ~1/5-radius wavelength; the coarse block stays the smooth prior for what
    no camera saw either way. The fine block's last layer starts at zero (weights and bias) so
    switching stages leaves the surface where stage 1 put it; the release uses a
    default-initialised last layer with zero bias, which makes the SDF jump at the switch.
    `fine_enabled` is a buffer, so checkpoints carry the stage.
    """

    def __init__(self, coarse_freqs: int = 3, fine_encoding: nn.Module | None = None, hidden: int = 64,
                 coarse_layers: int = 4, coarse_skip: tuple[int, ...] = (3,), fine_layers: int = 2,
                 feature_dims: int = 64, radius: float = 0.5, use_weight_norm: bool = True) -> None:
        super().__init__()
        self.feature_dims = feature_dims
        self.pe_low = PositionalEncoding(coarse_freqs)
        self.fine_encoding = PositionalEncoding(6) if fine_encoding is None else fine_encoding
        self.coarse = GeometricMLP(self.pe_low.out_dims, hidden, coarse_layers, 1 + feature_dims, coarse_skip,
                                   radius, use_weight_norm)
        fine: list[nn.Module] = []
        width = self.fine_encoding.out_dims + feature_dims
        for _ in range(fine_layers):
            fine += [_maybe_weight_norm(nn.Linear(width, hidden), use_weight_norm), nn.Softplus(beta=100)]
            width = hidden
        last = nn.Linear(width, 1 + feature_dims)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        fine.append(last)
        self.fine = nn.Sequential(*fine)
        self.register_buffer("fine_enabled", torch.tensor(False))

    def set_stage(self, stage: int) -> None:
        self.fine_enabled.fill_(stage >= 2)

    @property
    def stage(self) -> int:
        return 2 if bool(self.fine_enabled) else 1

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.coarse(self.pe_low(x))
        if bool(self.fine_enabled):
            out = out + self.fine(torch.cat([self.fine_encoding(x), out[..., 1:]], dim=-1))
        return out[..., 0], out[..., 1:]


class PlainSDF(nn.Module):
    """A single NeuS-like MLP (the ablation without the cascade); NeuS itself is 6 bands, 8x256."""

    def __init__(self, freqs: int = 6, hidden: int = 256, n_layers: int = 8, skip: tuple[int, ...] = (4,),
                 feature_dims: int = 64, radius: float = 0.5, use_weight_norm: bool = True) -> None:
        super().__init__()
        self.feature_dims = feature_dims
        self.pe = PositionalEncoding(freqs)
        self.mlp = GeometricMLP(self.pe.out_dims, hidden, n_layers, 1 + feature_dims, skip, radius, use_weight_norm)

    def set_stage(self, stage: int) -> None:
        """One network, one stage: kept so the trainer treats both SDFs alike."""

    @property
    def stage(self) -> int:
        return 1

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.mlp(self.pe(x))
        return out[..., 0], out[..., 1:]


# Regular tetrahedron vertices: sum(k) = 0 and sum(k k^T) = 4 I, so four samples give the gradient.
_TETRA = torch.tensor([[1.0, -1.0, -1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, 1.0, 1.0]])


def sdf_and_gradient(sdf: nn.Module, x: torch.Tensor, method: GradientMethod = "autograd",
                     create_graph: bool = True, fd_eps: float = 5e-3
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SDF (P,), feature (P, F) and spatial gradient (P, 3) at `x`.

    ``autograd`` is exact; with `create_graph` the eikonal and normal losses back-propagate
    through it (a double backward). ``finite_difference`` evaluates four tetrahedral offsets in
    the same batch (instant-nsr-pl / Neuralangelo style): no double backward, and its smoothing
    at scale `fd_eps` acts like a mild curvature regulariser.
    """
    if method == "finite_difference":
        offsets = _TETRA.to(x) * fd_eps
        pts = torch.cat([x[None], x[None] + offsets[:, None]], dim=0)  # (5, P, 3)
        s, feat = sdf(pts.reshape(-1, 3))
        s = s.reshape(5, -1)
        grad = (s[1:, :, None] * _TETRA.to(x)[:, None]).sum(0) / (4.0 * fd_eps)
        return s[0], feat.reshape(5, x.shape[0], -1)[0], grad
    if method != "autograd":
        raise ValueError(f"unknown gradient method {method!r}")
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True) if not x.requires_grad else x
        s, feat = sdf(xg)
        grad = torch.autograd.grad(s, xg, torch.ones_like(s), create_graph=create_graph)[0]
    return s, feat, grad
