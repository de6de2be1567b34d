"""The learned shape prior's network: a small 3D U-Net from evidence grids to occupancy logits.

Input: the four evidence channels of `shape_grid.evidence_grid` (surface, free, unknown, hull)
plus the voxel's normalised x, y, z (added here, so the caller passes the evidence alone: the
canonical frame has z up and x towards the cameras, and where a part lies matters, a chair's
seat is at seat height). Output: occupancy logits at the same resolution. Three levels of two
3x3x3 convolutions each (GroupNorm, SiLU), skip connections; `base` 12 is ~0.2M parameters.

Weights are a plain dict of tensors plus JSON metadata (`save_weights`), so `from_pretrained`
reads them with ``torch.load(weights_only=True)``: no pickled code runs.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from o2recon_core.errors import ConfigError
from o2recon_core.priors.shape_grid import CHANNELS

#: Where the shipped weights live (`priors.shape_prior=on`).
PACKAGED_WEIGHTS = Path(__file__).parent / "weights" / "shape_prior.pt"


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.SiLU(),
                         nn.Conv3d(cout, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.SiLU())


class ShapeCompletionNet(nn.Module):
    def __init__(self, base: int = 12, in_channels: int = len(CHANNELS)) -> None:
        super().__init__()
        self.base, self.in_channels = base, in_channels
        self.enc1 = _block(in_channels + 3, base)
        self.enc2 = _block(base, 2 * base)
        self.mid = _block(2 * base, 4 * base)
        self.dec2 = _block(4 * base + 2 * base, 2 * base)
        self.dec1 = _block(2 * base + base, base)
        self.out = nn.Conv3d(base, 1, 1)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, evidence: torch.Tensor) -> torch.Tensor:
        """(B, 4, R, R, R) evidence -> (B, R, R, R) occupancy logits; R divisible by 4."""
        b, _, r = evidence.shape[:3]
        c = (torch.arange(r, dtype=evidence.dtype, device=evidence.device) + 0.5) * (2.0 / r) - 1.0
        coords = torch.stack(torch.meshgrid(c, c, c, indexing="ij"))[None].expand(b, -1, -1, -1, -1)
        e1 = self.enc1(torch.cat([evidence, coords], dim=1))
        e2 = self.enc2(F.max_pool3d(e1, 2))
        m = self.mid(F.max_pool3d(e2, 2))
        d2 = self.dec2(torch.cat([F.interpolate(m, scale_factor=2.0, mode="nearest"), e2], dim=1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0, mode="nearest"), e1], dim=1))
        return self.out(d1)[:, 0]


def save_weights(model: ShapeCompletionNet, path: Path, metadata: dict | None = None) -> None:
    """The state dict, the architecture and `metadata` (what it was trained on), atomically."""
    from o2recon_core.fileio import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
               "base": model.base, "in_channels": model.in_channels,
               "metadata": json.dumps(metadata or {})}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def from_pretrained(path: str | Path, device: torch.device | str = "cpu") -> ShapeCompletionNet:
    """The network saved at `path` by `save_weights`, in eval mode; a clear error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no shape-prior weights there (priors.shape_prior: 'on' for the shipped "
                          "weights, 'off', or the path of a file scripts/train_shape_prior.py wrote)")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
        model = ShapeCompletionNet(int(payload["base"]), int(payload["in_channels"]))
        model.load_state_dict(payload["state_dict"])
        model.metadata = json.loads(payload.get("metadata", "{}"))
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, EOFError, pickle.UnpicklingError) as exc:
        raise ConfigError(f"{path}: not shape-prior weights ({type(exc).__name__}: {exc})") from exc
    return model.to(device).eval()


def weights_path(setting: str) -> Path | None:
    """`priors.shape_prior` -> the weights file: None for 'off', the shipped file for 'on'."""
    if setting.lower() in ("off", "none", "false", "0", ""):
        return None
    return PACKAGED_WEIGHTS if setting.lower() in ("on", "true", "1") else Path(setting)
