"""The diffusers backend's real loading and in-painting code on a tiny random pipeline."""

import numpy as np
import pytest

pytest.importorskip("diffusers")
pytest.importorskip("transformers")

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
