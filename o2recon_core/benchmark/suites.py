"""The benchmark's fixed suites: which generated scenes, which of their objects, how long to train.

A suite is data, not code: scene seeds, the generator's size and noise switches, the rule that
picks objects from each scene, the sketch seed and the iteration budget. The same suite always
gives the same scenes (the generator is seeded), hence the same objects (the rule is a pure
function of `list_objects`), hence the same numbers up to training non-determinism.

Object rule: objects that are `usable` (enough frames), have both ground-truth meshes, and are
at least `min_occlusion` hidden (the fraction of the amodal silhouette not visible, summed over
all frames, from `list_objects`); the most occluded come first, ties by id; at most
`objects_per_scene` per scene. A suite with `curved_per_scene` also takes that many of the most
occluded eligible curved objects (the generator's round and soft variants: a pouf, a turned lamp,
a cushioned sofa; `synth.curved_object_ids`) that are not among those already, so that a prior
that turns everything into boxes shows up as a loss.

`small` (for tests) and `ablation` run the paper's ablation ladder on small scenes at the suites'
budget; `full` (seeds 0-9 and the curved rooms of seeds 24, 26, 27, 29) and `fidelity` (the
first 10 objects) run the default `o2recon run` pipeline against TSDF on full-size scenes,
ScanNet's resolution, and check issue 11's rules (`acceptance.py`); `heldout` is issue 23's
held-out set (seeds 20-23, curved rooms) under `full`'s rule and methods, and no other suite uses
those seeds. Every suite runs its sketch-reading methods on both levels of simulated sketches
(tidy, and rough as `NAME@rough`); the checks use the tidy ones.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

from o2recon_core.benchmark.acceptance import Rules
from o2recon_core.benchmark.methods import DEFAULT_METHODS, rough_name
from o2recon_core.errors import ConfigError
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.objects import MIN_OCCLUSION, is_occluded

#: Iterations per object of the ladder suites (the fast preset's schedule scaled by `schedule_for`).
SUITE_ITERATIONS = 800

#: The ablation's single MLP in the suites: the cascade's widths and depth (4 + 2 layers of 64)
#: with the fine block's 6 bands, so v3 -> v4 isolates the cascade (coarse block first, fine
#: residual later) at equal cost. NeuS's own 8 x 256 (SDFConfig's default, what `o2recon train
#: --no-cascade` uses) costs 4-7x the cascade per iteration on CPU, and three such variants would
#: not fit the suites' budgets. The skip is a string so that it survives JSON (resume compares
#: settings).
MATCHED_PLAIN_SDF = {"field.sdf.plain_hidden": 64, "field.sdf.plain_layers": 6, "field.sdf.plain_skip": "3"}


@dataclass(frozen=True)
class SceneSpec:
    """One generated scene: `o2recon synth --seed SEED [--small]` with the sensor-noise model on."""

    seed: int
    small: bool
    noise: bool = True

    @property
    def name(self) -> str:
        return f"synth{'-small' if self.small else ''}-{self.seed:03d}"


@dataclass(frozen=True)
class Suite:
    name: str
    scenes: tuple[SceneSpec, ...]
    objects_per_scene: int
    min_objects: int  # the suite is refused (not silently shrunk) when fewer qualify
    min_occlusion: float
    #: Training iterations per object for the learned methods (fast preset); None keeps the preset's.
    iterations: int | None
    #: Further dotted Config settings of the fast preset's budget (e.g. rays per iteration).
    train_overrides: dict[str, Any]
    #: Surface samples per mesh when scoring (None: the evaluator's own cap). Fewer samples keep
    #: the nearest-neighbour queries of a poor reconstruction (far from every GT point) short.
    eval_max_points: int | None
    sketch_views: int  # how many views get a simulated sketch
    sketch_seed: int
    budget_s: int  # the wall-clock the suite is designed to fit on a 2-core CPU machine
    description: str
    methods: tuple[str, ...] = DEFAULT_METHODS  # what runs without --methods
    rules: Rules | None = None  # the acceptance checks its report ends with (None: none)
    #: Further objects per scene: the most occluded eligible curved ones not picked already.
    curved_per_scene: int = 0

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "Suite":
        """The suite `to_json` wrote (a preparation unit's process rebuilds its caller's suite,
        which a test may have changed from the registered one)."""
        rules = data.get("rules")
        return cls(**{**data, "scenes": tuple(SceneSpec(**s) for s in data["scenes"]),
                      "methods": tuple(data["methods"]), "train_overrides": dict(data["train_overrides"]),
                      "rules": None if rules is None else Rules(**rules)})


class Candidate(Protocol):
    """What the rule reads from `o2recon_core.objects.ObjectSummary`."""

    id: int
    occlusion: float | None
    usable: bool


def _suite(name: str, scenes: tuple[SceneSpec, ...], budget_s: int, what: str) -> Suite:
    """A suite with the settings both share: the 2 most occluded objects of each scene, every
    one required, the suites' budget and single MLP, meshes at the preset's 128^3."""
    return Suite(
        name=name, scenes=scenes, objects_per_scene=2, min_objects=2 * len(scenes), min_occlusion=MIN_OCCLUSION,
        iterations=SUITE_ITERATIONS, train_overrides=dict(MATCHED_PLAIN_SDF), eval_max_points=100_000,
        sketch_views=2, sketch_seed=0, budget_s=budget_s,
        description=f"{what}, every method, {SUITE_ITERATIONS} training iterations per object (fast preset), "
                    f"single-MLP ablation at the cascade's size, meshes at 128^3")


#: `o2recon run`'s own in-painting defaults: the pipeline suites' shared sketches are the ones the
#: default pipeline simulates for itself (same frames count, same seed).
_DEFAULT_INPAINT = InpaintConfig()


def _seed_ranges(seeds: tuple[int, ...]) -> str:
    """"0-9, 24-27": the seeds as runs of consecutive numbers."""
    runs: list[list[int]] = []
    for s in seeds:
        if runs and s == runs[-1][-1] + 1:
            runs[-1].append(s)
        else:
            runs.append([s])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def _pipeline_suite(name: str, seeds: tuple[int, ...], budget_s: int, curved_per_scene: int = 0) -> Suite:
    """Issue 11's measurement: the default pipeline, untouched (fast preset at its 2000
    iterations, default in-painting and extraction, `o2recon evaluate`'s sampling), on both
    sketch levels, against TSDF on full-size scenes, the 2 most occluded objects of each (and
    `curved_per_scene` curved ones), with the fidelity checks."""
    curved = (f" and the most occluded curved object not among them ({curved_per_scene} per scene at most)"
              if curved_per_scene else "")
    return Suite(
        name=name, scenes=tuple(SceneSpec(seed=s, small=False) for s in seeds), objects_per_scene=2,
        min_objects=2 * len(seeds), min_occlusion=MIN_OCCLUSION, iterations=None, train_overrides={},
        eval_max_points=None, sketch_views=_DEFAULT_INPAINT.sketch_views, sketch_seed=_DEFAULT_INPAINT.seed,
        budget_s=budget_s, curved_per_scene=curved_per_scene,
        description=f"{len(seeds)} full-size generated scenes (seeds {_seed_ranges(seeds)}; 640x480 depth, "
                    f"1296x968 colour, 80 frames), the 2 most occluded objects of each{curved}; the "
                    "default `o2recon run` pipeline (`o2recon`: fast preset at its own 2000 iterations, default "
                    "in-painting with 2 simulated sketches, default extraction) against `tsdf`, scored with "
                    "`o2recon evaluate`'s sampling",
        methods=("tsdf", "o2recon", rough_name("o2recon")), rules=Rules(baseline="tsdf", candidate="o2recon"))


#: Issue 23's held-out scenes: named before any tuning, used by the `heldout` suite and nothing else.
HELDOUT_SEEDS = (20, 21, 22, 23)


SUITES: dict[str, Suite] = {
    "small": _suite("small", (SceneSpec(seed=0, small=True),), 15 * 60,
                    "1 small generated scene (160x120 depth, 26 frames), its 2 most occluded objects"),
    # the paper's ablation ladder over 20 objects; small scenes, so that every rung fits the budget
    "ablation": _suite("ablation", tuple(SceneSpec(seed=s, small=True) for s in range(1, 11)), 3 * 3600,
                       "10 small generated scenes, the 2 most occluded objects of each (20)"),
    # issue 11's objects (the first 5 scenes of `full`), 90 min at --jobs 1 for the tidy units
    "fidelity": _pipeline_suite("fidelity", tuple(range(5)), 90 * 60),
    # issue 14: the product at ScanNet's resolution, both sketch levels, 3 h at --jobs 2 for the 20
    # objects of seeds 0-9; issue 23: and curved rooms, whose round and soft objects it must not box
    # (the first after the held-out ones whose full-size scene gives the rule a curved object), 28
    # objects or more: 4.5 h
    "full": _pipeline_suite("full", (*range(10), 24, 26, 27, 29), 9 * 1800, curved_per_scene=1),
    # issue 23's held-out set, under `full`'s rule, methods and checks
    "heldout": _pipeline_suite("heldout", HELDOUT_SEEDS, 2 * 3600, curved_per_scene=1),
}


def get_suite(name: str) -> Suite:
    try:
        return SUITES[name]
    except KeyError:
        raise ConfigError(f"unknown suite {name!r}; choose one of: {', '.join(SUITES)}") from None


def pick_objects(suite: Suite, candidates: list[Candidate], has_ground_truth: set[int],
                 curved: set[int] = frozenset()) -> list[int]:
    """The suite's objects in one scene: occluded enough, usable, with both ground-truth meshes; the
    most occluded first, then (`curved_per_scene`) the most occluded of the `curved` ids left."""
    eligible = [c for c in candidates if c.id in has_ground_truth and is_occluded(c, suite.min_occlusion)]
    eligible.sort(key=lambda c: (-float(c.occlusion or 0.0), c.id))
    picked = [int(c.id) for c in eligible[:suite.objects_per_scene]]
    extra = [int(c.id) for c in eligible if c.id in curved and c.id not in picked]
    return picked + extra[:suite.curved_per_scene]
