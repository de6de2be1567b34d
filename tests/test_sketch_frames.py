"""Sketches on the frames the user chooses, never lost, and small or mostly hidden objects.

The scene: scan_fixture's spheres (object 1 at the origin, object 2 passing in front of it) and a
third, small sphere far behind object 1, seen in 6 of the 24 ring frames at up to 1.6 % of the
frame and half hidden by object 1 there: below the release's rule (3.2 % of the frame in 5 frames
for a scan this short), so only the relative rule takes it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from o2recon_core.cli import main
from o2recon_core.fileio import replace_folder
from o2recon_core.masks import clean_mask
from o2recon_core.objects import list_objects, load_object_views
from o2recon_core.scan import open_scene
from o2recon_core.scan.groundtruth import amodal_masks
from scan_fixture import SPHERES, Sphere, write_export_scene

SMALL = Sphere((0.0, 3.0, 0.0), 0.28, 3, 5, (40, 40, 200))
TINY = ["rays.rays_per_iter=32", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
        "schedule.stage1_iters=2", "checkpoint_every=0", "extract.resolution=32"]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_export_scene(tmp_path_factory.mktemp("sketch") / "s", n_frames=24, with_gt=True,
                              spheres=SPHERES + (SMALL,))


def _run(*args: str) -> int:
    return main(["--progress", "quiet", *args])


def _report(work: Path) -> dict:
    return json.loads((work / "inpaint" / "report.json").read_text())


def test_a_sketch_outside_the_automatic_selection_is_used(scene_dir, tmp_path):
    scene = open_scene(scene_dir)
    chosen = load_object_views(scene, 1).frame_ids
    left_out = [f for f in scene.frame_ids if f not in chosen]
    assert left_out, "the k-means selection should leave frames out"
    frame = left_out[0]
    visible = clean_mask(scene.rgbd(frame).instance == 1)
    sketch = np.zeros_like(visible)
    ys, xs = np.nonzero(visible)
    sketch[ys.max() - 2:ys.max() + 6, xs.min():xs.max()] = True  # a band over the object's lower edge
    sketches = tmp_path / "sketches"
    sketches.mkdir()
    Image.fromarray(sketch.astype(np.uint8) * 255).save(sketches / f"{frame}.png")
    work = tmp_path / "w"
    assert _run("inpaint", str(scene_dir), "--object", "1", "--work", str(work), "--sketch", str(sketches)) == 0
    report = _report(work)
    assert report["sketched_frames"] == [frame] and report["added_for_sketches"] == [frame]
    assert report["iou"]["frames"][str(frame)]["sketched"]
    assert report["depth_inpainting"][str(frame)]["sketch_kept"] > 0  # its pixels reached the masks
    assert report["pixels"]["updated"] > report["pixels"]["visible"]
    assert report["selection_rule"]["rule"] == "release"
    # a frame where the object is not in view is refused, naming the frame
    unseen = next(f for f in scene.frame_ids if not (scene.rgbd(f).instance == 3).any())
    bad = tmp_path / "bad"
    bad.mkdir()
    Image.fromarray(sketch.astype(np.uint8) * 255).save(bad / f"{unseen}.png")
    assert _run("inpaint", str(scene_dir), "--object", "3", "--work", str(tmp_path / "w3"), "--sketch", str(bad)) == 2


def test_rerunning_with_the_saved_sketches_never_loses_them(scene_dir, tmp_path, monkeypatch):
    import o2recon_core.inpaint.stage as stage

    work = tmp_path / "w"
    assert _run("inpaint", str(scene_dir), "--object", "1", "--work", str(work), "--simulate-sketch") == 0
    saved = work / "inpaint" / "sketches"
    before = {p.name: p.read_bytes() for p in saved.glob("*.png")}
    assert before and _report(work)["sketched_frames"] == sorted(int(Path(n).stem) for n in before)
    (saved / f".{next(iter(before))}.4242.tmp.png").write_bytes(b"")  # an interrupted save's leftover
    calls = []

    def failing_write(path, array):  # the disk fills up while the new set is written
        calls.append(path)
        if len(calls) > 3:
            raise OSError("No space left on device")
        return write_image(path, array)

    write_image = stage.write_image
    monkeypatch.setattr(stage, "write_image", failing_write)
    stage_args = ["inpaint", str(scene_dir), "--object", "1", "--work", str(work), "--sketch", str(saved)]
    assert main(["--progress", "quiet", *stage_args]) == 2  # one line, not a traceback
    assert {p.name: p.read_bytes() for p in saved.glob("[0-9]*.png")} == before  # the input survived
    monkeypatch.undo()
    assert _run(*stage_args) == 0  # and a re-run reads it (the leftover skipped) and keeps it
    assert sorted(p.name for p in saved.glob("[0-9]*.png")) == sorted(before)
    assert _report(work)["sketched_frames"] == sorted(int(Path(n).stem) for n in before)


def test_replace_folder_always_leaves_one_complete_set(tmp_path):
    final, new = tmp_path / "sketches", tmp_path / ".sketches.new"
    final.mkdir()
    (final / "1.png").write_text("old")
    new.mkdir()
    (new / "2.png").write_text("new")
    replace_folder(new, final)
    assert [p.name for p in final.iterdir()] == ["2.png"] and not new.exists()
    assert not (tmp_path / ".sketches.old").exists()
    final.rename(tmp_path / ".sketches.old")  # a crash between the two renames of a replacement
    new.mkdir()
    (new / "3.png").write_text("newer")
    replace_folder(new, final)  # the next one puts the interrupted set back before replacing it
    assert [p.name for p in final.iterdir()] == ["3.png"] and not (tmp_path / ".sketches.old").exists()


def test_a_small_mostly_hidden_object_completes_with_default_settings(scene_dir, tmp_path):
    scene = open_scene(scene_dir)
    K = scene.depth_intrinsics
    in_view = [f for f in scene.frame_ids if (scene.rgbd(f).instance == 3).any()]
    largest = max(int((scene.rgbd(f).instance == 3).sum()) for f in in_view)
    assert len(in_view) == 6 and 0.01 < largest / (K.width * K.height) < 0.017  # as the issue describes
    summary = {s.id: s for s in list_objects(scene)}[3]
    assert summary.frames == 0 and not summary.usable  # the release's rule (the benchmark's) refuses it
    assert summary.rule == "relative" and set(summary.views) <= set(in_view) and len(summary.views) >= 3
    assert summary.suggested_sketch_frames  # object 1 cuts its outline
    work = tmp_path / "w"
    assert _run("run", str(scene_dir), "--object", "3", "--work", str(work), "--simulate-sketch", "--iters", "3",
                *sum([["--set", s] for s in TINY], [])) == 0
    assert (work / "mesh.ply").is_file()
    report = _report(work)
    assert report["selection_rule"]["rule"] == "relative" and report["selection_rule"]["release_frames"] == 0
    assert report["sketched_frames"] and set(report["sketched_frames"]) <= set(in_view)
    amodal = amodal_masks(scene, 3, report["sketched_frames"])
    assert amodal is not None and amodal.any()
    # with the relative rule off, the object is refused as before, with the overrides named
    assert _run("inpaint", str(scene_dir), "--object", "3", "--work", str(tmp_path / "off"), "--simulate-sketch",
                "--set", "selection.relative=false") == 2
    # and lowering the release's threshold takes it under that rule
    assert _run("inpaint", str(scene_dir), "--object", "3", "--work", str(tmp_path / "low"), "--simulate-sketch",
                "--min-pixels", "10000", "--min-frames", "3") == 0
    assert _report(tmp_path / "low")["selection_rule"]["rule"] == "release"


def test_sketched_views_says_how_sketches_must_be_given(tmp_path):
    from o2recon_core.errors import O2ReconError
    from o2recon_core.inpaint.sketch import sketched_views

    scene = open_scene(write_export_scene(tmp_path / "s", n_frames=6))  # a real scan: no ground truth
    with pytest.raises(O2ReconError, match="either"):
        sketched_views(scene, 1, None, tmp_path, 2, seed=0)
    with pytest.raises(O2ReconError, match="amodal ground truth"):
        sketched_views(scene, 1, None, None, 2, seed=0)
    with pytest.raises(O2ReconError, match="no sketch PNGs"):
        sketched_views(scene, 1, None, tmp_path / "s" / "pose", None, seed=0)


def test_sketch_extensions_in_any_case_and_ignored_files_named(scene_dir, tmp_path):
    import io

    from o2recon_core.errors import O2ReconError
    from o2recon_core.inpaint.sketch import sketched_views
    from o2recon_core.progress import Reporter

    scene = open_scene(scene_dir)
    frame = load_object_views(scene, 1).frame_ids[0]
    visible = clean_mask(scene.rgbd(frame).instance == 1)
    folder = tmp_path / "sketches"
    folder.mkdir()
    Image.fromarray(visible.astype(np.uint8) * 255).save(folder / f"{frame}.PNG", format="PNG")
    (folder / "notes.txt").write_text("the legs")
    (folder / f".{frame}.png.x1.tmp.png").write_bytes(b"half a save")
    (folder / "old").mkdir()
    log = io.StringIO()
    _, sketches, _ = sketched_views(scene, 1, None, folder, None, seed=0, reporter=Reporter("json", log))
    assert list(sketches) == [frame] and sketches[frame].sum() == visible.sum()
    message = json.loads(log.getvalue().splitlines()[-1])["message"]
    assert message.startswith(f"{folder}: ignored 3 file(s) in the sketch folder: ")
    assert "notes.txt (not a .png)" in message and "old (a folder)" in message
    assert f".{frame}.png.x1.tmp.png (temporary file of an interrupted save)" in message
    (folder / f"{frame}.png").write_bytes((folder / f"{frame}.PNG").read_bytes())
    if len(list(folder.iterdir())) == 4:  # a case-insensitive file system holds one of the two
        return
    with pytest.raises(O2ReconError, match=f"a second sketch for frame {frame}"):
        sketched_views(scene, 1, None, folder, None, seed=0)
