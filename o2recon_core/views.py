"""`ObjectViews`: one object's training views, the hand-off between the pipeline's stages.

`objects.py` builds them from a scene (updated masks = visible masks, colours as captured), the
in-painting stage returns a copy with in-painted colours and updated masks, and the trainer
reads them. Everything lives on the depth camera's pixel grid. Normalisation maps world points
into the unit sphere of the object's canonical frame: ``x_norm = rotation @ (x_world - center) / scale``
(`rotation` turns the scan's up into +z and the object's dominant horizontal direction into +x,
so the field sees an object the same way however the scan's world is turned).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from o2recon_core.camera import Z_UP, Intrinsics
from o2recon_core.contract import VIEWS_JSON, VIEWS_NPZ
from o2recon_core.errors import O2ReconError
from o2recon_core.fileio import save_npz, write_json
from o2recon_core.scan.seen_through import SeenThrough


@dataclass
class ObjectViews:
    object_id: int
    label: str
    scene_path: str
    frame_ids: list[int]
    intrinsics: Intrinsics
    poses: np.ndarray  # (N, 4, 4) camera-to-world
    colors: np.ndarray  # (N, H, W, 3) uint8
    depths: np.ndarray  # (N, H, W) float32 metres, 0 = invalid
    visible_masks: np.ndarray  # (N, H, W) bool: the original, incomplete object mask
    updated_masks: np.ndarray  # (N, H, W) bool: after in-painting and refinement
    center: np.ndarray  # (3,)
    scale: float
    info: dict = field(default_factory=dict)  # provenance: stage, backend, settings
    #: (N, H, W) float32 metres, 0 = none: the in-painting stage's depth estimate for the pixels it
    #: added to the masks, kept only when its level-range depth fill was chosen (None otherwise).
    #: It only feeds the depth normal prior (the paper's normal estimator sees those pixels too);
    #: the depth loss stays on the sensor depth of the original masks.
    inpainted_depths: np.ndarray | None = None
    #: (3, 3) world -> canonical object frame (rows: the frame's x, y, z = up in world coordinates)
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    #: Every frame of the scan as free-space evidence (`scan/seen_through.py`), for extraction's
    #: carving; None in views saved before it existed (extraction then carves with the views only).
    seen_through: SeenThrough | None = None

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def up(self) -> np.ndarray:
        """The scan's up in world coordinates (`scan/up.py`); z where the views record none."""
        up = np.asarray(self.info.get("up", Z_UP), dtype=np.float64)
        return up / np.linalg.norm(up)

    @property
    def floor(self) -> float | None:
        """The scan's floor height along `up`, None when none was found."""
        floor = self.info.get("floor")
        return None if floor is None else float(floor)

    def to_normalized(self, points_world: np.ndarray) -> np.ndarray:
        return (np.asarray(points_world) - self.center) @ self.rotation.T / self.scale

    def to_world(self, points_norm: np.ndarray) -> np.ndarray:
        return np.asarray(points_norm) @ self.rotation * self.scale + self.center

    def to_canonical(self, points_world: np.ndarray) -> np.ndarray:
        """World points in the canonical frame in metres about `center` (the priors' frame: the
        normalised one before the scale)."""
        return (np.asarray(points_world, dtype=np.float64) - self.center) @ np.asarray(self.rotation).T

    def canonical_to_world(self, points_canonical: np.ndarray) -> np.ndarray:
        return np.asarray(points_canonical) @ np.asarray(self.rotation) + self.center

    def directions_to_normalized(self, directions_world: np.ndarray) -> np.ndarray:
        """World directions (rays, normals) in the normalised frame (rotation only)."""
        return np.asarray(directions_world) @ self.rotation.T

    def poses_normalized(self) -> np.ndarray:
        """Camera-to-world poses in the normalised frame (same OpenCV axes, rotated and scaled)."""
        out = np.array(self.poses, dtype=np.float64)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.to_normalized(out[:, :3, 3])
        return out

    def save(self, folder: str | Path) -> None:
        """views.npz, then views.json: the JSON goes first and comes back last, so that where it is,
        both files are one complete save (`saved_in`), even after a kill in the middle."""
        folder = Path(folder)
        (folder / VIEWS_JSON).unlink(missing_ok=True)
        extra = {} if self.inpainted_depths is None else {"inpainted_depths": self.inpainted_depths}
        if self.seen_through is not None:
            extra.update(self.seen_through.to_arrays())
        save_npz(folder / VIEWS_NPZ, poses=self.poses, colors=self.colors, depths=self.depths,
                 visible_masks=self.visible_masks, updated_masks=self.updated_masks, **extra)
        meta = {
            "object_id": self.object_id, "label": self.label, "scene_path": self.scene_path,
            "frame_ids": [int(f) for f in self.frame_ids], "intrinsics": asdict(self.intrinsics),
            "center": [float(c) for c in self.center], "scale": float(self.scale),
            "rotation": np.asarray(self.rotation, dtype=np.float64).tolist(), "info": self.info,
        }
        if self.seen_through is not None:
            meta["seen_through"] = self.seen_through.to_json()
        write_json(folder / VIEWS_JSON, meta)

    @staticmethod
    def saved_in(folder: str | Path) -> bool:
        """Whether `folder` holds a complete save (see `save`)."""
        return (Path(folder) / VIEWS_JSON).is_file() and (Path(folder) / VIEWS_NPZ).is_file()

    @classmethod
    def load(cls, folder: str | Path) -> "ObjectViews":
        folder = Path(folder)
        meta_path, npz_path = folder / VIEWS_JSON, folder / VIEWS_NPZ
        for p in (meta_path, npz_path):
            if not p.is_file():
                raise O2ReconError(f"{p}: missing; run `o2recon inpaint` (or `o2recon run`) for this work folder first")
        meta, arrays = _read_json(meta_path), _read_npz(npz_path)
        for where, found, keys in ((meta_path, meta, META_KEYS), (npz_path, arrays, ARRAY_KEYS)):
            missing = [k for k in keys if k not in found]
            if missing:
                raise O2ReconError(f"{where}: missing {', '.join(map(repr, missing))}; {REDO}")
        try:
            return cls(object_id=int(meta["object_id"]), label=meta["label"], scene_path=meta["scene_path"],
                       frame_ids=[int(f) for f in meta["frame_ids"]], intrinsics=Intrinsics(**meta["intrinsics"]),
                       poses=arrays["poses"], colors=arrays["colors"], depths=arrays["depths"],
                       visible_masks=arrays["visible_masks"].astype(bool),
                       updated_masks=arrays["updated_masks"].astype(bool),
                       center=np.asarray(meta["center"], dtype=np.float64), scale=float(meta["scale"]),
                       info=meta.get("info", {}), inpainted_depths=arrays.get("inpainted_depths"),
                       rotation=np.asarray(meta.get("rotation", np.eye(3)), dtype=np.float64),
                       seen_through=SeenThrough.from_saved(meta["seen_through"], arrays) if "seen_through" in meta else None)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise O2ReconError(f"{folder}: malformed object views ({type(exc).__name__}: {exc}); {REDO}") from exc


#: What every saved `views.json` and `views.npz` holds (`ObjectViews.save`).
META_KEYS = ("object_id", "label", "scene_path", "frame_ids", "intrinsics", "center", "scale")
ARRAY_KEYS = ("poses", "colors", "depths", "visible_masks", "updated_masks")
REDO = "run `o2recon inpaint` (or `o2recon run` without --resume) for this work folder again"


def _read_json(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise O2ReconError(f"{path}: unreadable ({exc}); {REDO}") from exc
    if not isinstance(meta, dict):
        raise O2ReconError(f"{path}: not a JSON object; {REDO}")
    return meta


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array, read now: a truncated file fails here, naming itself, not in a later stage."""
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise O2ReconError(f"{path}: unreadable, truncated or corrupt ({type(exc).__name__}: {exc}); {REDO}") from exc
