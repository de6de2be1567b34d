"""Atomic writes: a crash or a cancel never leaves a half-written result behind.

Every file the pipeline produces goes through these helpers: the data is written next to its
destination under a temporary name and renamed into place, which is atomic on POSIX and Windows.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import struct
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from PIL import Image


#: Temporary files are named `.<name>.<random>.tmp<suffix>` (the add-on's sketch saves too).
_TEMP_MARK = ".tmp"


def is_temporary(path: str | Path) -> bool:
    """Whether `path` is the temporary file of an atomic write (left over if it was interrupted):
    readers of a folder skip these instead of taking them for data."""
    name = Path(path).name
    return name.startswith(".") and _TEMP_MARK in name


def destination_of(path: str | Path) -> Path:
    """The file an atomic write's temporary `path` was to become (`path` itself for any other):
    what an error during the write should name."""
    path = Path(path)
    match = re.fullmatch(r"\.(.+)\.[^.]+" + re.escape(_TEMP_MARK) + r"(\.[^.]*)?", path.name)
    return path.with_name(match.group(1)) if match else path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    An OSError without a file name (a full disk fails `write()` with none) gets `path`'s, so the
    one-line error the CLI makes of it says which file could not be written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TEMP_MARK + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def replace_folder(new: str | Path, final: str | Path) -> None:
    """Move the folder `new` onto `final`, replacing it, so that a crash at any moment leaves one
    complete set: the old `final` waits beside it as `.<name>.old` until `new` is in place (and
    an interrupted replacement is undone by the next call)."""
    new, final = Path(new), Path(final)
    old = final.with_name(f".{final.name}.old")
    if old.exists() and not final.exists():  # interrupted between the two renames
        os.replace(old, final)
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(new, final)
    shutil.rmtree(old, ignore_errors=True)


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


#: zlib level of PNGs and .npz archives: the fastest. Per-frame images and view stacks are written
#: in hot loops; level 1 is 2-4x faster than the default 6 for files ~10% larger, and the decoded
#: data is the same.
ZLIB_LEVEL = 1
_PNG_COLOUR_TYPES = {2: 4, 3: 2, 4: 6}  # channels -> PNG colour type (grey+alpha, RGB, RGBA)


def _png_chunk(tag: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))


def _png(arr: np.ndarray) -> bytes:
    """A PNG of an (H, W) grey or (H, W, C) grey+alpha, RGB or RGBA image, 8- or 16-bit, rows
    unfiltered, at `ZLIB_LEVEL`.

    Pillow tries all five PNG row filters on every row, which costs more than the compression:
    unfiltered, label images, masks and depth maps are 2-3x faster to write and no larger, and
    colour images 1.5-3x faster for files ~20% larger.
    """
    h, w = arr.shape[:2]
    rows = np.empty((h, 1 + arr[0].nbytes), np.uint8)  # each row: filter type 0, then big-endian samples
    rows[:, 0] = 0
    rows[:, 1:] = arr.astype(arr.dtype.newbyteorder(">"), copy=False).view(np.uint8).reshape(h, -1)
    colour_type = 0 if arr.ndim == 2 else _PNG_COLOUR_TYPES[arr.shape[2]]
    header = struct.pack(">IIBBBBB", w, h, 8 * arr.itemsize, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) +
            _png_chunk(b"IDAT", zlib.compress(rows, ZLIB_LEVEL)) + _png_chunk(b"IEND", b""))


def write_image(path: str | Path, array: np.ndarray) -> None:
    """Write a PNG (or JPEG by suffix): uint8 grey/RGB, uint16 grey (depth in mm), or bool masks."""
    arr = np.asarray(array)
    if arr.dtype == bool:
        arr = arr.view(np.uint8) * np.uint8(255)
    if arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"{path}: images are written from uint8 or uint16 arrays, not {arr.dtype}")
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        with atomic_path(path) as tmp:
            Image.fromarray(arr).save(tmp, format="JPEG", quality=95)
    elif arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in _PNG_COLOUR_TYPES):
        write_bytes(path, _png(arr))
    else:
        raise ValueError(f"{path}: PNGs are written from (H, W) or (H, W, 2/3/4) arrays, not {arr.shape}")


def save_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """`np.savez_compressed`'s format (`np.load` reads it) at `ZLIB_LEVEL`, which numpy does not expose."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=ZLIB_LEVEL) as zf:
        for name, array in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(array), allow_pickle=False)
