"""Writes a generated scene in the ScanNet export layout, plus its ground truth under `gt/`.

Layout (frame N without zero padding, as ScanNet's SensReader writes it):
  color/N.jpg  depth/N.png (uint16 mm)  pose/N.txt  instance-filt/N.png (uint8)
  label-filt/N.png (uint16 label ids)  intrinsic/{intrinsic,extrinsic}_{color,depth}.txt
  scannetv2-labels.combined.tsv  scene_meta.json
  gt/complete/<id>.ply  gt/visible/<id>.ply  gt/amodal/<id>/<N>.png (uint8 0/255)
Every file goes through `fileio` (atomic writes).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import trimesh

from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ConfigError
from o2recon_core.fileio import atomic_path, write_image, write_json, write_text
from o2recon_core.synth.labels import labels_tsv

META = "scene_meta.json"
LABELS_TSV = "scannetv2-labels.combined.tsv"
_OWNED = ("color", "depth", "pose", "instance-filt", "label-filt", "intrinsic", "gt")


def _matrix_text(M: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.9g}" for v in row) for row in M) + "\n"


def _k4(K: Intrinsics) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = K.matrix
    return M


class SceneWriter:
    def __init__(self, out: Path, prepare: bool = True) -> None:
        """`prepare=False`: write into a folder another writer prepared (a frame worker)."""
        self.out = Path(out)
        if prepare:
            self._prepare()

    def _prepare(self) -> None:
        """Refuse a non-empty folder that is not an earlier generated scene; clear an earlier one."""
        if self.out.exists() and any(self.out.iterdir()):
            if not (self.out / META).is_file():
                raise ConfigError(f"{self.out}: folder is not empty and holds no generated scene; "
                                  "choose a new or empty folder")
            for name in _OWNED:
                if (self.out / name).is_dir():
                    shutil.rmtree(self.out / name)
        self.out.mkdir(parents=True, exist_ok=True)

    def intrinsics(self, color: Intrinsics, depth: Intrinsics) -> None:
        d = self.out / "intrinsic"
        write_text(d / "intrinsic_color.txt", _matrix_text(_k4(color)))
        write_text(d / "intrinsic_depth.txt", _matrix_text(_k4(depth)))
        write_text(d / "extrinsic_color.txt", _matrix_text(np.eye(4)))
        write_text(d / "extrinsic_depth.txt", _matrix_text(np.eye(4)))

    def labels(self) -> None:
        write_text(self.out / LABELS_TSV, labels_tsv())

    def frame(self, frame_id: int, color: np.ndarray, depth_mm: np.ndarray, pose: np.ndarray,
              instance: np.ndarray, label: np.ndarray) -> None:
        write_image(self.out / "color" / f"{frame_id}.jpg", color)
        write_image(self.out / "depth" / f"{frame_id}.png", depth_mm.astype(np.uint16))
        write_text(self.out / "pose" / f"{frame_id}.txt", _matrix_text(pose))
        write_image(self.out / "instance-filt" / f"{frame_id}.png", instance.astype(np.uint8))
        write_image(self.out / "label-filt" / f"{frame_id}.png", label.astype(np.uint16))

    def amodal(self, obj_id: int, frame_id: int, mask: np.ndarray) -> None:
        write_image(self.out / "gt" / "amodal" / str(obj_id) / f"{frame_id}.png", mask.astype(bool))

    def mesh(self, kind: str, obj_id: int, mesh: trimesh.Trimesh) -> Path:
        path = self.out / "gt" / kind / f"{obj_id}.ply"
        with atomic_path(path) as tmp:
            mesh.export(tmp, file_type="ply")
        return path

    def meta(self, meta: dict) -> None:
        write_json(self.out / META, meta)
