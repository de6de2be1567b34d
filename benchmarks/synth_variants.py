"""Contact sheet of the generator's furniture variants, drawn by the scenes' own ray caster.

    .venv/bin/python benchmarks/synth_variants.py [--out docs/images/synth_variants.png] [--seeds 2]

One row per category that has several variants, one tile per (variant, seed): each object
alone, seen obliquely from its front-left and above, on a white background, with the same
materials and shading as in a generated scene (so what the sheet shows is what scenes hold).
Within a row every tile has the same scale.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.synth.layout import Layout, _materials, _room
from o2recon_core.synth.render import ROOM, Renderer
from o2recon_core.synth.shapes import VARIANTS, Furniture

TILE = 320
FOV = math.radians(38.0)
VIEW = np.array([-0.55, -1.0, 0.6])  # from the object towards the camera: front-left, above


def tile(obj: Furniture, room_rng: np.random.Generator, radius: float) -> np.ndarray:
    """(TILE, TILE, 3) image of `obj` alone in the middle of a room, background white."""
    room = _room(room_rng)
    obj.position = np.array([room.width / 2, room.depth / 2])
    lo, hi = obj.bounds()
    target = 0.5 * (lo + hi)
    eye = target + VIEW / np.linalg.norm(VIEW) * radius / math.sin(FOV / 2)
    f = 0.5 * TILE / math.tan(FOV / 2)
    K = Intrinsics(f, f, TILE / 2 - 0.5, TILE / 2 - 0.5, TILE, TILE)
    renderer = Renderer(Layout(room, [obj]))
    hits = renderer.cast(K, look_at(eye, target))
    img = renderer.shade(hits)
    img[hits.prim == ROOM] = 255
    return img


def contact_sheet(seeds: int) -> Image.Image:
    rows = [(cat, vs) for cat, vs in VARIANTS.items() if len(vs) > 1]
    cols = max(len(vs) for _, vs in rows) * seeds
    sheet = Image.new("RGB", (cols * TILE, len(rows) * TILE), "white")
    draw = ImageDraw.Draw(sheet)
    for r, (category, variants) in enumerate(rows):
        objs = []
        for variant in variants:
            for seed in range(len(objs), len(objs) + seeds):  # a new seed per tile: new sizes and colours
                rng = np.random.default_rng(seed)
                objs.append((f"{category}: {variant.name} (seed {seed})",
                             Furniture(category, variant.name, variant.build(rng, _materials(rng)), np.zeros(2), 0.0)))
        radius = max(0.5 * float(np.linalg.norm(np.subtract(*o.bounds()))) for _, o in objs)
        for c, (caption, obj) in enumerate(objs):
            sheet.paste(Image.fromarray(tile(obj, np.random.default_rng(0), radius)), (c * TILE, r * TILE))
            draw.text((c * TILE + 6, r * TILE + 4), caption, fill=(0, 0, 0))
    return sheet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images/synth_variants.png"))
    ap.add_argument("--seeds", type=int, default=2, help="tiles per variant")
    args = ap.parse_args()
    contact_sheet(args.seeds).quantize(256).save(args.out, optimize=True)  # a palette: a third of the bytes
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
