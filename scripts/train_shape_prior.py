"""Rebuild the learned shape prior's weights from scratch (docs/shape-prior.md).

    python scripts/train_shape_prior.py data CACHE [--seeds 100-179 11-19]   # generate + grids
    python scripts/train_shape_prior.py train CACHE OUT.pt [--minutes 60]     # fit the network
    python scripts/train_shape_prior.py eval CACHE WEIGHTS.pt                # IoU per split
    python scripts/train_shape_prior.py figure WEIGHTS.pt OUT.png --work WORK [--gt MESH] # a run's object
    python scripts/train_shape_prior.py figure WEIGHTS.pt OUT.png --cache CACHE --seed S --object I

`data` generates each seed's small scene with the project's generator (`o2recon synth --small`,
noise on) in CACHE/scenes, turns every reconstructable object into an (evidence, occupancy)
pair (`run/shape_prior_data.py`: the pipeline's own views, sketches and in-painting) and keeps one
npz per seed in CACHE/grids; a seed already there is skipped, so an interrupted run resumes.
Seeds the benchmark uses (0-10, 20-29) are refused. `train` holds out the `HELD_OUT` shape
variants and the `VALIDATION_SEEDS` (validation), trains on the rest and writes the weights
(`torch.load(weights_only=True)`-safe) with the split in their metadata.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from o2recon_core.priors.shape_net import ShapeCompletionNet, save_weights, from_pretrained

#: Seeds no suite uses may be trained on; these are the suites' (docs/benchmark.md) and issue 23's held-out ones.
SUITE_SEEDS = set(range(0, 11)) | set(range(20, 30))
#: Shape variants never trained on, one per category that has several (validation only).
HELD_OUT = {"chair": "spindle", "bookshelf": "open", "cabinet": "doors", "table": "pedestal",
            "ottoman": "legged", "sofa": "upholstered", "lamp": "floor"}
#: Seeds whose trained-on variants are validation too (unseen scenes of seen shapes).
VALIDATION_SEEDS = set(range(170, 180))
LR = 2e-3


def parse_seeds(items: list[str]) -> list[int]:
    seeds: list[int] = []
    for item in items:
        lo, _, hi = item.partition("-")
        seeds += list(range(int(lo), int(hi or lo) + 1))
    bad = sorted(set(seeds) & SUITE_SEEDS)
    if bad:
        raise SystemExit(f"seeds {bad} belong to the benchmark's suites or the held-out set: not for training")
    return seeds


def build_data(cache: Path, seeds: list[int]) -> None:
    from o2recon_core.run.shape_prior_data import save_samples, scene_samples
    from o2recon_core.synth import generate_scene

    (cache / "grids").mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        out = cache / "grids" / f"seed-{seed:04d}.npz"
        if out.is_file():
            continue
        start = time.monotonic()
        scene = generate_scene(cache / "scenes" / f"synth-{seed:04d}", seed=seed, small=True, noise=True)
        samples = scene_samples(Path(scene), seed)
        save_samples(out, samples)
        shutil.rmtree(scene, ignore_errors=True)
        print(f"seed {seed}: {len(samples)} objects in {time.monotonic() - start:.0f} s", flush=True)


def load_cache(cache: Path) -> dict[str, np.ndarray]:
    parts = [dict(np.load(p)) for p in sorted((cache / "grids").glob("seed-*.npz"))]
    parts = [p for p in parts if len(p["seed"])]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def split(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Indices of 'train', 'val_variants' (held-out shapes) and 'val_seeds' (held-out scenes)."""
    held = np.array([HELD_OUT.get(c) == v for c, v in zip(data["label"], data["variant"])])
    vseed = np.isin(data["seed"], sorted(VALIDATION_SEEDS))
    return {"train": np.nonzero(~held & ~vseed)[0], "val_variants": np.nonzero(held)[0],
            "val_seeds": np.nonzero(~held & vseed)[0]}


def augment(evidence: torch.Tensor, occupancy: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror across the canonical y = 0 plane (x points to the cameras and z up, so only y is free)."""
    if torch.rand((), generator=gen) < 0.5:
        return evidence.flip(-2), occupancy.flip(-2)
    return evidence, occupancy


def iou_scores(model: ShapeCompletionNet, data: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, float]:
    """Mean IoU (occupancy >= 0.5 both sides), over all voxels and over the unknown ones only,
    and the same for the visual hull (the evidence alone) as the baseline."""
    if len(idx) == 0:
        return {}
    ious, ious_unknown, hull_ious, hull_unknown = [], [], [], []
    model.eval()
    with torch.no_grad():
        for i in idx:
            ev = torch.as_tensor(data["evidence"][i], dtype=torch.float32)[None]
            pred = (torch.sigmoid(model(ev))[0] >= 0.5).numpy()
            gt = data["occupancy"][i].astype(np.float32) >= 0.5
            unknown = data["evidence"][i][2] > 0
            hull = data["evidence"][i][3] > 0
            for store, p, m in ((ious, pred, None), (ious_unknown, pred, unknown), (hull_ious, hull, None),
                                (hull_unknown, hull & unknown, unknown)):
                p_, g_ = (p, gt) if m is None else (p & m, gt & m)
                union = (p_ | g_).sum()
                if union:
                    store.append((p_ & g_).sum() / union)
    return {"n": int(len(idx)), "iou": float(np.mean(ious)), "iou_unknown": float(np.mean(ious_unknown)),
            "hull_iou": float(np.mean(hull_ious)), "hull_iou_unknown": float(np.mean(hull_unknown))}


def train(cache: Path, out: Path, minutes: float, base: int, seed: int, max_epochs: int | None = None) -> list[float]:
    """Fit until `minutes` have passed (or `max_epochs`); returns the mean loss of each epoch."""
    torch.manual_seed(seed)
    data = load_cache(cache)
    parts = split(data)
    train_idx = parts["train"]
    ev = torch.as_tensor(data["evidence"], dtype=torch.float32)
    occ = torch.as_tensor(data["occupancy"].astype(np.float32))
    model = ShapeCompletionNet(base=base)
    opt = torch.optim.Adam(model.parameters(), lr=LR)
    gen = torch.Generator().manual_seed(seed)
    print(f"{len(train_idx)} training objects, {model.parameter_count()} parameters", flush=True)
    deadline = time.monotonic() + 60 * minutes
    epoch, batch, history = 0, 4, []
    while time.monotonic() < deadline and (max_epochs is None or epoch < max_epochs):
        model.train()
        order = train_idx[torch.randperm(len(train_idx), generator=gen).numpy()]
        losses = []
        for start in range(0, len(order), batch):
            pairs = [augment(ev[i], occ[i], gen) for i in order[start:start + batch]]
            x, y = torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])
            progress = min(1.0, 1.0 - (deadline - time.monotonic()) / max(60 * minutes, 1e-9))
            for group in opt.param_groups:  # cosine decay to a tenth over the time budget
                group["lr"] = LR * (0.1 + 0.45 * (1.0 + np.cos(np.pi * progress)))
            logits = model(x)
            # the object is a few % of the cube: weigh its voxels up so it is not predicted away
            w = 1.0 + 3.0 * (y > 0.05).float()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, weight=w)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if time.monotonic() > deadline:
                break
        epoch += 1
        history.append(float(np.mean(losses)))
        print(f"epoch {epoch}: loss {history[-1]:.4f} ({time.monotonic() - deadline + 60 * minutes:.0f} s)", flush=True)
        if epoch % 5 == 0:
            print("  val_variants", iou_scores(model, data, parts["val_variants"]), flush=True)
            save_weights(model, out, {"epochs": epoch, **split_metadata(data, parts)})
    save_weights(model, out, {"epochs": epoch, **split_metadata(data, parts)})
    print(json.dumps({k: iou_scores(model, data, v) for k, v in parts.items()}, indent=1))
    return history


def split_metadata(data: dict[str, np.ndarray], parts: dict[str, np.ndarray]) -> dict:
    return {"held_out_variants": HELD_OUT, "validation_seeds": sorted(VALIDATION_SEEDS),
            "training_seeds": sorted({int(s) for s in data["seed"][parts["train"]]}),
            "training_objects": int(len(parts["train"]))}


def evaluate(cache: Path, weights: Path) -> None:
    data = load_cache(cache)
    model = from_pretrained(weights)
    parts = split(data)
    report = {k: iou_scores(model, data, v) for k, v in parts.items()}
    for name, idx in parts.items():
        if name == "train":
            continue
        for cat in sorted(set(data["label"][idx])):
            report[f"{name}/{cat}"] = iou_scores(model, data, idx[data["label"][idx] == cat])
    print(json.dumps(report, indent=1))


def _projections(volume: np.ndarray, cell: int) -> np.ndarray:
    """Max-projections along the canonical y (x-z: x is the visible points' main horizontal
    axis, signed towards the cameras) and along x (y-z), z up, as uint8."""
    along_y = volume.max(axis=1).T[::-1]  # (z, x), z up
    along_x = volume.max(axis=0).T[::-1]  # (z, y)
    tiles = [np.kron(np.clip(t, 0, 1), np.ones((cell, cell))) for t in (along_y, along_x)]
    gap = np.ones((tiles[0].shape[0], cell))
    return (255 * np.concatenate([tiles[0], gap, tiles[1]], axis=1)).astype(np.uint8)


def figure(weights: Path, out: Path, evidence: np.ndarray, occupancy: np.ndarray | None, cell: int = 6) -> None:
    """Rows: the visual hull, the unknown space inside it, the surface seen, the network's
    occupancy (p >= 0.5), the ground truth where known; each as two max-projections."""
    import cv2

    from o2recon_core.train.shape_prior import predict

    model = from_pretrained(weights)
    p = predict(model, evidence.astype(np.float32), torch.device("cpu"))
    rows = [("hull", evidence[3]), ("unknown in hull", evidence[3] * evidence[2]),
            ("surface seen", evidence[0]), ("predicted p>=0.5", (p >= 0.5).astype(np.float32))]
    if occupancy is not None:
        rows.append(("ground truth", (occupancy >= 0.5).astype(np.float32)))
    images = []
    for name, vol in rows:
        img = cv2.cvtColor(_projections(vol, cell), cv2.COLOR_GRAY2BGR)
        img = cv2.copyMakeBorder(img, 18, 4, 4, 4, cv2.BORDER_CONSTANT, value=(60, 60, 60))
        cv2.putText(img, name + " (along y | along x)", (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        images.append(img)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(images, axis=0))


def _work_grids(work: Path, gt: Path | None) -> tuple[np.ndarray, np.ndarray | None]:
    """A work folder's evidence as the trainer builds it, and the occupancy of `gt` on its grid."""
    from o2recon_core.run.shape_prior_data import complete_occupancy
    from o2recon_core.priors.shape_grid import evidence_grid
    from o2recon_core.train.bounds import fit_bounding_sphere
    from o2recon_core.views import ObjectViews

    views = fit_bounding_sphere(ObjectViews.load(work))
    return evidence_grid(views), None if gt is None else complete_occupancy(views, gt)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data")
    d.add_argument("cache", type=Path)
    d.add_argument("--seeds", nargs="+", default=["100-179", "11-19"])
    t = sub.add_parser("train")
    t.add_argument("cache", type=Path)
    t.add_argument("out", type=Path)
    t.add_argument("--minutes", type=float, default=60.0)
    t.add_argument("--base", type=int, default=12)
    t.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("eval")
    e.add_argument("cache", type=Path)
    e.add_argument("weights", type=Path)
    f = sub.add_parser("figure")
    f.add_argument("weights", type=Path)
    f.add_argument("out", type=Path)
    f.add_argument("--work", type=Path, help="an `o2recon run` work folder (its views)")
    f.add_argument("--gt", type=Path, help="with --work: the object's gt/complete mesh")
    f.add_argument("--cache", type=Path)
    f.add_argument("--seed", type=int)
    f.add_argument("--object", type=int)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.cmd == "data":
        build_data(args.cache, parse_seeds(args.seeds))
    elif args.cmd == "train":
        train(args.cache, args.out, args.minutes, args.base, args.seed)
    elif args.cmd == "eval":
        evaluate(args.cache, args.weights)
    elif args.work is not None:
        figure(args.weights, args.out, *_work_grids(args.work, args.gt))
    else:
        data = load_cache(args.cache)
        i = int(np.nonzero((data["seed"] == args.seed) & (data["object_id"] == args.object))[0][0])
        figure(args.weights, args.out, data["evidence"][i], data["occupancy"][i].astype(np.float32))


if __name__ == "__main__":
    sys.exit(main())
