"""Work folders that cannot be hijacked, shared by accident or silently lost (issue 25): crafted
checkpoints, folder links, the work-folder lock, checkpoints beside other views, a trained
folder trained again, and the temporary files a kill leaves."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from recon_helpers import sphere_views

from o2recon_core.cli import main
from o2recon_core.contract import LOCK_FILE, checkpoint_path
from o2recon_core.config import make_config
from o2recon_core.train.checkpoint import load_checkpoint_state
from o2recon_core.train.trainer import Trainer
from o2recon_core.workfolder import claim_work_folder

TINY = ["rays.rays_per_iter=16", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
        "schedule.stage1_iters=1", "checkpoint_every=0", "loss.observed_sdf=0"]
SETS = sum([["--set", s] for s in TINY], [])


def _trained(work: Path, iters: int = 2, n_views: int = 3) -> Path:
    """A work folder with sphere views and a checkpoint after `iters` iterations."""
    views = sphere_views(n_views=n_views, width=16, height=12)
    views.save(work)
    Trainer(views, make_config("fast", TINY + [f"schedule.iters={iters}"]), work).train()
    return work


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


class _WritesMarker:
    """Unpickled, writes a file: what a crafted checkpoint's payload could do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def test_a_crafted_checkpoint_runs_no_code_on_extract_train_or_run(small_scene, tmp_path, capsys):
    work = _trained(tmp_path / "w")
    marker = tmp_path / "payload-ran"
    ckpt = checkpoint_path(work)
    state = torch.load(ckpt, weights_only=True)
    state["losses"] = {"total": _WritesMarker(marker)}  # a checkpoint in every other respect
    torch.save(state, ckpt)
    for argv in (["extract", str(work)], ["train", str(work), "--resume", *SETS],
                 ["run", str(small_scene), "--object", "4", "--work", str(work), "--resume", "--no-metrics", *SETS]):
        code = main(["--progress", "quiet", *argv])
        assert not marker.exists(), f"the payload ran on {argv[0]}"
        assert code == 2, argv
        err = _one_error_line(capsys)
        assert err.startswith(f"error: {ckpt}: not a checkpoint o2recon wrote"), err


def test_foreign_and_truncated_checkpoints_are_named(tmp_path, capsys):
    work = _trained(tmp_path / "w")
    ckpt = checkpoint_path(work)
    whole = ckpt.read_bytes()
    ckpt.write_bytes(whole[: len(whole) // 2])
    assert main(["--progress", "quiet", "extract", str(work)]) == 2
    assert _one_error_line(capsys).startswith(f"error: {ckpt}: unreadable checkpoint")
    torch.save({"weights": torch.zeros(3)}, ckpt)  # a torch file, but someone else's
    assert main(["--progress", "quiet", "train", str(work), "--resume", *SETS]) == 2
    assert _one_error_line(capsys).startswith(f"error: {ckpt}: not a checkpoint o2recon wrote (no iteration, field")


def test_checkpoints_hold_only_tensors_and_plain_data(tmp_path):
    state = load_checkpoint_state(checkpoint_path(_trained(tmp_path / "w")))  # weights_only=True inside
    assert state["iteration"] == 2 and state["views"]["frame_ids"] == [0, 1, 2]


def test_folder_links_inside_a_work_folder_are_refused(tmp_path, capsys):
    work, outside = _trained(tmp_path / "w"), tmp_path / "elsewhere"
    outside.mkdir()
    (work / "train" / "checkpoint.pt").rename(outside / "checkpoint.pt")
    (work / "train" / "config.json").unlink()
    (work / "train").rmdir()
    (work / "train").symlink_to(outside, target_is_directory=True)
    assert main(["--progress", "quiet", "train", str(work), "--resume", "--iters", "3", *SETS]) == 2
    err = _one_error_line(capsys)
    assert err.startswith(f"error: {work / 'train'}: a symbolic link ({outside}) inside the work folder"), err
    assert load_checkpoint_state(outside / "checkpoint.pt")["iteration"] == 2  # not trained on through the link
    assert sorted(p.name for p in outside.iterdir()) == ["checkpoint.pt"]
    (work / "train").unlink()
    (work / "inpaint").mkdir()
    (work / "inpaint" / "masks").symlink_to(outside, target_is_directory=True)  # deeper down too
    assert main(["--progress", "quiet", "extract", str(work)]) == 2
    assert "inpaint/masks: a symbolic link" in _one_error_line(capsys)


def test_a_linked_mesh_file_is_replaced_not_written_through(tmp_path):
    work, precious = _trained(tmp_path / "w", iters=0), tmp_path / "precious.ply"
    precious.write_text("keep me")
    (work / "mesh.ply").symlink_to(precious)
    assert main(["--progress", "quiet", "extract", str(work), "--resolution", "16", "--keep-unseen",
                 "--field-only"]) == 0
    assert precious.read_text() == "keep me"
    assert not (work / "mesh.ply").is_symlink() and (work / "mesh.ply").stat().st_size > 0


def _holder_pid(work: Path) -> int | None:
    try:
        return json.loads((work / LOCK_FILE).read_text())["pid"]
    except (OSError, ValueError, KeyError):
        return None


def test_a_second_writer_is_told_who_holds_the_folder_and_a_killed_holder_frees_it(tmp_path, capsys):
    work = _trained(tmp_path / "w")
    holder = subprocess.Popen([sys.executable, "-m", "o2recon_core", "--progress", "quiet", "train", str(work),
                               "--resume", "--iters", "1000000", *SETS], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 120
        while _holder_pid(work) != holder.pid:
            assert holder.poll() is None and time.monotonic() < deadline, "the holder never took the lock"
            time.sleep(0.1)
        for argv in (["train", str(work), "--resume", *SETS], ["extract", str(work)]):
            assert main(["--progress", "quiet", *argv]) == 2
            err = _one_error_line(capsys)
            assert err.startswith(f"error: {work}: in use by pid {holder.pid} (") and " train " in err, err
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with claim_work_folder(work):  # the kernel dropped the dead holder's lock
        assert _holder_pid(work) == os.getpid()
        with claim_work_folder(work):  # claims nest within a process
            pass
        assert _holder_pid(work) == os.getpid()
    assert (work / LOCK_FILE).read_text() == ""  # released: names nobody


def test_extract_refuses_a_checkpoint_trained_on_other_views(tmp_path, capsys):
    work = _trained(tmp_path / "a", n_views=3)  # object A's checkpoint ...
    sphere_views(n_views=4, width=16, height=12).save(work)  # ... beside object B's views
    assert main(["--progress", "quiet", "extract", str(work), "--resolution", "16"]) == 2
    err = _one_error_line(capsys)
    assert err.startswith(f"error: {checkpoint_path(work)}: not trained on these views: it was trained on 3 frames "
                          "(0, 1, 2), this run has 4 frames"), err
    assert not (work / "mesh.ply").exists()


def test_training_a_trained_folder_again_needs_resume_or_force(small_scene, tmp_path, capsys):
    work = _trained(tmp_path / "w", iters=3)
    config_json = (work / "train" / "config.json").read_bytes()
    for argv in (["train", str(work), "--iters", "1", *SETS],
                 ["run", str(small_scene), "--object", "4", "--work", str(work), "--no-inpaint", "--iters", "1", *SETS]):
        assert main(["--progress", "quiet", *argv]) == 2
        err = _one_error_line(capsys)
        assert err.startswith(f"error: {checkpoint_path(work)}: this work folder is trained already") and \
            "--resume" in err and "--force" in err, err
        assert load_checkpoint_state(checkpoint_path(work))["iteration"] == 3  # nothing written
        assert (work / "train" / "config.json").read_bytes() == config_json and (work / "views.json").is_file()
    with pytest.raises(SystemExit):  # one or the other
        main(["train", str(work), "--resume", "--force"])
    capsys.readouterr()
    assert main(["--progress", "quiet", "train", str(work), "--iters", "1", "--force", *SETS]) == 0
    assert load_checkpoint_state(checkpoint_path(work))["iteration"] == 1  # started over


def test_temporary_files_a_kill_left_are_removed_on_the_next_run(tmp_path):
    work = _trained(tmp_path / "w")
    left = [work / "train" / ".checkpoint.pt.k2j4x.tmp.pt", work / ".views.npz.a8f0q.tmp.npz",
            work / "inpaint" / "masks" / ".3.png.zz1.tmp.png"]
    for path in left:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"half a file")
    other = work / "object-7"  # a work folder of its own inside: its holder cleans it
    other.mkdir()
    (other / LOCK_FILE).touch()
    (other / ".mesh.ply.q.tmp.ply").write_bytes(b"being written")
    assert main(["--progress", "quiet", "train", str(work), "--resume", "--iters", "3", *SETS]) == 0
    assert not any(path.exists() for path in left)
    assert (other / ".mesh.ply.q.tmp.ply").exists()


def test_nested_claims_of_different_folders_do_not_wait_on_each_other(tmp_path):
    parent, child = tmp_path / "scene", tmp_path / "scene" / "object-3"

    def claim_in_a_child_process(folder: Path) -> subprocess.CompletedProcess:
        code = f"from o2recon_core.workfolder import claim_work_folder\nwith claim_work_folder({str(folder)!r}): print('claimed')"
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)

    with claim_work_folder(parent):  # run-scene's folder here, one object's in its own process
        assert claim_in_a_child_process(child).stdout.strip() == "claimed"
        taken = claim_in_a_child_process(parent)
        assert taken.returncode != 0 and f"in use by pid {os.getpid()}" in taken.stderr


def test_views_a_kill_cut_in_half_are_not_taken_for_whole(tmp_path, monkeypatch):
    import o2recon_core.views as views_module
    from o2recon_core.views import ObjectViews

    sphere_views(n_views=3, width=16, height=12).save(tmp_path)
    assert ObjectViews.saved_in(tmp_path)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stands in for a SIGKILL while views.npz is written

    monkeypatch.setattr(views_module, "save_npz", killed)
    with pytest.raises(KeyboardInterrupt):
        sphere_views(n_views=4, width=16, height=12).save(tmp_path)
    assert not ObjectViews.saved_in(tmp_path)  # so `run --resume` makes them again instead of mixing two saves


def test_run_run_scene_and_benchmark_refuse_a_folder_another_process_holds(small_scene, tmp_path, capsys):
    work = tmp_path / "w"
    code = ("import sys, time\nfrom o2recon_core.workfolder import claim_work_folder\n"
            f"with claim_work_folder({str(work)!r}):\n    print('held', flush=True)\n    time.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for argv in (["run", str(small_scene), "--object", "4", "--work", str(work), "--no-inpaint"],
                     ["run-scene", str(small_scene), "--work", str(work), "--no-inpaint"],
                     ["benchmark", "--suite", "small", "--out", str(work)]):
            assert main(["--progress", "quiet", *argv]) == 2, argv
            assert f"in use by pid {holder.pid} (" in _one_error_line(capsys)
        assert sorted(p.name for p in work.iterdir()) == [LOCK_FILE]  # nothing written beside it
    finally:
        holder.kill()
        holder.wait()
