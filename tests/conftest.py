"""Shared pytest fixtures: small generated scenes (session-scoped, built once per test run).

`small_scene` (seed 0, sensor noise on) and `small_scene_clean` (same geometry and camera path,
perfect depth and colour) are ScanNet export folders with ground truth under `gt/` and
`scene_meta.json`; see docs/synth.md. Treat them as read-only: they are shared by every test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from o2recon_core.synth import generate_scene


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("synth") / "scene0_noisy", seed=0, small=True, noise=True)


@pytest.fixture(scope="session")
def small_scene_clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("synth") / "scene0_clean", seed=0, small=True, noise=False)
