"""Focused checks of the in-painting stage's parts: prompts, morphology, backends, repeat-and-select."""

import json

import numpy as np
import pytest

from o2recon_core.errors import ModelError
from o2recon_core.inpaint.backends import ClassicalInpainter, Inpainter, square_crop_box, validate_model_folder
from o2recon_core.inpaint.depth import depth_to_grey, grey_to_depth, inpaint_depth, select_sample
from o2recon_core.inpaint.morphology import dilate, majority, mask_iou, min_filter, scaled_kernel, shrink_outline
from o2recon_core.inpaint.prompts import article, color_prompt, depth_prompt


@pytest.mark.parametrize("label, prompt", [
    ("chair", "a chair"), ("armchair", "an armchair"), ("ottoman", "an ottoman"), ("office_chair", "an office chair"),
    ("umbrella", "an umbrella"), ("unicycle", "a unicycle"), ("hour glass", "an hour glass"), ("table", "a table"),
])
def test_prompts_use_the_right_article(label, prompt):
    assert depth_prompt(label) == prompt
    assert color_prompt(label) == prompt + ", no background"


def test_article_of_empty_word():
    assert article("") == "a"


def test_majority_keeps_blobs_drops_specks_and_fills_pinholes():
    m = np.zeros((20, 20), bool)
    m[5:12, 5:12] = True
    m[8, 8] = False  # pinhole
    m[2, 17] = True  # isolated speck
    out = majority(m, 5)
    assert out[8, 8] and not out[2, 17]
    assert out[5:12, 5:12][1:-1, 1:-1].all()
    assert not out[5, 5]  # a convex corner has only 4 of 9: release behaviour


def test_dilate_grows_by_kernel_radius_and_min_filter_spreads_nearest_depth():
    m = np.zeros((21, 21), bool)
    m[10, 10] = True
    grown = dilate(m, (5, 5, 3))
    assert grown.sum() == 11 * 11  # radius 2 + 2 + 1
    z = np.full((21, 21), 9.0, np.float32)
    z[10, 10], z[10, 11] = 1.0, 2.0
    spread = min_filter(z, (3,))
    assert spread[9, 11] == 1.0 and spread[10, 12] == 2.0 and spread[0, 0] == 9.0


def test_scaled_kernel_keeps_the_release_sizes_at_640_and_scales_down():
    assert scaled_kernel(5, 640) == 5 and scaled_kernel(3, 640) == 3
    assert scaled_kernel(5, 320) == 3 and scaled_kernel(5, 160) == 1
    assert scaled_kernel(5, 1280) == 9
    assert scaled_kernel(5, 160, None) == 5


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    b = a.copy()
    a[:2], b[1:3] = True, True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(a & False, b & False) == 1.0


def test_classical_fill_uses_only_object_pixels_and_stays_inside_the_mask():
    image = np.zeros((40, 40, 3), np.uint8)
    image[10:30, 5:20] = (200, 100, 50)  # object; the right half is hidden
    mask = np.zeros((40, 40), bool)
    mask[10:30, 20:32] = True
    out = ClassicalInpainter().inpaint(image, mask, "a box", seed=0)
    np.testing.assert_array_equal(out[~mask], image[~mask])
    # filled from the object, not faded towards the black surround
    assert np.abs(out[mask].astype(int) - (200, 100, 50)).max() <= 4


def test_classical_fill_with_no_source_leaves_zeros():
    grey = np.zeros((10, 10), np.uint8)
    mask = np.ones((10, 10), bool)
    assert not ClassicalInpainter().inpaint(grey, mask, "", 0).any()


def test_inpainter_rejects_wrong_inputs():
    with pytest.raises(ValueError, match="uint8"):
        ClassicalInpainter().inpaint(np.zeros((4, 4), np.float32), np.ones((4, 4), bool), "", 0)
    with pytest.raises(ValueError, match="mask"):
        ClassicalInpainter().inpaint(np.zeros((4, 4), np.uint8), np.ones((5, 4), bool), "", 0)


class _SeededHoles(Inpainter):
    """Fills with grey 100 but leaves a seed-dependent number of mask pixels at 0."""

    name = "fake"

    def __init__(self, holes: dict[int, int]) -> None:
        self.holes, self.seeds = holes, []

    def _fill(self, image, mask, prompt, seed):
        self.seeds.append(seed)
        out = image.copy()
        vv, uu = np.nonzero(mask)
        out[vv, uu] = 100
        k = self.holes[seed]
        out[vv[:k], uu[:k]] = 0
        return out


def test_repeat_and_select_keeps_the_sample_with_the_largest_valid_area():
    depth = np.zeros((30, 30), np.float32)
    depth[5:25, 5:15] = 2.0
    visible = depth > 0
    sketch = np.zeros_like(visible)
    sketch[5:25, 15:25] = True
    backend = _SeededHoles({10: 40, 11: 3, 12: 25, 13: 3})
    result = inpaint_depth(depth, visible, sketch, backend, "a box", samples=4, seed=10, dilations=(3, 3))
    assert backend.seeds == [10, 11, 12, 13]  # every sample ran with its own seed
    assert result.chosen == 1  # the first of the two best
    assert result.valid_counts[1] == result.fill_mask.sum() - 3
    np.testing.assert_array_equal(result.depth[visible], 2.0)  # measured depth kept exactly
    full = 1.1 * 2.0
    assert result.depth[5:25, 15:25].max() == pytest.approx(100 / 255 * full, rel=1e-5)
    assert not result.depth[0].any()  # outside the fill region nothing appears


def test_select_sample_counts_only_the_region():
    region = np.zeros((3, 3), bool)
    region[0] = True
    a = np.zeros((3, 3), np.uint8)
    a[1:] = 9  # many non-zero pixels, but outside the region
    b = np.zeros((3, 3), np.uint8)
    b[0, 0] = 1
    assert select_sample([a, b], region) == (1, [0, 1])


def test_depth_grey_round_trip_and_measured_pixels_never_zero():
    depth = np.array([[0.0, 0.01, 2.0, 4.0]], np.float32)
    grey, full = depth_to_grey(depth)
    assert full == pytest.approx(4.4)
    assert grey[0, 0] == 0 and grey[0, 1] == 1 and grey[0, 3] == round(255 / 1.1)
    np.testing.assert_allclose(grey_to_depth(grey, full)[0, 2:], [2.0, 4.0], atol=full / 255)


def test_square_crop_box_covers_the_mask_and_stays_in_the_image():
    mask = np.zeros((48, 64), bool)
    mask[40:46, 58:63] = True
    x0, y0, side = square_crop_box(mask, 1.2)
    assert side == 48 and 0 <= x0 <= 64 - side and y0 == 0
    assert x0 <= 58 and x0 + side >= 63


def test_model_folder_validation_names_what_is_missing(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        validate_model_folder(tmp_path / "nope")
    with pytest.raises(ModelError, match="model_index.json"):
        validate_model_folder(tmp_path)
    index = {c: ["diffusers", "X"] for c in ("unet", "vae", "text_encoder", "tokenizer", "scheduler")}
    (tmp_path / "model_index.json").write_text(json.dumps(index))
    (tmp_path / "unet").mkdir()
    with pytest.raises(ModelError, match="scheduler, text_encoder, tokenizer, vae"):
        validate_model_folder(tmp_path)
    for c in ("vae", "text_encoder", "tokenizer", "scheduler"):
        (tmp_path / c).mkdir()
    (tmp_path / "unet" / "config.json").write_text('{"in_channels": 4}')
    with pytest.raises(ModelError, match="not an in-painting model"):
        validate_model_folder(tmp_path)


def test_fill_small_holes_fills_enclosed_pinholes_only():
    from o2recon_core.inpaint.morphology import fill_small_holes
    m = np.zeros((20, 20), bool)
    m[2:18, 2:18] = True
    m[5, 5] = m[10, 10] = m[10, 11] = False  # pinholes
    m[12:17, 5:10] = False  # a real 25 px opening
    m[0:2, 0:2] = False
    out = fill_small_holes(m, 4)
    assert out[5, 5] and out[10, 10] and out[10, 11]
    assert not out[12:17, 5:10].any() and not out[0, 0]
    np.testing.assert_array_equal(fill_small_holes(m, 0), m)


def test_shrink_outline_trims_the_outer_edge_but_not_where_the_part_meets_the_rest():
    whole = np.zeros((40, 40), bool)
    whole[5:35, 5:35] = True
    rest = np.zeros_like(whole)
    rest[5:15, 5:35] = True  # the visible upper part; the part is the lower 20 rows
    part = whole & ~rest
    out = shrink_outline(part, whole, 3)
    assert not (out & ~part).any()  # only ever removes
    cols, rows = np.flatnonzero(out[20]), np.flatnonzero(out[:, 20])
    assert (cols[0], cols[-1]) == (8, 31)  # 3 px off each side
    assert (rows[0], rows[-1]) == (15, 31)  # joined to the rest at row 15, 3 px off the bottom
    assert (shrink_outline(part, whole, 0) == part).all()
