"""Simulated sketches at every level: exact (the hidden part itself), tidy (near the hidden
silhouette) and rough (offset, thin parts missed, spill of 5-10 % of the object's width), on drawn
masks and on a generated scene."""

import numpy as np
import pytest

from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.inpaint.morphology import mask_iou
from o2recon_core.inpaint.sketch import exact_sketch, hidden_masks, rough_sketch, simulate_sketches, tidy_sketch
from sketch_helpers import most_hidden_frames

H, W = 120, 160
SEAT = (slice(20, 36), slice(40, 120))  # 80 px wide: the object's width
LEG_ROWS = slice(36, 100)
LEG_COLS = (slice(42, 45), slice(115, 118), slice(60, 63), slice(97, 100))  # 3 px wide legs


def chair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(visible, amodal, legs): a seat with four thin legs, the seat's top rows seen, the rest hidden."""
    amodal = np.zeros((H, W), bool)
    amodal[SEAT] = True
    legs = np.zeros_like(amodal)
    for cols in LEG_COLS:
        legs[LEG_ROWS, cols] = True
    amodal |= legs
    visible = np.zeros_like(amodal)
    visible[20:24, 40:120] = True
    return visible, amodal, legs


def distance_outside(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


@pytest.mark.parametrize("seed", range(5))
def test_rough_sketches_miss_thin_parts_and_spill_while_tidy_ones_trace_them(seed: int) -> None:
    visible, amodal, legs = chair()
    hidden = amodal & ~visible
    width = 80.0
    far_legs = legs & (np.arange(H)[:, None] >= 36 + 0.25 * width)  # leg more than a quarter width below the seat
    tidy = tidy_sketch(visible, amodal, np.random.default_rng(seed))
    rough = rough_sketch(visible, amodal, np.random.default_rng(seed))
    assert tidy[far_legs].mean() > 0.9  # the careful person traces the legs
    assert rough[far_legs].mean() < 0.2  # the hurried one strokes the seat and misses them
    # spill: part of the rough stroke lies 5-10 % of the width (plus the brush, offset, wobble) outside
    reach = distance_outside(hidden)[rough]
    assert 0.05 * width <= reach.max() <= 1.4 * (0.10 * width + 0.02 * W) + 0.05 * width + 2
    assert (rough & ~amodal).sum() > 0.15 * rough.sum()


def test_rough_sketch_is_deterministic_from_the_seed_and_strokes_a_thin_only_hidden_part() -> None:
    visible, amodal, legs = chair()
    a = rough_sketch(visible, amodal, np.random.default_rng(3))
    np.testing.assert_array_equal(a, rough_sketch(visible, amodal, np.random.default_rng(3)))
    assert not np.array_equal(a, rough_sketch(visible, amodal, np.random.default_rng(4)))
    only_legs = amodal & ~legs  # everything but the legs is seen: nothing thick is hidden
    stroke = rough_sketch(only_legs, amodal, np.random.default_rng(0))
    assert stroke[legs].mean() > 0.5  # a person still strokes over them, roughly
    assert not rough_sketch(amodal, amodal, np.random.default_rng(0)).any()  # nothing hidden, nothing drawn


def test_exact_sketch_is_the_hidden_part_and_the_default_trim_leaves_it(small_scene) -> None:
    """What a careful user paints: the amodal mask less the visible one, legs and all, on drawn masks
    and through `simulate_sketches` on a generated scene's frames. The default trim takes nothing
    off its outline there: the few pixels where the 160 px frame sees background are the
    silhouette's own edge (the amodal mask is resampled from the label image), not a brush's reach."""
    from o2recon_core.inpaint.trim import trim_sketches
    from o2recon_core.objects import list_objects, load_object_views
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.groundtruth import amodal_masks

    visible, amodal, legs = chair()
    np.testing.assert_array_equal(exact_sketch(visible, amodal, np.random.default_rng(0)), amodal & ~visible)
    scene = open_scene(small_scene)
    for obj in [o for o in list_objects(scene) if o.usable and (o.occlusion or 0) >= 0.2][:3]:
        views = load_object_views(scene, obj.id)
        amodal = amodal_masks(scene, obj.id, views.frame_ids)
        frames = most_hidden_frames(views, amodal)
        sketches = simulate_sketches(views, amodal, frames, seed=3, level="exact")
        assert list(sketches) == frames
        for frame, sketch in sketches.items():
            i = views.frame_ids.index(frame)
            np.testing.assert_array_equal(sketch, hidden_masks(views.visible_masks[i], amodal[i]))
        trim = trim_sketches(views, sketches, "spill", InpaintConfig().sketch_trim, 0.05)
        assert trim.radius_px == 0, (obj.label, trim.background_px)
        for frame, sketch in sketches.items():
            assert trim.sketches[frame].sum() >= 0.95 * sketch.sum(), (obj.label, frame)


def test_sketch_level_setting_is_checked() -> None:
    InpaintConfig(sketch_level="rough").validate()
    InpaintConfig(sketch_level="exact").validate()
    with pytest.raises(ConfigError, match="sketch_level"):
        InpaintConfig(sketch_level="sloppy").validate()


def test_both_levels_on_a_generated_scene(small_scene) -> None:
    """Same frames at both levels; rough's IoU with the hidden part lower than tidy's, in a band."""
    from o2recon_core.objects import list_objects, load_object_views
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.groundtruth import amodal_masks

    scene = open_scene(small_scene)
    ious = {"tidy": [], "rough": []}
    for obj in [o for o in list_objects(scene) if o.usable and (o.occlusion or 0) >= 0.2][:3]:
        views = load_object_views(scene, obj.id)
        amodal = amodal_masks(scene, obj.id, views.frame_ids)
        frames = most_hidden_frames(views, amodal)
        levels = {level: simulate_sketches(views, amodal, frames, seed=0, level=level) for level in ious}
        assert levels["tidy"].keys() == levels["rough"].keys()
        for level, sketches in levels.items():
            for frame, sketch in sketches.items():
                i = views.frame_ids.index(frame)
                ious[level].append(mask_iou(sketch, amodal[i] & ~views.visible_masks[i]))
    tidy, rough = np.mean(ious["tidy"]), np.mean(ious["rough"])
    assert len(ious["rough"]) >= 4
    assert rough < tidy - 0.05 and 0.3 < rough < 0.7, (tidy, rough)
    with pytest.raises(O2ReconError, match="sketch level"):
        simulate_sketches(views, amodal, frames, seed=0, level="sloppy")


def test_simulate_sketch_takes_a_level_on_the_command_line() -> None:
    from o2recon_core.cli import _inpaint_flags, build_parser

    parse = build_parser().parse_args
    common = ["run", "scene", "--object", "1", "--work", "w"]
    assert _inpaint_flags(parse(common + ["--simulate-sketch", "rough"]))["inpaint.sketch_level"] == "rough"
    assert _inpaint_flags(parse(common + ["--simulate-sketch", "exact"]))["inpaint.sketch_level"] == "exact"
    plain = parse(common + ["--simulate-sketch"])
    assert plain.simulate_sketch is True and "inpaint.sketch_level" not in _inpaint_flags(plain)
    assert parse(common).simulate_sketch is False
    with pytest.raises(SystemExit):
        parse(common + ["--simulate-sketch", "sloppy"])


def test_the_benchmark_runs_the_pipeline_on_exact_sketches() -> None:
    from o2recon_core.benchmark.inputs import sketch_file
    from o2recon_core.benchmark.methods import METHODS, level_name

    assert level_name("o2recon", "tidy") == "o2recon" and level_name("o2recon", "exact") == "o2recon@exact"
    assert METHODS["o2recon@exact"].sketch_level == "exact" and METHODS["o2recon@rough"].sketch_level == "rough"
    assert sketch_file("exact") == "sketches-exact.npz" and sketch_file("tidy") == "sketches.npz"
