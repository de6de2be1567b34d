"""The diffusers backend's real loading and in-painting code on a tiny random pipeline."""

import numpy as np
import pytest

pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from sketch_helpers import most_hidden_frames  # noqa: E402
from tiny_diffusion import build_tiny_inpaint_pipeline  # noqa: E402

from o2recon_core.errors import ModelError  # noqa: E402
from o2recon_core.inpaint.backends import DiffusersInpainter, make_inpainter  # noqa: E402
from o2recon_core.inpaint.config import InpaintConfig  # noqa: E402

pytestmark = pytest.mark.diffusion


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return build_tiny_inpaint_pipeline(tmp_path_factory.mktemp("sd"))


def test_diffusers_backend_inpaints_colour_and_grey_only_inside_the_mask(tiny_model):
    backend = make_inpainter(InpaintConfig(backend="diffusers", model_path=tiny_model, device="cpu",
                                           diffusion_size=64, diffusion_steps=2, guidance_scale=1.0))
    assert isinstance(backend, DiffusersInpainter) and backend.name == "diffusers"
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)
    mask = np.zeros((40, 56), bool)
    mask[30:38, 44:54] = True  # near a corner: the square crop must stay valid
    out = backend.inpaint(image, mask, "a chair, no background", seed=3)
    assert out.shape == image.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[~mask], image[~mask])
    assert (out[mask] != image[mask]).any()
    again = backend.inpaint(image, mask, "a chair, no background", seed=3)
    np.testing.assert_array_equal(out, again)  # seeded
    grey = image[..., 0]
    g = backend.inpaint(grey, mask, "a chair", seed=1)
    assert g.shape == grey.shape and (g[~mask] == grey[~mask]).all()


def test_diffusers_backend_refuses_an_incomplete_folder(tiny_model, tmp_path):
    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(tiny_model, broken)
    shutil.rmtree(broken / "vae")
    with pytest.raises(ModelError, match="vae"):
        DiffusersInpainter(broken, device="cpu")


def _events(stream) -> list[dict]:
    import json

    return [json.loads(line) for line in stream.getvalue().splitlines()]


def test_every_denoising_step_is_reported_with_an_eta_and_the_stage_estimated_once(tiny_model):
    import io

    from o2recon_core.inpaint.cost import PROGRESS_STAGE, StepMeter
    from o2recon_core.progress import Reporter

    config = InpaintConfig(backend="diffusers", model_path=tiny_model, device="cpu", diffusion_size=64,
                           diffusion_steps=4, guidance_scale=1.0)
    backend = make_inpainter(config)
    stream = io.StringIO()
    backend.meter = StepMeter(Reporter("json", stream), config, "cpu", {"depth": 2, "colour": 3})
    backend.meter.start()
    image = np.random.default_rng(0).integers(0, 255, (40, 56, 3), dtype=np.uint8)
    mask = np.zeros((40, 56), bool)
    mask[10:30, 10:40] = True
    for seed in (0, 1):
        backend.inpaint(image[..., 0], mask, "a chair", seed)
    backend.meter.enter("colour", 1)  # the masks are known: one frame to colour, not three
    backend.inpaint(image, mask, "a chair, no background", 0)
    events = _events(stream)
    progress = [e for e in events if e["event"] == "progress"]
    assert {e["stage"] for e in progress} == {PROGRESS_STAGE}
    assert [e["step"] for e in progress] == list(range(13))
    assert [e["total"] for e in progress[:9]] == [20] * 9 and progress[-1]["total"] == 12  # refined
    assert all(e["eta_s"] is not None for e in progress[1:]) and progress[-1]["eta_s"] == 0
    assert progress[5]["message"] == "depth call 2/2, step 1/4"
    assert progress[-1]["message"] == "colour call 1/1, step 4/4"
    logs = [e["message"] for e in events if e["event"] == "log"]
    assert len(logs) == 1  # after the first call's timed steps, once
    line = logs[0]
    assert "s per denoising step at 64x64" in line and "2 depth + 3 colour calls x 4 steps = 20 steps" in line
    for setting in ("inpaint.diffusion_steps", "inpaint.diffusion_size", "inpaint.depth_samples",
                    "inpaint.depth_fill=depth", "--backend classical"):
        assert setting in line


@pytest.mark.slow
def test_the_stage_meters_a_diffusion_backend(tiny_model, tmp_path):
    import io

    from test_inpaint_stage import make_views

    from o2recon_core.inpaint import run_inpaint_stage, simulate_sketches
    from o2recon_core.inpaint.cost import PROGRESS_STAGE
    from o2recon_core.inpaint.stage import _depth_fill_names
    from o2recon_core.progress import Reporter

    views, amodal = make_views(6)
    sketches = simulate_sketches(views, amodal, most_hidden_frames(views, amodal), seed=0)
    config = InpaintConfig(backend="diffusers", model_path=tiny_model, device="cpu", diffusion_size=64,
                           diffusion_steps=2, guidance_scale=1.0, depth_samples=1)
    stream = io.StringIO()
    run_inpaint_stage(views, sketches, tmp_path, config, Reporter("json", stream), amodal)
    events = _events(stream)
    steps = [e for e in events if e["event"] == "progress" and e["stage"] == PROGRESS_STAGE]
    fills = len(_depth_fill_names(views, sketches, config))
    assert steps[0]["step"] == 0 and steps[0]["total"] == 2 * (len(sketches) * fills + len(views))
    assert steps[-1]["step"] == steps[-1]["total"] > 0 and steps[-1]["eta_s"] == 0
    assert any(e["message"].startswith("colour call") for e in steps)
    assert sum("s per denoising step" in e.get("message", "") for e in events if e["event"] == "log") == 1
