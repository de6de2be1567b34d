"""The trainer's checkpoint, `WORK/train/checkpoint.pt`: writing it, resuming from it, and the
trained field it holds (`load_field`, for mesh extraction).

One torch file with everything that decides the next iteration (iteration, field, Adam, both
random generators) and what it was trained on: the config, the views' normalisation (center,
scale, rotation into the canonical object frame) and a fingerprint of the views (frame ids and a
hash of their pixels). A resume that would continue on other views or another normalisation,
e.g. after in-painting was re-run, is refused, and so is an extraction from views the field
was not trained on.

The file holds tensors, numbers, strings and plain containers only, and is read with
`torch.load(weights_only=True)`: work folders travel (shared disks, clusters, a colleague's
folder), and a pickled object in a crafted checkpoint would otherwise run code when loaded.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from o2recon_core.config import Config, config_from_dict, config_to_dict
from o2recon_core.contract import checkpoint_path
from o2recon_core.errors import CheckpointError, ConfigError, O2ReconError
from o2recon_core.field.model import NeuSField
from o2recon_core.fileio import write_bytes
from o2recon_core.views import ObjectViews

def refuse_to_start_over(work: Path) -> None:
    """Training from scratch where a checkpoint is would throw its training away (and leave the
    mesh made from it beside a new field): refused, naming the two ways on."""
    path = checkpoint_path(work)
    if path.is_file():
        raise ConfigError(f"{path}: this work folder is trained already; continue its training with --resume, "
                          "or start over with --force (which discards it)")


@dataclass
class TrainingParts:
    """What a checkpoint saves and a resume restores in place; with all of it, a resumed run
    continues bit for bit as if it had never stopped."""

    field: NeuSField
    optimizer: torch.optim.Optimizer
    rng: np.random.Generator
    generator: torch.Generator


def views_fingerprint(views: ObjectViews) -> dict[str, Any]:
    """Frame ids and a hash of what training reads from the frames (poses, colours, depth, both
    masks): cheap next to training, and different as soon as one mask pixel is."""
    h = hashlib.blake2b(digest_size=16)
    arrays = [views.poses, views.colors, views.depths, views.visible_masks, views.updated_masks]
    if views.inpainted_depths is not None:
        arrays.append(views.inpainted_depths)
    for a in arrays:
        a = np.asarray(a)
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(np.packbits(a).data if a.dtype == bool else np.ascontiguousarray(a).data)
    return {"frame_ids": [int(f) for f in views.frame_ids], "digest": h.hexdigest()}


def save_checkpoint(path: Path, parts: TrainingParts, iteration: int, config: Config, views: ObjectViews,
                    losses: dict[str, float] | None = None) -> Path:
    """Write the checkpoint atomically (an interrupted write leaves the previous one)."""
    state = {
        "iteration": iteration,
        "field": parts.field.state_dict(),
        "optimizer": parts.optimizer.state_dict(),
        "numpy_rng": parts.rng.bit_generator.state,
        "torch_generator": parts.generator.get_state(),
        "config": config_to_dict(config),
        "center": [float(c) for c in views.center],
        "scale": float(views.scale),
        "rotation": np.asarray(views.rotation, dtype=np.float64).tolist(),
        "views": views_fingerprint(views),
        "losses": dict(losses or {}),
    }
    buffer = io.BytesIO()  # torch's own file writer reports a full disk as a RuntimeError, not ENOSPC
    torch.save(state, buffer)
    write_bytes(path, buffer.getvalue())
    return Path(path)


def resume_checkpoint(path: Path, parts: TrainingParts, config: Config, views: ObjectViews,
                      device: torch.device | str = "cpu") -> int:
    """Restore `parts` from the checkpoint and return its iteration, after checking that it was
    trained with this run's network settings, on these views, in this normalisation."""
    state = load_checkpoint_state(path, device)
    problem = _resume_mismatch(path, state, config, views)
    if problem:
        raise ConfigError(f"{path}: cannot resume: {problem}; train in a fresh work folder or without --resume")
    parts.field.load_state_dict(state["field"])
    parts.optimizer.load_state_dict(state["optimizer"])
    parts.rng.bit_generator.state = state["numpy_rng"]
    parts.generator.set_state(state["torch_generator"])
    return int(state["iteration"])


def _resume_mismatch(path: Path, state: dict, config: Config, views: ObjectViews) -> str | None:
    """What differs between the checkpoint and this run (None: nothing that matters). Only the
    network settings count among the config: the schedule, losses and in-painting may change."""
    if _saved_config(path, state).field != config.field:
        return "the network settings differ from this run's (e.g. --no-cascade or field.* changed)"
    problem = views_mismatch(state, views)
    if problem:
        return problem
    center, scale = np.asarray(state["center"]), float(state["scale"])
    if not (np.allclose(center, views.center, rtol=0, atol=1e-6 * scale) and np.isclose(scale, views.scale, rtol=1e-6)):
        return (f"its normalisation (center {np.round(center, 4).tolist()}, scale {scale:.4f}) differs from "
                f"this run's ({np.round(views.center, 4).tolist()}, {views.scale:.4f}; e.g. fit_bounds changed)")
    if not np.allclose(_rotation(state), views.rotation, rtol=0, atol=1e-6):
        return ("its object frame's rotation differs from this run's (e.g. the scan's up was given with --up, "
                "or estimated before it was)")
    return None


def views_mismatch(state: dict, views: ObjectViews) -> str | None:
    """How `views` differ from the ones the checkpoint's field was trained on (None: the same
    frames and pixels). The normalisation is not compared: the field is used in its own."""
    saved = state.get("views")
    if saved is None:
        return "the checkpoint records no fingerprint of its views (an older version wrote it)"
    now = views_fingerprint(views)
    if saved["frame_ids"] != now["frame_ids"]:
        return f"it was trained on {_frames(saved['frame_ids'])}, this run has {_frames(now['frame_ids'])}"
    if saved["digest"] != now["digest"]:
        return ("the views' masks, depth, colours or poses differ from the ones it was trained on "
                "(e.g. in-painting was re-run)")
    return None


def _saved_config(path: Path, state: dict) -> Config:
    """The settings the checkpoint was trained with; those of an earlier version's settings tree
    (flat `extract_*`, `fusion_*` names) are a stale work folder, refused naming the way on."""
    try:
        return config_from_dict(state["config"])
    except ConfigError as exc:
        raise CheckpointError(f"{path}: stale: written by an earlier o2recon whose settings had other names "
                              f"({exc}); start this work folder over with --force (or remove it)") from exc


def _rotation(state: dict) -> np.ndarray:
    """The checkpoint's world -> normalised rotation (identity: written before it was recorded)."""
    return np.asarray(state.get("rotation", np.eye(3)), dtype=np.float64)


def _frames(ids: list[int]) -> str:
    return f"{len(ids)} frames ({', '.join(map(str, ids[:6]))}{', ...' if len(ids) > 6 else ''})"


#: What every checkpoint `save_checkpoint` writes holds (a torch file without them is someone else's).
_KEYS = ("iteration", "field", "optimizer", "numpy_rng", "torch_generator", "config", "center", "scale")


def load_checkpoint_state(path: Path, device: torch.device | str = "cpu") -> dict:
    """The checkpoint's content, read without running any code it might carry; a file that is
    not an o2recon checkpoint, or is truncated, is a `CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise O2ReconError(f"{path}: no checkpoint; run `o2recon train` (or `o2recon run`) for this work folder first")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only met a class or function: refused, not called
        raise CheckpointError(f"{path}: not a checkpoint o2recon wrote: it holds Python objects other than "
                              "tensors and plain data, and was not loaded (loading it could run code)") from exc
    except Exception as exc:  # truncated, or not a torch file at all
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint ({first_line})") from exc
    missing = [k for k in _KEYS if k not in state] if isinstance(state, dict) else list(_KEYS)
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint o2recon wrote (no {', '.join(missing)})")
    return state


@dataclass
class TrainedField:
    field: NeuSField
    config: Config
    iteration: int
    center: np.ndarray  # the normalisation the field was trained in: x_world = R^T x * scale + center
    scale: float
    rotation: np.ndarray  # R (3, 3): world -> normalised frame


def load_field(work: Path, device: torch.device | str = "cpu", views: ObjectViews | None = None) -> TrainedField:
    """The trained field of a work folder (eval mode) with its config, iteration and normalisation;
    with `views`, refused unless it was trained on them (the check a resume makes)."""
    path = checkpoint_path(work)
    state = load_checkpoint_state(path, device)
    problem = None if views is None else views_mismatch(state, views)
    if problem:
        raise ConfigError(f"{path}: not trained on these views: {problem}; extract in the work folder it was "
                          "trained in, or train on these views first (`o2recon train WORK --force`)")
    cfg = _saved_config(path, state)
    fld = cfg.field.build().to(device)
    fld.load_state_dict(state["field"])
    fld.eval()
    return TrainedField(fld, cfg, int(state["iteration"]), np.asarray(state["center"], dtype=np.float64),
                        float(state["scale"]), _rotation(state))
