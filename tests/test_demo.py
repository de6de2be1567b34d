"""The quick-start demo runs every stage and leaves the files it promises."""

import json
import shutil

from o2recon_core.cli import main


def test_demo_completes_the_most_hidden_object_and_draws_it(small_scene, tmp_path, capsys):
    shutil.copytree(small_scene, tmp_path / "scene")  # the demo reuses a generated scene it finds
    meta = json.loads((tmp_path / "scene" / "scene_meta.json").read_text())
    rc = main(["--progress", "quiet", "demo", str(tmp_path), "--iters", "4", "--set", "extract.resolution=32"])
    assert rc == 0
    work = [p for p in tmp_path.iterdir() if p.name.startswith("object-")]
    assert len(work) == 1
    object_id = int(work[0].name.split("-")[1])
    hidden = {o["id"]: o["occlusion"] for o in meta["objects"]}
    assert hidden[object_id] >= 0.2  # a hidden object, not an easy one
    metrics = json.loads((work[0] / "metrics.json").read_text())["metrics"]
    assert set(metrics) == {"o2recon", "tsdf"} and set(metrics["o2recon"]) == {"complete", "visible"}
    for name in ("mesh.ply", "tsdf.ply", "inpaint/contact_sheet.png"):
        assert (work[0] / name).is_file()
    assert (tmp_path / "comparison.png").stat().st_size > 1000
