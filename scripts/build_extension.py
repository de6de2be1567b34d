"""Build the extension's zip, one per platform, with the wheels Blender's own Python needs.

    python scripts/build_extension.py [--platform linux-x64 ...] [--out dist] [--blender BLENDER]

Blender's Python reads the scan itself (the core's numpy-only scan readers), which needs OpenCV
and Pillow; Blender bundles numpy but neither of those. So:

1. `pip download` the binary wheels of `BLENDER_WHEELS` for Blender's Python (3.11) and each
   platform into `wheels/<platform>/` (gitignored; kept between builds), at the versions this
   environment runs the tests with.
2. Stage the checkout's files (`git ls-files`) in `build/extension/`, with those wheels, a wheel
   of the core in `core-wheel/` (what *Set Up the Core* installs into the core's own Python),
   and a manifest that lists the wheels and platforms. The checkout's own manifest lists none,
   so the checkout still works as an extension folder while developing.
3. Validate and build with Blender's extension tool, `--split-platforms`: one zip per platform
   with only that platform's wheels (`blender --command extension build` with `--blender`,
   else the same tool from the `bpy` module, run by this Python).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import os
import platform
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from o2recon_blender.io.core_env import CORE_WHEEL_DIR  # noqa: E402  (the folder Set Up the Core installs from)

MANIFEST = "blender_manifest.toml"
STAGE = REPO / "build" / "extension"  # the default; --stage elsewhere
WHEELS = REPO / "wheels"

#: Blender 4.2 to 5.0 run Python 3.11.
BLENDER_PYTHON = "3.11"

#: Blender's platform names and the pip platform tags whose wheels run there. macOS 13 is the
#: oldest system OpenCV's current wheels are built for.
PLATFORMS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_13_0_arm64",),
    "macos-x64": ("macosx_13_0_x86_64",),
}

#: What Blender's Python needs beyond what Blender bundles (numpy), for the scan readers.
BLENDER_WHEELS = ("opencv-python-headless", "pillow")



class BuildError(Exception):
    """A step of the build failed; the message says which and why."""


def this_platform() -> str:
    """This machine as a Blender platform name (linux-x64, macos-arm64, windows-x64...)."""
    system = {"darwin": "macos"}.get(platform.system().lower(), platform.system().lower())
    machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64"}.get(platform.machine().lower(),
                                                                          platform.machine().lower())
    return f"{system}-{machine}"


def pinned() -> list[str]:
    """`BLENDER_WHEELS` at the versions installed here: the versions the tests ran with."""
    pins = []
    for name in BLENDER_WHEELS:
        try:
            pins.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            raise BuildError(f"{name} is not installed in {sys.executable}; run scripts/setup.sh") from None
    return pins


def _run(argv: list[str], what: str, env: dict[str, str] | None = None) -> None:
    proc = subprocess.run(argv, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise BuildError(f"{what} failed (exit status {proc.returncode}):\n{tail}")


def _key(name: str, version: str) -> tuple[str, str]:
    """A project and version as wheel file names spell them, to match pins with files."""
    return re.sub(r"[-_.]+", "_", name).lower(), version


def download_wheels(platform_name: str, pins: list[str]) -> list[Path]:
    """The pinned wheels for one platform, downloaded unless already in `wheels/<platform>/`."""
    dest = WHEELS / platform_name
    dest.mkdir(parents=True, exist_ok=True)
    tags = [arg for tag in PLATFORMS[platform_name] for arg in ("--platform", tag)]
    _run([sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
          "--python-version", BLENDER_PYTHON, *tags, "--dest", str(dest), *pins],
         f"downloading {', '.join(pins)} for {platform_name}")
    wanted = {_key(*pin.split("==")) for pin in pins}
    wheels = sorted(p for p in dest.glob("*.whl") if _key(*p.name.split("-")[:2]) in wanted)
    if len(wheels) != len(pins):
        raise BuildError(f"{dest}: expected one wheel per pin of {pins}, found {[p.name for p in wheels]}")
    return wheels


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stage(wheels: dict[str, list[Path]], into: Path = STAGE) -> Path:
    """`into`: the checkout's files, the wheels, the core's wheel, the full manifest."""
    if into.exists():
        previous = (into / MANIFEST).is_file() and (into / CORE_WHEEL_DIR).is_dir()
        if into.resolve() in (REPO, *REPO.parents) or (any(into.iterdir()) and not previous):
            raise BuildError(f"{into}: not empty and not an earlier stage; give --stage a new folder")
        shutil.rmtree(into)
    proc = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"{REPO}: the build stages the files of a git checkout (git ls-files: {proc.stderr.strip()})")
    for rel in filter(None, proc.stdout.split("\0")):
        if rel != MANIFEST and (REPO / rel).is_file():
            _link_or_copy(REPO / rel, into / rel)
    listed = []
    for platform_name, paths in wheels.items():
        for path in paths:
            rel = f"wheels/{platform_name}/{path.name}"
            _link_or_copy(path, into / rel)
            listed.append(f"./{rel}")
    # From the stage, not the checkout: setuptools keeps stale files in its build/ folder.
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--wheel-dir", str(into / CORE_WHEEL_DIR), str(into)],
         "building the core's wheel")
    (into / MANIFEST).write_text(manifest_with(sorted(wheels), listed), encoding="utf-8")
    return into


def manifest_with(platforms: list[str], wheels: list[str]) -> str:
    """The checkout's manifest with `platforms` and `wheels` (top-level keys: before any table)."""
    text = (REPO / MANIFEST).read_text(encoding="utf-8")
    first_table = re.search(r"^\[", text, flags=re.MULTILINE)
    at = first_table.start() if first_table else len(text)
    quoted = lambda items: "[\n" + "".join(f'  "{i}",\n' for i in items) + "]\n"  # noqa: E731
    out = text[:at] + f"platforms = {quoted(platforms)}wheels = {quoted(wheels)}\n" + text[at:]
    tomllib.loads(out)  # a broken manifest fails here, not in Blender
    return out


def extension_tool(blender: str | None) -> list[str]:
    """How to run Blender's extension command line: the Blender binary, or the bpy module's copy."""
    if blender:
        return [blender, "--factory-startup", "--command", "extension"]
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("neither --blender nor the bpy module: cannot find Blender's extension tool")
    found = sorted(Path(spec.submodule_search_locations[0]).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"{spec.submodule_search_locations[0]}: no blender_ext.py in the bpy module")
    return [sys.executable, str(found[-1])]


def build(platforms: list[str], out: Path, blender: str | None = None, into: Path = STAGE) -> list[Path]:
    """Download, stage, validate and build: one zip per platform in `out`."""
    unknown = sorted(set(platforms) - set(PLATFORMS))
    if unknown:
        raise BuildError(f"unknown platform {', '.join(unknown)}; known: {', '.join(PLATFORMS)}")
    pins = pinned()
    source = stage({p: download_wheels(p, pins) for p in platforms}, into)
    tool = extension_tool(blender)
    env = {**os.environ, "PYTHONPATH": ""}
    _run([*tool, "validate", str(source)], "validating the extension", env)
    out.mkdir(parents=True, exist_ok=True)
    _run([*tool, "build", "--source-dir", str(source), "--output-dir", str(out), "--split-platforms"],
         "building the extension", env)
    version = tomllib.loads((REPO / MANIFEST).read_text(encoding="utf-8"))["version"]
    zips = [out / f"o2recon-{version}-{p.replace('-', '_')}.zip" for p in platforms]
    missing = [z.name for z in zips if not z.is_file()]
    if missing:
        raise BuildError(f"{out}: the extension tool did not write {', '.join(missing)}")
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                        help="repeatable; default: all of " + ", ".join(PLATFORMS))
    parser.add_argument("--out", type=Path, default=REPO / "dist", help="where the zips go (default dist/)")
    parser.add_argument("--stage", type=Path, default=STAGE, help="the staging folder (default build/extension/)")
    parser.add_argument("--blender", help="a Blender binary whose extension command builds (default: the bpy module's)")
    args = parser.parse_args(argv)
    try:
        zips = build(args.platform or list(PLATFORMS), args.out, args.blender, args.stage)
    except BuildError as exc:
        print(f"build_extension: {exc}", file=sys.stderr)
        return 1
    for path in zips:
        print(f"{path}  {path.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
