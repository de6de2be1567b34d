"""What `--faces N` and `--glb` cost and change on a completed mesh (docs/meshes.md).

    python benchmarks/mesh_products.py MESH.ply GT_COMPLETE.ply [--faces 20000] [--out DIR]

Writes DIR/products.ply (floaters dropped, decimated) and DIR/products.glb, times each, and
prints F@5cm against the ground truth before and after decimation, the colour difference the
decimation makes (mean absolute sRGB, 0..1, `evaluate.color_difference`) and the one the baked
texture makes against the vertex colours.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trimesh  # noqa: E402

from o2recon_core.evaluate import color_difference, evaluate_paths  # noqa: E402
from o2recon_core.mesh_attributes import load_mesh, observation_shares  # noqa: E402
from o2recon_core.mesh_products import export_mesh_products  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mesh", type=Path)
    parser.add_argument("gt", type=Path, help="gt/complete/<id>.ply")
    parser.add_argument("--faces", type=int, default=20_000)
    parser.add_argument("--out", type=Path, default=None, help="default: beside MESH, products/")
    args = parser.parse_args()
    out = args.out or args.mesh.parent / "products"
    out.mkdir(parents=True, exist_ok=True)
    original = load_mesh(args.mesh)
    t = time.monotonic()
    products = export_mesh_products(original, out / "products.ply", args.faces, glb=True)
    seconds = time.monotonic() - t
    decimated = load_mesh(products.ply)
    baked = trimesh.load(products.glb, process=False).to_geometry()
    before, after = evaluate_paths(args.mesh, args.gt), evaluate_paths(products.ply, args.gt)
    print(f"{args.mesh}: {len(original.faces)} faces -> {products.faces} (+ GLB) in {seconds:.1f} s")
    print(f"F@5cm {before['fscore']:.4f} -> {after['fscore']:.4f} (change {after['fscore'] - before['fscore']:+.4f}); "
          f"Chamfer {before['chamfer_cm']:.2f} -> {after['chamfer_cm']:.2f} cm")
    print(f"colour difference, decimated vs original: {color_difference(original, decimated):.4f}; "
          f"GLB texture vs the decimated vertex colours: {color_difference(decimated, baked):.4f}")
    print(f"observed share {observation_shares(original)['observed_share']:.3f} -> "
          f"{observation_shares(decimated)['observed_share']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
