"""Reader (and writer) for ScanNet's raw `.sens` files (SensorData version 4), labels from the zips.

Layout, all little-endian: uint32 version (4); uint64 name length, name bytes; four 4x4 float32
matrices (colour intrinsic, colour extrinsic, depth intrinsic, depth extrinsic); int32 colour
compression (2 = JPEG, 1 = PNG, 0 = raw RGB); int32 depth compression (1 = zlib uint16, 0 = raw
uint16); uint32 colour width, height, depth width, height; float32 depth shift (raw units per
metre); uint64 frame count. Each frame: 4x4 float32 camera-to-world, uint64 colour and depth
time stamps, uint64 colour and depth byte counts, then the colour and depth bytes.

The file is indexed once (poses and byte offsets); images are read on demand, so opening a
multi-gigabyte scan takes a second or two. Instance and label images are read straight from
`<scene>_2d-instance-filt.zip` and `<scene>_2d-label-filt.zip` beside it, without unpacking.
"""

from __future__ import annotations

import struct
import threading
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterable

import cv2
import numpy as np

from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ScanError
from o2recon_core.fileio import atomic_path
from o2recon_core.scan.calibration import (aspect_problem, common_size, intrinsics_from_matrix, no_usable_frames,
                                           require_identity_extrinsic, size_problem, sort_poses)
from o2recon_core.scan.images import check_depth, decode_color, decode_index_image, image_size
from o2recon_core.scan.labels import label_names_for
from o2recon_core.scan.scene import Scene

SENS_VERSION = 4
COLOR_RAW, COLOR_PNG, COLOR_JPEG = 0, 1, 2
DEPTH_RAW, DEPTH_ZLIB = 0, 1
_COLOR_NAMES = {COLOR_RAW: "raw", COLOR_PNG: "png", COLOR_JPEG: "jpeg"}
_DEPTH_NAMES = {DEPTH_RAW: "raw_ushort", DEPTH_ZLIB: "zlib_ushort"}
_FRAME_HEADER = struct.Struct("<16f4Q")
_MATRICES = struct.Struct("<64f")
_FORMATS = struct.Struct("<2i4IfQ")
_IMAGE_HEADER_BYTES = 4096  # enough for a PNG's size (its IHDR chunk comes first)


@dataclass(frozen=True)
class SensHeader:
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_size: tuple[int, int]  # (width, height)
    depth_size: tuple[int, int]
    depth_shift: float
    num_frames: int


@dataclass(frozen=True)
class _FrameEntry:
    pose: np.ndarray
    color_offset: int
    color_bytes: int
    depth_offset: int
    depth_bytes: int


def _read_exact(fh: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = fh.read(n)
    if len(data) != n:
        raise ScanError(path, f"truncated: the file ends inside {what}")
    return data


def read_header(fh: BinaryIO, path: Path) -> SensHeader:
    (version,) = struct.unpack("<I", _read_exact(fh, 4, path, "the header"))
    if version != SENS_VERSION:
        raise ScanError(path, f"SensorData version {version}, only version {SENS_VERSION} is supported")
    (name_len,) = struct.unpack("<Q", _read_exact(fh, 8, path, "the header"))
    if name_len > 4096:
        raise ScanError(path, f"sensor name of {name_len} bytes: not a ScanNet .sens file")
    name = _read_exact(fh, name_len, path, "the header").decode("utf-8", errors="replace")
    mats = np.asarray(_MATRICES.unpack(_read_exact(fh, _MATRICES.size, path, "the header")),
                      dtype=np.float64).reshape(4, 4, 4)
    cc, dc, cw, ch, dw, dh, shift, n = _FORMATS.unpack(_read_exact(fh, _FORMATS.size, path, "the header"))
    if cc not in _COLOR_NAMES:
        raise ScanError(path, f"colour compression type {cc} is unsupported (raw, png and jpeg are)")
    if dc not in _DEPTH_NAMES:
        raise ScanError(path, f"depth compression type {dc} is unsupported (raw_ushort and zlib_ushort are)")
    if not shift > 0:
        raise ScanError(path, f"depth shift {shift} is not positive")
    return SensHeader(name, mats[0], mats[1], mats[2], mats[3], cc, dc, (cw, ch), (dw, dh), float(shift), n)


def _index_frames(fh: BinaryIO, path: Path, header: SensHeader) -> list[_FrameEntry]:
    """Poses and byte ranges of every frame, seeking past the image data."""
    size = path.stat().st_size
    pos = fh.tell()
    entries = []
    for i in range(header.num_frames):
        if pos + _FRAME_HEADER.size > size:
            raise ScanError(path, f"truncated: the file ({size} bytes) ends inside the header of frame {i} "
                                  f"of {header.num_frames}")
        fh.seek(pos)
        values = _FRAME_HEADER.unpack(fh.read(_FRAME_HEADER.size))
        color_bytes, depth_bytes = values[18], values[19]
        color_offset = pos + _FRAME_HEADER.size
        pos = color_offset + color_bytes + depth_bytes
        if pos > size:
            raise ScanError(path, f"truncated: frame {i} of {header.num_frames} ends at byte {pos}, past the end "
                                  f"of the file ({size} bytes)")
        entries.append(_FrameEntry(np.asarray(values[:16], dtype=np.float64).reshape(4, 4), color_offset,
                                   color_bytes, color_offset + color_bytes, depth_bytes))
    return entries


class _LabelZip:
    """Lazily opened `<scene>_2d-<kind>-filt.zip` with members `<kind>-filt/N.png`."""

    def __init__(self, path: Path, kind: str) -> None:
        self.path, self.kind = path, kind
        self._zip: zipfile.ZipFile | None = None
        self._lock = threading.Lock()  # frames are read from worker threads

    def exists(self) -> bool:
        return self.path.is_file()

    def _open(self) -> zipfile.ZipFile:
        with self._lock:
            if self._zip is None:
                if not self.path.is_file():
                    raise ScanError(self.path, f"missing; ScanNet's 2d-{self.kind}-filt zip is needed beside the .sens")
                try:
                    self._zip = zipfile.ZipFile(self.path)
                except (zipfile.BadZipFile, OSError) as exc:
                    raise ScanError(self.path, f"not a readable zip ({exc})") from None
            return self._zip

    def member(self, frame_id: int) -> str:
        return f"{self.kind}-filt/{frame_id}.png"

    def frame_ids(self) -> set[int]:
        prefix = f"{self.kind}-filt/"
        stems = (n[len(prefix):-4] for n in self._open().namelist() if n.startswith(prefix) and n.endswith(".png"))
        return {int(s) for s in stems if s.isdigit()}

    def image_size(self, frame_id: int) -> tuple[int, int]:
        """(width, height) of a member image from its first bytes (no need to inflate all of it)."""
        where = self.path / self.member(frame_id)
        try:
            with self._open().open(self.member(frame_id)) as fh:
                return image_size(fh.read(_IMAGE_HEADER_BYTES), where)
        except KeyError:
            raise ScanError(where, "missing from the zip") from None
        except (zipfile.BadZipFile, OSError, zlib.error) as exc:
            raise ScanError(where, f"unreadable ({exc})") from None

    def read(self, frame_id: int) -> tuple[bytes, Path]:
        name = self.member(frame_id)
        where = self.path / name
        try:
            return self._open().read(name), where
        except KeyError:
            raise ScanError(where, "missing from the zip") from None
        except (zipfile.BadZipFile, OSError, zlib.error) as exc:
            raise ScanError(where, f"unreadable ({exc})") from None


class SensSource:
    """Per-frame reads from a .sens file and its label zips; frame ids are the frame indices."""

    def __init__(self, path: Path, header: SensHeader, frames: list[_FrameEntry], label_size: tuple[int, int],
                 instances: _LabelZip, labels: _LabelZip) -> None:
        self.path, self.header, self.frames = path, header, frames
        self.label_size = label_size
        self.instances, self.labels = instances, labels

    def _bytes(self, offset: int, count: int) -> bytes:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(offset)
                data = fh.read(count)
        except OSError as exc:
            raise ScanError(self.path, f"unreadable ({exc.strerror or exc})") from None
        if len(data) != count:
            raise ScanError(self.path, "truncated: the file became shorter after it was opened")
        return data

    def _entry(self, frame_id: int) -> _FrameEntry:
        if not 0 <= frame_id < len(self.frames):
            raise ScanError(self.path, f"has no frame {frame_id} (it has {len(self.frames)})")
        return self.frames[frame_id]

    def read_color(self, frame_id: int) -> np.ndarray:
        e = self._entry(frame_id)
        data = self._bytes(e.color_offset, e.color_bytes)
        where = Path(f"{self.path}#frame{frame_id}.color")
        w, h = self.header.color_size
        if self.header.color_compression == COLOR_RAW:
            if len(data) != w * h * 3:
                raise ScanError(where, f"raw colour has {len(data)} bytes, expected {w * h * 3} for {w}x{h} RGB")
            return np.frombuffer(data, np.uint8).reshape(h, w, 3).copy()
        return decode_color(data, (w, h), where)

    def read_depth(self, frame_id: int) -> np.ndarray:
        e = self._entry(frame_id)
        data = self._bytes(e.depth_offset, e.depth_bytes)
        where = Path(f"{self.path}#frame{frame_id}.depth")
        w, h = self.header.depth_size
        if self.header.depth_compression == DEPTH_ZLIB:
            try:
                data = zlib.decompress(data)
            except zlib.error as exc:
                raise ScanError(where, f"corrupt zlib depth ({exc})") from None
        if len(data) != w * h * 2:
            raise ScanError(where, f"depth has {len(data)} bytes, expected {w * h * 2} for {w}x{h} uint16")
        return check_depth(np.frombuffer(data, "<u2").reshape(h, w).astype(np.uint16), (w, h), where)

    def read_instance(self, frame_id: int) -> np.ndarray:
        data, where = self.instances.read(frame_id)
        return decode_index_image(data, self.label_size, where, "instance")

    def read_label(self, frame_id: int) -> np.ndarray:
        """Label ids; without the label zip every pixel reads as unlabelled (0)."""
        if not self.labels.exists():
            return np.zeros(self.label_size[::-1], dtype=np.int32)
        data, where = self.labels.read(frame_id)
        return decode_index_image(data, self.label_size, where, "label")


def _label_size(instances: _LabelZip, frame_ids: list[int], skipped: dict[int, str],
                color_size: tuple[int, int]) -> tuple[int, int]:
    """The size most instance images share; unreadable ones and those of another size go to `skipped`."""
    sizes: dict[int, tuple[int, int]] = {}
    for fid in frame_ids:
        try:
            sizes[fid] = instances.image_size(fid)
        except ScanError as exc:
            skipped[fid] = f"unreadable instance image ({exc.problem})"
    if not sizes:
        return color_size
    size = common_size(sizes, "instance", instances.path, skipped)
    problem = aspect_problem(size, color_size)
    if problem:
        raise ScanError(instances.path, f"instance images: {problem}")
    return size


def label_zip_paths(sens_path: Path) -> tuple[Path, Path]:
    stem = sens_path.stem
    return (sens_path.with_name(f"{stem}_2d-instance-filt.zip"), sens_path.with_name(f"{stem}_2d-label-filt.zip"))


def open_sens(path: str | Path) -> Scene:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            header = read_header(fh, path)
            entries = _index_frames(fh, path, header)
    except FileNotFoundError:
        raise ScanError(path, "missing") from None
    except OSError as exc:
        raise ScanError(path, f"unreadable ({exc.strerror or exc})") from None
    require_identity_extrinsic(header.extrinsic_color, path, "colour")
    require_identity_extrinsic(header.extrinsic_depth, path, "depth")
    if not entries:
        raise ScanError(path, "no frames")

    instance_zip, label_zip = (_LabelZip(p, k) for p, k in zip(label_zip_paths(path), ("instance", "label")))
    skipped: dict[int, str] = {}
    # frames need an instance (label) image when the scan has the zip at all
    members = {f"{z.kind} image": z.frame_ids() for z in (instance_zip, label_zip) if z.exists()}
    with_instances = members.get("instance image")
    poses = {}
    for fid, e in enumerate(entries):
        missing = [what for what, ids in members.items() if fid not in ids]
        if missing:
            skipped[fid] = "no " + " or ".join(missing)
        else:
            poses[fid] = e.pose
    frame_ids, poses = sort_poses(poses, skipped)
    if not frame_ids:
        raise no_usable_frames(path, skipped)

    for which, K, size in (("colour", header.intrinsic_color, header.color_size),
                           ("depth", header.intrinsic_depth, header.depth_size)):
        problem = size_problem(K, size)
        if problem:
            raise ScanError(path, f"the header's {which} size {size[0]}x{size[1]} does not fit its intrinsics: {problem}")
    label_size = header.color_size
    if with_instances is not None:
        label_size = _label_size(instance_zip, frame_ids, skipped, header.color_size)
        frame_ids = [fid for fid in frame_ids if fid not in skipped]
        poses = {fid: poses[fid] for fid in frame_ids}
        if not frame_ids:
            raise no_usable_frames(path, skipped)
    source = SensSource(path, header, entries, label_size, instance_zip, label_zip)
    return Scene(
        name=path.stem, path=path, source=source,
        color_intrinsics=intrinsics_from_matrix(header.intrinsic_color, header.color_size, path),
        depth_intrinsics=intrinsics_from_matrix(header.intrinsic_depth, header.depth_size, path),
        label_size=label_size, frame_ids=frame_ids, poses=poses,
        label_names=label_names_for(path.parent), skipped=skipped, depth_scale=header.depth_shift,
    )


def _matrix4(K: Intrinsics) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = K.matrix
    return M


def write_sens(path: str | Path, color_intrinsics: Intrinsics, depth_intrinsics: Intrinsics,
               frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], depth_shift: float = 1000.0,
               sensor_name: str = "o2recon", jpeg_quality: int = 95) -> int:
    """Write a version-4 .sens (JPEG colour, zlib depth) from (RGB uint8, depth uint16, pose) frames.

    Frames are streamed (any iterable), so converting a long sequence needs little memory; the
    frame count is patched into the header at the end. Returns the number of frames written.
    """
    path = Path(path)
    cw, ch, dw, dh = color_intrinsics.width, color_intrinsics.height, depth_intrinsics.width, depth_intrinsics.height
    name = sensor_name.encode("utf-8")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        mats = np.stack([_matrix4(color_intrinsics), np.eye(4), _matrix4(depth_intrinsics), np.eye(4)])
        fh.write(_MATRICES.pack(*mats.astype(np.float32).ravel()))
        count_at = fh.tell() + _FORMATS.size - 8
        fh.write(_FORMATS.pack(COLOR_JPEG, DEPTH_ZLIB, cw, ch, dw, dh, depth_shift, 0))
        count = 0
        for i, (color, depth, pose) in enumerate(frames):
            if color.shape != (ch, cw, 3) or color.dtype != np.uint8:
                raise ValueError(f"frame {i}: colour must be ({ch}, {cw}, 3) uint8, got {color.shape} {color.dtype}")
            if depth.shape != (dh, dw) or depth.dtype != np.uint16:
                raise ValueError(f"frame {i}: depth must be ({dh}, {dw}) uint16, got {depth.shape} {depth.dtype}")
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise ValueError(f"frame {i}: JPEG encoding failed")
            z = zlib.compress(depth.astype("<u2").tobytes())
            pose32 = np.asarray(pose, dtype=np.float32).ravel()
            fh.write(_FRAME_HEADER.pack(*pose32, 0, 0, len(jpg), len(z)))
            fh.write(jpg.tobytes())
            fh.write(z)
            count += 1
        fh.seek(count_at)
        fh.write(struct.pack("<Q", count))
    return count
