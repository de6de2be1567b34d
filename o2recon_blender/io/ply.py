"""A small PLY reader (numpy only): vertices, optional vertex colours, other vertex properties, triangle faces.

Blender's process should not need trimesh or torch to place a result, and the core writes
plain PLY (binary little-endian or ASCII). Faces with other than three corners are fanned
into triangles. Scalar vertex properties besides position and colour, such as a completed
mesh's `observed` and `confidence` (docs/meshes.md), come back by name in `vertex_properties`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class PlyError(ValueError):
    """The file is not a PLY this reader understands; the message names the file."""


@dataclass
class PlyMesh:
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (F, 3) int64
    colors: np.ndarray | None  # (N, 4) float32 in [0, 1], or None
    #: every other scalar vertex property by name, (N,) in its stored type (e.g. observed: uint8)
    vertex_properties: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str, str | None]]  # (name, value type, list-count type or None)


def _parse_header(fh, path: Path) -> tuple[str, list[_Element]]:
    if fh.readline().strip() != b"ply":
        raise PlyError(f"{path}: not a PLY file")
    fmt, elements = "", []
    while True:
        line = fh.readline()
        if not line:
            raise PlyError(f"{path}: header has no end_header")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if words[1] == "list":
                elements[-1].props.append((words[4], _TYPES[words[3]], _TYPES[words[2]]))
            else:
                elements[-1].props.append((words[2], _TYPES[words[1]], None))
        elif words[0] == "end_header":
            return fmt, elements


def _columns(rows: dict[str, list], element: _Element) -> dict[str, np.ndarray | list]:
    """Scalar properties as arrays of their declared type; list properties stay lists of arrays."""
    return {n: (rows[n] if ctype else np.array(rows[n], dtype=vtype)) for n, vtype, ctype in element.props}


def _read_binary(fh, element: _Element, endian: str) -> dict[str, np.ndarray]:
    if all(p[2] is None for p in element.props):
        dtype = np.dtype([(n, endian + t) for n, t, _ in element.props])
        data = np.frombuffer(fh.read(dtype.itemsize * element.count), dtype=dtype, count=element.count)
        return {n: data[n] for n, _, _ in element.props}
    if len(element.props) == 1:  # the usual face element: one list property
        name, vtype, ctype = element.props[0]
        start = fh.tell()
        first = np.frombuffer(fh.read(np.dtype(ctype).itemsize), dtype=endian + ctype)[0] if element.count else 0
        fh.seek(start)
        dtype = np.dtype([("n", endian + ctype), ("v", endian + vtype, (int(first),))])
        data = np.frombuffer(fh.read(dtype.itemsize * element.count), dtype=dtype, count=element.count)
        if element.count and np.all(data["n"] == first):
            return {name: data["v"]}
        fh.seek(start)
    rows: dict[str, list] = {n: [] for n, _, _ in element.props}  # mixed or ragged: read row by row
    for _ in range(element.count):
        for name, vtype, ctype in element.props:
            if ctype is None:
                rows[name].append(np.frombuffer(fh.read(np.dtype(vtype).itemsize), endian + vtype)[0])
            else:
                n = int(np.frombuffer(fh.read(np.dtype(ctype).itemsize), endian + ctype)[0])
                rows[name].append(np.frombuffer(fh.read(np.dtype(vtype).itemsize * n), endian + vtype))
    return _columns(rows, element)


def _read_ascii(fh, element: _Element) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {n: [] for n, _, _ in element.props}
    for _ in range(element.count):
        values = fh.readline().split()
        i = 0
        for name, vtype, ctype in element.props:
            if ctype is None:
                rows[name].append(float(values[i]) if vtype[0] == "f" else int(values[i]))
                i += 1
            else:
                n = int(values[i])
                rows[name].append(np.array([int(v) for v in values[i + 1:i + 1 + n]]))
                i += 1 + n
    return _columns(rows, element)


def _triangles(faces: np.ndarray | list) -> np.ndarray:
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        polys = faces
        if polys.shape[1] == 3:
            return polys.astype(np.int64)
        faces = list(polys)
    tris = [np.stack([np.full(len(f) - 2, f[0]), f[1:-1], f[2:]], axis=1) for f in faces if len(f) >= 3]
    return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


def read_ply(path: str | Path) -> PlyMesh:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            fmt, elements = _parse_header(fh, path)
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PlyError(f"{path}: unsupported PLY format {fmt!r}")
            endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt, "")
            data = {e.name: (_read_ascii(fh, e) if fmt == "ascii" else _read_binary(fh, e, endian))
                    for e in elements}
    except (OSError, KeyError, IndexError) as exc:
        raise PlyError(f"{path}: unreadable PLY ({exc})") from exc
    vertex = data.get("vertex")
    if vertex is None or not {"x", "y", "z"} <= set(vertex):
        raise PlyError(f"{path}: no vertex positions")
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    colors = None
    if {"red", "green", "blue"} <= set(vertex):
        channels = [vertex[c] for c in ("red", "green", "blue")]
        channels.append(vertex["alpha"] if "alpha" in vertex else np.full(len(vertices), 255))
        rgba = np.stack(channels, axis=1).astype(np.float32)
        colors = rgba / 255.0 if np.issubdtype(vertex["red"].dtype, np.integer) else rgba
    face = data.get("face", {})
    key = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
    faces = _triangles(face[key]) if key else np.zeros((0, 3), np.int64)
    known = {"x", "y", "z", "red", "green", "blue", "alpha"} if colors is not None else {"x", "y", "z"}
    extra = {name: np.asarray(values) for name, values in vertex.items()
             if name not in known and isinstance(values, np.ndarray) and values.ndim == 1}
    return PlyMesh(vertices, faces, colors, extra)
