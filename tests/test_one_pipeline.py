"""Only `o2recon_core/run/object.py` wires the stages together, read from the source's imports (ast).

The stages and their entry points:

    views       objects.load_object_views, inpaint.sketch.sketched_views (the views with sketches)
    in-painting inpaint.stage.run_inpaint_stage (re-exported by o2recon_core.inpaint)
    field       train.trainer.Trainer
    mesh        train.extract.extract_mesh

The rule, over every module of o2recon_core/, benchmarks/ and scripts/ (tests are left out:
they exercise stages together on purpose):

- run/object.py imports and calls all four: it is the pipeline.
- Any other module refers to the entry points of at most one stage. A stage's own package may
  use its neighbour's entry point to build its own (inpaint/sketch.py loads the views it adds
  sketched frames to: still the one stage "views").
- cli.py holds a command per stage (`objects`/`baseline-tsdf`, `train`, `extract`), so it is
  judged per function: each of its functions refers to at most one stage; `inpaint` and `run`
  go through run/object.py.
- In o2recon_core/, outside run/object.py no function calls two or more of run/object.py's
  stage functions: the benchmark, the demo, run-scene's processes and the CLI each call one
  composition (`run_object`, `prepare_views`, `complete_views`, `load_views`), never a chain of
  their own. The measurement scripts of benchmarks/ may (benchmarks/sketch_trim.py loads the
  views once and in-paints them with each trim) through those functions, not the entry points.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (module, name) -> stage
ENTRY_POINTS = {
    ("o2recon_core.objects", "load_object_views"): "views",
    ("o2recon_core.inpaint.sketch", "sketched_views"): "views",
    ("o2recon_core.inpaint.stage", "run_inpaint_stage"): "in-painting",
    ("o2recon_core.inpaint", "run_inpaint_stage"): "in-painting",
    ("o2recon_core.train.trainer", "Trainer"): "field",
    ("o2recon_core.train.extract", "extract_mesh"): "mesh",
}
PIPELINE = "o2recon_core.run.object"
#: run/object.py's functions that run one or more stages
PIPELINE_STAGES = ("load_views", "inpaint_views", "train_field", "extract", "prepare_views", "train_and_extract",
                   "complete_views", "run_object")


def _modules() -> dict[str, Path]:
    files = [*(ROOT / "o2recon_core").rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py"),
             *(ROOT / "scripts").rglob("*.py")]
    return {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p for p in files}


def _references(node: ast.AST, targets: dict[tuple[str, str], str]) -> dict[str, str]:
    """{name as used: what it refers to} for every `targets` entry `node` imports, by
    `from M import NAME` or as `ALIAS.NAME` after `import M as ALIAS` / `from PKG import M`."""
    names: dict[str, str] = {}
    aliases: dict[str, str] = {}
    for sub in ast.walk(node):
        if isinstance(sub, ast.ImportFrom) and sub.module:
            for a in sub.names:
                if (sub.module, a.name) in targets:
                    names[a.asname or a.name] = targets[(sub.module, a.name)]
                aliases[a.asname or a.name] = f"{sub.module}.{a.name}"
        elif isinstance(sub, ast.Import):
            for a in sub.names:
                aliases[a.asname or a.name] = a.name
    for sub in ast.walk(node):
        if isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Name) and sub.value.id in aliases:
            key = (aliases[sub.value.id], sub.attr)
            if key in targets:
                names[f"{sub.value.id}.{sub.attr}"] = targets[key]
    return names


def _calls(node: ast.AST) -> set[str]:
    """The names `node` calls: `f(...)` and `alias.f(...)`."""
    out = set()
    for sub in ast.walk(node):
        if isinstance(sub, ast.Call):
            f = sub.func
            if isinstance(f, ast.Name):
                out.add(f.id)
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name):
                out.add(f"{f.value.id}.{f.attr}")
    return out


def _functions(tree: ast.Module) -> list[ast.FunctionDef]:
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def test_only_run_object_chains_the_stages() -> None:
    modules = _modules()
    trees = {name: ast.parse(path.read_text(), str(path)) for name, path in modules.items()}

    pipeline = trees[PIPELINE]
    used = _references(pipeline, ENTRY_POINTS)
    assert set(used.values()) == {"views", "in-painting", "field", "mesh"}, used
    assert set(used) <= _calls(pipeline), "run/object.py imports an entry point it does not call"

    wiring = []
    for name, tree in trees.items():
        if name == PIPELINE:
            continue
        units = _functions(tree) if name == "o2recon_core.cli" else [tree]
        for unit in units:
            stages = set(_references(unit, ENTRY_POINTS).values())
            if len(stages) > 1:
                wiring.append(f"{name}:{getattr(unit, 'name', '')} uses {sorted(stages)}")
    assert not wiring, wiring

    chains = []
    pipeline_functions = {(PIPELINE, f): f for f in PIPELINE_STAGES}
    for name, tree in trees.items():
        if name == PIPELINE or not name.startswith("o2recon_core."):
            continue
        for function in _functions(tree):
            called = set(_references(function, pipeline_functions)) & _calls(function)
            if len(called) > 1:
                chains.append(f"{name}:{function.name} calls {sorted(called)}")
    assert not chains, chains


def test_the_rule_sees_a_module_that_wires_two_stages() -> None:
    """The check itself: a module importing the trainer and the extraction is caught, whether
    it imports the names or the modules."""
    by_name = ast.parse("from o2recon_core.train.trainer import Trainer\n"
                        "from o2recon_core.train.extract import extract_mesh\n")
    by_module = ast.parse("from o2recon_core.train import extract\nimport o2recon_core.train.trainer as t\n"
                          "def f(v, c, w):\n    t.Trainer(v, c, w).train()\n    extract.extract_mesh(w)\n")
    assert set(_references(by_name, ENTRY_POINTS).values()) == {"field", "mesh"}
    assert set(_references(by_module, ENTRY_POINTS).values()) == {"field", "mesh"}
