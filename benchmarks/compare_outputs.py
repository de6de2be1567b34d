"""Are two output folders the same data? Decoded, not byte for byte.

    .venv/bin/python benchmarks/compare_outputs.py BEFORE AFTER [--atol 0] [--ignore-key timings_s ...]

For checking that a speed-up changed nothing a reader sees (a generated scene, an in-painting
work folder): compressed files may differ in bytes (another PNG/zlib level) while holding the
same pixels. Images (.png, .jpg) are compared as decoded arrays, .npz as arrays, .ply meshes by
vertices and faces, .json as data (minus the keys named by --ignore-key, e.g. timings), and
everything else byte for byte. Prints one line per kind of file and every difference; exits 1
when a file is missing on one side or differs by more than --atol (in the file's own units:
grey levels, millimetres, metres).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh
from PIL import Image


def _arrays_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest absolute difference (inf for a shape or dtype change, 0 for equal arrays)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return float("inf")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        return float(np.count_nonzero(a != b) > 0)
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)), initial=0.0))


def _image(path: Path) -> dict[str, np.ndarray]:
    with Image.open(path) as im:
        return {"pixels": np.asarray(im)}


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _mesh(path: Path) -> dict[str, np.ndarray]:
    mesh = trimesh.load(path, force="mesh", process=False)
    return {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces)}


def _drop_keys(obj: Any, ignore: set[str]) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_keys(v, ignore) for k, v in obj.items() if k not in ignore}
    if isinstance(obj, list):
        return [_drop_keys(v, ignore) for v in obj]
    return obj


LOADERS: dict[str, Callable[[Path], dict[str, np.ndarray]]] = {
    ".png": _image, ".jpg": _image, ".jpeg": _image, ".npz": _npz, ".ply": _mesh}


def compare(before: Path, after: Path, atol: float, ignore: set[str]) -> list[str]:
    """Every difference between the two folders, one line each (empty: the same data)."""
    rel_a = {p.relative_to(before) for p in before.rglob("*") if p.is_file()}
    rel_b = {p.relative_to(after) for p in after.rglob("*") if p.is_file()}
    problems = [f"only in {before}: {r}" for r in sorted(rel_a - rel_b)]
    problems += [f"only in {after}: {r}" for r in sorted(rel_b - rel_a)]
    kinds: Counter[str] = Counter()
    worst: dict[str, float] = {}
    for rel in sorted(rel_a & rel_b):
        a, b = before / rel, after / rel
        kind = rel.suffix.lower()
        kinds[kind] += 1
        if kind in LOADERS:
            xa, xb = LOADERS[kind](a), LOADERS[kind](b)
            if xa.keys() != xb.keys():
                problems.append(f"{rel}: arrays {sorted(xa)} vs {sorted(xb)}")
                continue
            for key in xa:
                d = _arrays_diff(xa[key], xb[key])
                worst[kind] = max(worst.get(kind, 0.0), d)
                if d > atol:
                    problems.append(f"{rel} [{key}]: max abs difference {d:g}")
        elif kind == ".json":
            ja, jb = (_drop_keys(json.loads(p.read_text()), ignore) for p in (a, b))
            if ja != jb:
                problems.append(f"{rel}: JSON differs")
        elif a.read_bytes() != b.read_bytes():
            problems.append(f"{rel}: bytes differ")
    for kind, n in sorted(kinds.items()):
        extra = f", largest difference {worst[kind]:g}" if kind in worst else ""
        print(f"{kind or '(no suffix)'}: {n} files compared{extra}")
    return problems


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--atol", type=float, default=0.0, help="largest accepted difference (default 0: identical)")
    ap.add_argument("--ignore-key", action="append", default=[], help="JSON key to leave out (repeatable)")
    args = ap.parse_args()
    problems = compare(args.before, args.after, args.atol, set(args.ignore_key))
    for line in problems:
        print(line)
    print("identical" if not problems else f"{len(problems)} difference(s)")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
