"""Installation without a terminal: the built zip with its wheels, and *Set Up the Core*.

The zip is installed into a throw-away Blender user folder (BLENDER_USER_RESOURCES) by a bpy
process that cannot see this environment's site-packages (only bpy and numpy, as in Blender),
so OpenCV and Pillow can only come from the zip's wheels. The set-up builds a real virtual
environment from pip's configured index; the rest checks its logic without pip.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from o2recon_blender.io.core_env import (EnvTask, Step, core_source, env_python, pip_env, pip_progress, probe_step,
                                         setup_steps)

REPO = Path(__file__).resolve().parents[1]

INSTALL = textwrap.dedent("""\
    import json, sys
    sys.path.insert(0, sys.argv[1])  # bpy and numpy only: nothing else of the test's environment
    import bpy
    import addon_utils  # on the path once bpy is imported
    assert bpy.ops.extensions.package_install_files(filepath=sys.argv[2], repo="user_default",
                                                    enable_on_install=True) == {"FINISHED"}
    import cv2, PIL
    from o2recon_core.scan import open_scene
    scene = open_scene(sys.argv[3])
    height, width, _ = scene.color(scene.frame_ids[0]).shape  # decoded by the bundled OpenCV/Pillow
    print(json.dumps({"enabled": addon_utils.check("bl_ext.user_default.o2recon")[1],
                      "cv2": cv2.__file__, "PIL": PIL.__file__, "core": __import__("o2recon_core").__file__,
                      "setup_op": hasattr(bpy.ops.o2recon, "setup_core"), "frames": len(scene.frame_ids),
                      "width": width}))
""")


def _isolated_site(tmp_path: Path) -> Path:
    """A folder with links to bpy and numpy (what Blender brings), nothing else."""
    import importlib.util

    site = tmp_path / "site"
    site.mkdir()
    packages = Path(importlib.util.find_spec("bpy").submodule_search_locations[0]).parent
    for name in ("bpy", "numpy", "numpy.libs"):
        if (packages / name).exists():
            (site / name).symlink_to(packages / name)
    return site


@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")
def test_built_zip_installs_with_its_wheels(tmp_path: Path, small_scene: Path):
    build = _load_build_script()
    platform = build.this_platform()
    if platform not in build.PLATFORMS:
        pytest.skip(f"no wheels are bundled for {platform}")
    out = tmp_path / "dist"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "build_extension.py"), "--platform", platform,
                           "--out", str(out), "--stage", str(tmp_path / "stage")], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (archive,) = out.glob("o2recon-*.zip")
    build_s = time.monotonic() - t0
    import zipfile

    names = zipfile.ZipFile(archive).namelist()
    assert {n.split("/")[-1].split("-")[0] for n in names if n.startswith("wheels/")} == {
        "opencv_python_headless", "pillow"}
    assert [n for n in names if n.startswith("core-wheel/o2recon-")], names  # what Set Up the Core installs
    assert not [n for n in names if n.startswith(("tests/", "build/", "docs/")) or ".egg-info" in n]

    user = tmp_path / "blender-user"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user), "PYTHONPATH": ""}
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-S", "-c", INSTALL, str(_isolated_site(tmp_path)), str(archive),
                           str(small_scene)], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["enabled"] and got["setup_op"] and got["frames"] > 0 and got["width"] > 0
    for module in ("cv2", "PIL"):  # from the zip's wheels, in the temporary user folder only
        assert Path(got[module]).is_relative_to(user / "extensions" / ".local"), got
    assert Path(got["core"]).is_relative_to(user / "extensions" / "user_default" / "o2recon"), got
    print(f"\nbuild {build_s:.0f} s, zip {archive.stat().st_size / 1e6:.1f} MB, install {time.monotonic() - t0:.0f} s")


def _load_build_script():
    spec = importlib.util.spec_from_file_location("build_extension", REPO / "scripts" / "build_extension.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_setup_creates_a_working_core_environment(tmp_path: Path):
    """A real venv, the core and CPU torch from pip's configured index, then the core runs in it."""
    env_dir = tmp_path / "core env é"  # a space and an accent, as user folders have
    torch_version = "2.13.0"  # the CPU build CI's index has on local disk
    steps = setup_steps(env_dir, "cpu", torch_version=torch_version, source=core_source(REPO))
    assert [s.label for s in steps] == ["Creating the environment", "Updating pip", "Installing the core and torch",
                                        "Checking the core"]
    t0 = time.monotonic()
    task = EnvTask(steps).start()
    labels = set()
    while task.poll():  # as the preferences' timer does
        labels.add(task.label)
        time.sleep(0.2)
    elapsed = time.monotonic() - t0
    assert task.ok, task.message
    assert task.result["torch"].startswith(torch_version) and task.result["cuda"] is None
    assert "torch" in task.message and "CPU" in task.message
    assert labels >= {"Installing the core and torch", "Checking the core"}
    # The environment stands alone: no PYTHONPATH, another folder, the core installed into it.
    python = env_python(env_dir)
    code = ("import o2recon_core, torch, cv2, trimesh, scipy, skimage, manifold3d, PIL; "
            "from o2recon_core.cli import main; print(float(torch.ones(3).sum())); print(o2recon_core.__file__)")
    proc = subprocess.run([str(python), "-c", code], capture_output=True, text=True, env=pip_env(), cwd=tmp_path,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    total, core_file = proc.stdout.strip().split("\n")
    assert Path(core_file).is_relative_to(env_dir) and float(total) == 3.0
    print(f"\nset-up {elapsed:.0f} s")


def test_a_failing_step_ends_the_task_with_its_last_error_line(tmp_path: Path):
    ok = Step("One", [sys.executable, "-c", "print('Progress 5 of 10'); print('fine')"])
    bad = Step("Two", [sys.executable, "-c",
                       "import sys; print('ERROR: no such package', file=sys.stderr); sys.exit(1)"])
    never = Step("Three", [sys.executable, "-c", "open(r'%s', 'w')" % (tmp_path / "ran")])
    task = EnvTask([ok, bad, never]).start()
    assert not task.wait(timeout=60)
    assert task.message == "Two: ERROR: no such package" and not (tmp_path / "ran").exists()


def test_cancel_returns_at_once_and_stops_the_step(tmp_path: Path):
    loop = "import time\nfor i in range(600):\n    print('Progress', i, 'of 600', flush=True); time.sleep(0.1)"
    slow = Step("Slow", [sys.executable, "-c", loop])
    task = EnvTask([slow]).start()
    deadline = time.monotonic() + 30
    while task.fraction == 0.0 and time.monotonic() < deadline:
        task.poll()
        time.sleep(0.05)
    assert 0.0 < task.fraction < 1.0  # pip's raw progress moves the bar
    t0 = time.monotonic()
    task.cancel()
    assert time.monotonic() - t0 < 0.5
    assert not task.wait(timeout=30) and task.message == "Slow: cancelled"


def test_probe_reports_torch_and_refuses_cpu_torch_for_cuda(tmp_path: Path):
    task = EnvTask([probe_step(sys.executable)]).start()
    assert task.wait(timeout=120), task.message
    assert task.result["torch"] and sys.executable in task.message
    if task.result["cuda"] is None:  # this torch is a CPU build: a CUDA set-up must not pass
        task = EnvTask([probe_step(sys.executable, "cuda")]).start()
        assert not task.wait(timeout=120) and "CPU-only build" in task.message
    missing = EnvTask([probe_step(str(tmp_path / "no-python"))]).start()
    assert not missing.wait(timeout=30) and "no-python" in missing.message


def test_steps_reuse_an_environment_and_name_a_torch_index(tmp_path: Path):
    fresh = setup_steps(tmp_path / "env", "cuda", torch_index="file:///somewhere/cu", source=REPO)
    assert fresh[0].argv[1:3] == ["-m", "venv"]
    install = fresh[2].argv
    assert install[install.index("--extra-index-url") + 1] == "file:///somewhere/cu" and "torch" in install
    assert fresh[-1].argv[-1] == "cuda"
    assert all("PYTHONPATH" not in s.env for s in fresh[:-1])  # pip never sees the caller's paths
    python = env_python(tmp_path / "env")
    python.parent.mkdir(parents=True)
    python.write_text("")
    assert setup_steps(tmp_path / "env", source=REPO)[0].label == "Updating pip"
    with pytest.raises(Exception, match="torch build"):
        setup_steps(tmp_path / "env", "rocm", source=REPO)


def test_core_source_prefers_the_built_wheel(tmp_path: Path):
    assert core_source(REPO) == REPO  # a checkout: pip builds it from pyproject.toml
    with pytest.raises(Exception, match="core-wheel"):
        core_source(tmp_path)
    (tmp_path / "core-wheel").mkdir()
    wheel = tmp_path / "core-wheel" / "o2recon-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"")
    assert core_source(tmp_path) == wheel


def test_pip_progress_lines():
    assert pip_progress("Progress 512 of 2048") == 0.25
    assert pip_progress("Progress 5 of 0") is None and pip_progress("Collecting torch") is None
