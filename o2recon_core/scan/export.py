"""Reader for ScanNet export folders (what ScanNet's SensReader writes, plus unzipped labels).

    color/N.jpg (or .png)      depth/N.png (uint16, mm)      pose/N.txt (4x4 camera-to-world)
    intrinsic/intrinsic_color.txt, intrinsic/intrinsic_depth.txt (4x4)
    instance-filt/N.png, label-filt/N.png                   (optional: extrinsic_*.txt, must be identity)

Frames missing one of colour, depth, pose (or instance/label, when the scan has such images)
are skipped with a reason. Every frame's image sizes are read from the file headers at open: the
size most frames share (checked against the intrinsics) is the scan's, and a frame of another
size is skipped with its reason, so a stray image is reported rather than misregistering the rest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2recon_core.errors import ScanError
from o2recon_core.scan.calibration import (aspect_problem, common_size, intrinsics_from_matrix, no_usable_frames,
                                           require_identity_extrinsic, size_problem, sort_poses)
from o2recon_core.scan.images import decode_color, decode_depth, decode_index_image, image_file_size, read_bytes
from o2recon_core.scan.labels import label_names_for
from o2recon_core.scan.scene import Scene

COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")


def _numbered_files(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """Files named `<int><suffix>`; earlier suffixes win when a frame has several."""
    found: dict[int, Path] = {}
    if not folder.is_dir():
        return found
    rank = {s: i for i, s in enumerate(suffixes)}
    for p in folder.iterdir():
        suffix = p.suffix.lower()
        if suffix in rank and p.stem.isdigit():
            fid = int(p.stem)
            if fid not in found or rank[suffix] < rank[found[fid].suffix.lower()]:
                found[fid] = p
    return found


def read_matrix(path: Path) -> np.ndarray:
    """A whitespace-separated matrix text file (ScanNet poses and intrinsics)."""
    text = read_bytes(path).decode("utf-8", errors="replace")
    try:
        values = np.array([float(tok) for tok in text.split()], dtype=np.float64)
    except ValueError:
        raise ScanError(path, "not a matrix of numbers") from None
    n = int(round(np.sqrt(values.size)))
    if n * n != values.size or n not in (3, 4):
        raise ScanError(path, f"has {values.size} numbers, expected a 4x4 (or 3x3) matrix")
    return values.reshape(n, n)


class ExportSource:
    """Per-frame reads from an export folder; sizes are (width, height).

    Files are found by listing (so zero-padded names like `000120.jpg` work too); a frame whose
    file has gone since gets the conventional name in its error.
    """

    def __init__(self, root: Path, files: dict[str, dict[int, Path]], color_size: tuple[int, int],
                 depth_size: tuple[int, int], label_size: tuple[int, int]) -> None:
        self.root, self.files = root, files
        self.color_size, self.depth_size, self.label_size = color_size, depth_size, label_size
        self.has_labels = (root / "label-filt").is_dir()

    def _path(self, kind: str, folder: str, frame_id: int, suffix: str) -> Path:
        return self.files[kind].get(frame_id, self.root / folder / f"{frame_id}{suffix}")

    def read_color(self, frame_id: int) -> np.ndarray:
        path = self._path("color", "color", frame_id, ".jpg")
        return decode_color(read_bytes(path), self.color_size, path)

    def read_depth(self, frame_id: int) -> np.ndarray:
        path = self._path("depth", "depth", frame_id, ".png")
        return decode_depth(read_bytes(path), self.depth_size, path)

    def read_instance(self, frame_id: int) -> np.ndarray:
        if not (self.root / "instance-filt").is_dir():
            raise ScanError(self.root / "instance-filt", "missing; unzip ScanNet's <scene>_2d-instance-filt.zip here")
        path = self._path("instance", "instance-filt", frame_id, ".png")
        return decode_index_image(read_bytes(path), self.label_size, path, "instance")

    def read_label(self, frame_id: int) -> np.ndarray:
        """Label ids; a scan without `label-filt/` reads as unlabelled (0) everywhere."""
        if not self.has_labels:
            return np.zeros(self.label_size[::-1], dtype=np.int32)
        path = self._path("label", "label-filt", frame_id, ".png")
        return decode_index_image(read_bytes(path), self.label_size, path, "label")


KIND_NAMES = {"color": "colour", "depth": "depth", "instance": "instance", "label": "label"}


def _checked_sizes(root: Path, files: dict[str, dict[int, Path]], frame_ids: list[int], skipped: dict[int, str],
                   K_color: np.ndarray, K_depth: np.ndarray) -> dict[str, tuple[int, int]]:
    """Every frame's image sizes, from the file headers: the size most frames share per kind, checked
    against the intrinsics; frames that are unreadable or of another size go to `skipped`."""
    kinds = [k for k in KIND_NAMES if files[k] and (k != "label" or files["instance"])]
    found: dict[str, dict[int, tuple[int, int]]] = {k: {} for k in kinds}
    for fid in frame_ids:
        for kind in kinds:
            try:
                found[kind][fid] = image_file_size(files[kind][fid])
            except ScanError as exc:
                skipped[fid] = f"unreadable {KIND_NAMES[kind]} image ({exc.problem})"
    good = [fid for fid in frame_ids if fid not in skipped]
    if not good:
        return {}
    sizes = {k: common_size({fid: found[k][fid] for fid in good}, KIND_NAMES[k], root / k, skipped) for k in kinds}
    for kind, K in (("color", K_color), ("depth", K_depth)):
        problem = size_problem(K, sizes[kind])
        if problem:
            raise ScanError(root / "intrinsic" / f"intrinsic_{kind}.txt",
                            f"does not fit the {KIND_NAMES[kind]} images ({sizes[kind][0]}x{sizes[kind][1]}): {problem}")
    if "instance" in sizes:
        problem = aspect_problem(sizes["instance"], sizes["color"])
        if problem or sizes.get("label", sizes["instance"]) != sizes["instance"]:
            raise ScanError(root / "instance-filt", f"instance and label images: {problem or 'of different sizes'}")
    return sizes


def open_export(root: str | Path) -> Scene:
    root = Path(root)
    if not root.is_dir():
        raise ScanError(root, "not a folder")
    K_color = read_matrix(root / "intrinsic" / "intrinsic_color.txt")
    K_depth = read_matrix(root / "intrinsic" / "intrinsic_depth.txt")
    for which in ("color", "depth"):
        ext = root / "intrinsic" / f"extrinsic_{which}.txt"
        if ext.is_file():
            require_identity_extrinsic(read_matrix(ext), ext, which)

    files = {
        "color": _numbered_files(root / "color", COLOR_SUFFIXES),
        "depth": _numbered_files(root / "depth", (".png",)),
        "pose": _numbered_files(root / "pose", (".txt",)),
        "instance": _numbered_files(root / "instance-filt", (".png",)),
        "label": _numbered_files(root / "label-filt", (".png",)),
    }
    # every frame needs these; instance and label images only when the scan has them at all
    required = {"colour image": files["color"], "depth image": files["depth"], "pose": files["pose"]}
    for kind in ("instance", "label"):
        if files[kind]:
            required[f"{kind} image"] = files[kind]
    all_ids = set().union(*(f.keys() for f in required.values()))
    if not all_ids:
        raise ScanError(root, "no frames: expected color/N.jpg, depth/N.png and pose/N.txt")

    skipped: dict[int, str] = {}
    raw_poses: dict[int, np.ndarray] = {}
    for fid in sorted(all_ids):
        missing = [what for what, f in required.items() if fid not in f]
        if missing:
            skipped[fid] = "no " + " or ".join(missing)
            continue
        try:
            raw_poses[fid] = read_matrix(files["pose"][fid])
        except ScanError as exc:
            skipped[fid] = f"unreadable pose ({exc.problem})"
    frame_ids, poses = sort_poses(raw_poses, skipped)
    sizes = _checked_sizes(root, files, frame_ids, skipped, K_color, K_depth)
    frame_ids = [fid for fid in frame_ids if fid not in skipped]
    poses = {fid: poses[fid] for fid in frame_ids}
    if not frame_ids:
        raise no_usable_frames(root, skipped)

    source = ExportSource(root, files, sizes["color"], sizes["depth"], sizes.get("instance", sizes["color"]))
    return Scene(
        name=root.name, path=root, source=source,
        color_intrinsics=intrinsics_from_matrix(K_color, source.color_size, root / "intrinsic" / "intrinsic_color.txt"),
        depth_intrinsics=intrinsics_from_matrix(K_depth, source.depth_size, root / "intrinsic" / "intrinsic_depth.txt"),
        label_size=source.label_size, frame_ids=frame_ids, poses=poses,
        label_names=label_names_for(root), skipped=skipped,
    )
