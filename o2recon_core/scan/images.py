"""Decoding and checking the images of a scan, shared by the folder and the .sens readers.

Every decoder takes the bytes plus a `where` (the file or archive member they came from) so a
bad image gives a `ScanError` that names it and says what was expected and what was found.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from o2recon_core.errors import ScanError


def read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ScanError(path, "missing") from None
    except OSError as exc:
        raise ScanError(path, f"unreadable ({exc.strerror or exc})") from None


def image_size(data: bytes, where: str | Path) -> tuple[int, int]:
    """(width, height) from an image header, without decoding the pixels."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            return int(im.width), int(im.height)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ScanError(where, f"not a readable image ({exc})") from None


def image_file_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, reading only its header (every frame's is checked at open)."""
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise ScanError(path, "missing") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ScanError(path, f"not a readable image ({exc})") from None


def _decode(data: bytes, where: str | Path) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise ScanError(where, "not a readable image (empty or corrupt)")
    return arr


def _check_size(arr: np.ndarray, size: tuple[int, int], where: str | Path, what: str) -> None:
    h, w = arr.shape[:2]
    if (w, h) != tuple(size):
        raise ScanError(where, f"{what} image is {w}x{h}, expected {size[0]}x{size[1]} like the scan's other {what} images")


def decode_color(data: bytes, size: tuple[int, int], where: str | Path) -> np.ndarray:
    """JPEG/PNG bytes to (H, W, 3) uint8 RGB of the expected (width, height)."""
    arr = _decode(data, where)
    if arr.dtype == np.uint16:  # 16-bit colour PNG: keep the high byte
        arr = (arr >> 8).astype(np.uint8)
    if arr.dtype != np.uint8:
        raise ScanError(where, f"colour image has dtype {arr.dtype}, expected 8-bit")
    if arr.ndim == 2:
        arr = cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB)
    elif arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    else:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    _check_size(arr, size, where, "colour")
    return arr


def check_depth(arr: np.ndarray, size: tuple[int, int], where: str | Path) -> np.ndarray:
    """Depth must be single-channel uint16 (raw sensor units, 0 = invalid) of the expected size."""
    if arr.ndim != 2 or arr.dtype != np.uint16:
        found = f"{arr.dtype} with {1 if arr.ndim == 2 else arr.shape[2]} channel(s)"
        raise ScanError(where, f"depth image is {found}, expected single-channel uint16 (millimetres)")
    _check_size(arr, size, where, "depth")
    return arr


def decode_depth(data: bytes, size: tuple[int, int], where: str | Path) -> np.ndarray:
    return check_depth(_decode(data, where), size, where)


def decode_index_image(data: bytes, size: tuple[int, int], where: str | Path, what: str) -> np.ndarray:
    """Instance or label PNG (8 or 16 bit, one channel) to an int32 id image."""
    arr = _decode(data, where)
    if arr.ndim != 2 or arr.dtype not in (np.uint8, np.uint16):
        found = f"{arr.dtype} with {1 if arr.ndim == 2 else arr.shape[2]} channels"
        raise ScanError(where, f"{what} image is {found}, expected a single-channel 8- or 16-bit id image")
    _check_size(arr, size, where, what)
    return arr.astype(np.int32)
