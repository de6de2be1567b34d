"""Surface behind a bar-backed chair's back, in the gaps between its bars (issue 23, item 7).

    python benchmarks/slat_gaps.py SCENE OBJECT MESH [MESH ...] [--baseline-tsdf] [--edge-jump J] [--plot PNG]

A real Kinect scan of a slatted chair grew fins on the completed backrest: thin spikes along the
viewing rays between the slats, made of flying pixels. This measures them on a generated scene,
from its own layout (the seed in `scene_meta.json` rebuilds the chair's parts exactly): in the
chair's frame, the gaps are the rectangles between the posts and the bars (2 mm inside), from
the seat's top to the top rail's underside (1 cm and 5 mm inside). Every mesh is sampled on its
surface (`evaluate.load_points`'s density); a sample counts when it projects (perpendicular to the back) into a gap and lies more
than 1 cm behind the bars' far face, as the cameras see it. Printed per mesh: that surface's
area (cm2, samples x area per sample), its share of the gaps' area, and how far behind the
farthest such sample lies. The ground-truth mesh must score 0.

`--baseline-tsdf` also fuses the object's visible depth (`fusion.tsdf.fuse_object`, 1 cm voxels)
with the depth-edge filter at `--edge-jump` (default: `ObjectSelection`'s; 0 = no filter) and
measures that mesh too (written to `tsdf-edge-J.ply` beside the first MESH, or the current
folder).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from o2recon_core.evaluate import DENSITY, sample_surface  # noqa: E402
from o2recon_core.fusion.tsdf import fuse_object  # noqa: E402
from o2recon_core.objects import ObjectSelection, load_object_views  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402
from o2recon_core.synth.frames import ScenePlan  # noqa: E402
from o2recon_core.synth.shapes import Box  # noqa: E402

#: How far behind the bars' far face a surface must lie to count (issue 23: "more than 1 cm").
BEHIND_M = 0.01
#: Gaps start this far from the bars' and posts' sides (their side faces are no fin).
EDGE_M = 0.002


@dataclass
class BackGaps:
    """The back of a bar-backed chair in its own frame (x across, y front to back, z up)."""

    position: np.ndarray  # (x, y) of the chair in the world
    yaw: float
    back_y: float  # the bars' centre plane
    bar_half_depth: float  # half the bars' thickness along y
    gaps_x: list[tuple[float, float]]
    z_range: tuple[float, float]
    behind_sign: float  # +1: behind is +y (cameras in front of the back), -1 otherwise

    def to_local(self, points: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        x, y = (points[:, :2] - self.position).T
        return np.stack([c * x + s * y, -s * x + c * y, points[:, 2]], axis=1)  # turned by -yaw

    def behind(self, points_world: np.ndarray) -> np.ndarray:
        """Metres behind the bars' far face (negative: in front of it), and whether in a gap."""
        p = self.to_local(points_world)
        in_gap = (p[:, 2] > self.z_range[0]) & (p[:, 2] < self.z_range[1])
        in_gap &= np.any([(p[:, 0] > lo) & (p[:, 0] < hi) for lo, hi in self.gaps_x], axis=0)
        depth = self.behind_sign * (p[:, 1] - self.back_y) - self.bar_half_depth
        return depth, in_gap

    @property
    def area_m2(self) -> float:
        return sum(hi - lo for lo, hi in self.gaps_x) * (self.z_range[1] - self.z_range[0])


def _x_extent(part) -> tuple[float, float]:
    half = part.half[0] if isinstance(part, Box) else part.radius
    return float(part.center[0] - half), float(part.center[0] + half)


def _z_extent(part) -> tuple[float, float]:
    if isinstance(part, Box):
        return float(part.center[2] - part.half[2]), float(part.center[2] + part.half[2])
    return float(part.z0), float(part.z1)


def back_gaps(scene: Path, object_id: int) -> BackGaps:
    """The gaps of object `object_id`'s back, from the layout its scene's seed rebuilds."""
    meta = json.loads((scene / "scene_meta.json").read_text())
    plan = ScenePlan.from_seed(int(meta["seed"]), bool(meta["settings"]["small"]), bool(meta["settings"]["noise"]))
    obj = next((o for o in plan.layout.objects if o.instance_id == object_id), None)
    if obj is None or obj.category != "chair" or obj.variant not in ("slatted", "spindle"):
        kind = "no such object" if obj is None else f"a {obj.variant} {obj.category}"
        raise SystemExit(f"{scene}: object {object_id} is {kind}, not a slatted or spindle chair")
    parts = obj.local_parts
    seat = max((p for p in parts if isinstance(p, Box)), key=lambda p: p.half[0] * p.half[1])
    seat_top = _z_extent(seat)[1]
    back_y = max(float(p.center[1]) for p in parts)
    back = [p for p in parts if abs(float(p.center[1]) - back_y) < 1e-9 and _z_extent(p)[0] > seat_top - 0.01]
    rail = max(back, key=lambda p: _x_extent(p)[1] - _x_extent(p)[0])
    uprights = sorted((p for p in back if p is not rail), key=lambda p: float(p.center[0]))
    bars = uprights[1:-1]  # the outermost two are the posts
    edges = [_x_extent(p) for p in uprights]
    gaps_x = [(edges[i][1] + EDGE_M, edges[i + 1][0] - EDGE_M) for i in range(len(edges) - 1)]
    half_depth = max(float(p.half[1]) if isinstance(p, Box) else float(p.radius) for p in bars)
    poses = [np.loadtxt(f) for f in sorted((scene / "pose").glob("*.txt"))]
    cams = np.array([p[:3, 3] for p in poses if np.all(np.isfinite(p))])
    gaps = BackGaps(np.asarray(obj.position, float), float(obj.yaw), back_y, half_depth, gaps_x,
                    (seat_top + 0.01, _z_extent(rail)[0] - 0.005), 1.0)
    cam_y = float(np.mean(gaps.to_local(cams)[:, 1]))
    gaps.behind_sign = 1.0 if cam_y < back_y else -1.0
    return gaps


def measure(mesh: trimesh.Trimesh, gaps: BackGaps, seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
    """Area and share of the mesh surface more than `BEHIND_M` behind the back, in its gaps;
    also the samples in the gaps (chair frame) and which of them count."""
    count = int(max(mesh.area * DENSITY, 10_000))
    points = sample_surface(mesh, count, np.random.default_rng(seed))
    depth, in_gap = gaps.behind(points)
    bad = in_gap & (depth > BEHIND_M)
    area = bad.sum() * mesh.area / count
    result = {"area_cm2": round(area * 1e4, 2), "share_of_gaps": round(area / gaps.area_m2, 4),
              "max_behind_cm": round(float(depth[bad].max()) * 100, 1) if bad.any() else 0.0,
              "samples_in_gaps": int(in_gap.sum())}
    return result, gaps.to_local(points[in_gap]), bad[in_gap]


def plot(panels: dict[str, tuple[np.ndarray, np.ndarray]], gaps: BackGaps, path: Path,
         span_cm: tuple[float, float] = (-5.0, 25.0), px_per_cm: int = 10) -> None:
    """Side views (along the back) of each mesh's samples in the gaps, one panel per mesh, the
    cameras on the left: grey within 1 cm of the bars' far face (the dashed line), red beyond."""
    from PIL import Image, ImageDraw
    z0, z1 = gaps.z_range
    w, h = int((span_cm[1] - span_cm[0]) * px_per_cm), int((z1 - z0) * 100 * px_per_cm)
    sheet = Image.new("RGB", (len(panels) * (w + 10), h + 20), "white")
    draw = ImageDraw.Draw(sheet)
    for k, (name, (local, bad)) in enumerate(panels.items()):
        x0 = k * (w + 10)
        behind = (gaps.behind_sign * (local[:, 1] - gaps.back_y) - gaps.bar_half_depth) * 100
        u = np.round(x0 + (behind - span_cm[0]) * px_per_cm).astype(int)
        v = np.round(20 + (z1 - local[:, 2]) * 100 * px_per_cm).astype(int)
        keep = (u >= x0) & (u < x0 + w)
        for colour, sel in (((120, 120, 120), keep & ~bad), ((220, 0, 0), keep & bad)):
            for uu, vv in zip(u[sel], v[sel]):
                draw.point((int(uu), int(vv)), fill=colour)
        line = x0 + (BEHIND_M * 100 - span_cm[0]) * px_per_cm
        for y in range(20, h + 20, 6):
            draw.line([(line, y), (line, y + 3)], fill=(220, 0, 0))
        draw.rectangle([x0, 20, x0 + w - 1, h + 19], outline=(0, 0, 0))
        draw.text((x0 + 4, 4), name[-40:], fill=(0, 0, 0))
    sheet.save(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("object", type=int)
    ap.add_argument("meshes", type=Path, nargs="*")
    ap.add_argument("--baseline-tsdf", action="store_true")
    ap.add_argument("--edge-jump", type=float, default=ObjectSelection().edge_jump)
    ap.add_argument("--plot", type=Path, default=None, help="PNG of side views of the gaps' samples")
    args = ap.parse_args()
    gaps = back_gaps(args.scene, args.object)
    print(f"object {args.object}: {len(gaps.gaps_x)} gaps, {gaps.area_m2 * 1e4:.0f} cm2 "
          f"(z {gaps.z_range[0]:.3f}-{gaps.z_range[1]:.3f} m); cameras on the {'front' if gaps.behind_sign > 0 else 'back'}")
    meshes = {"gt/complete": args.scene / "gt" / "complete" / f"{args.object}.ply",
              **{f"{m.parent.name}/{m.name}": m for m in args.meshes}}
    loaded = {name: trimesh.load(path, force="mesh", process=False) for name, path in meshes.items()}
    if args.baseline_tsdf:
        views = load_object_views(open_scene(args.scene), args.object, ObjectSelection(edge_jump=args.edge_jump))
        name = f"tsdf-edge-{args.edge_jump:g}"
        loaded[name] = fuse_object(views)
        out = (args.meshes[0].parent if args.meshes else Path.cwd()) / f"{name}.ply"
        loaded[name].export(out)
        print(f"{name}: {views.info['flying_depth_px']} mask pixels dropped by the filter; mesh in {out}")
    panels = {}
    for name, mesh in loaded.items():
        result, local, bad = measure(mesh, gaps)
        panels[name] = (local, bad)
        print(f"{name}: {json.dumps(result)}")
    if args.plot:
        plot(panels, gaps, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
