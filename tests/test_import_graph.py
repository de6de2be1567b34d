"""The import graph of o2recon_core and o2recon_blender, read from the source with `ast`: no circles
between modules, and no import from a lower layer of the design to a higher one.

Every import counts, at module level or inside a function (a lazy import that breaks a circle at
run time is still a circle in the design). An import names the module it loads: `from a.b import c`
is `a.b.c` where that is a module, else `a.b` (its package's `__init__`).
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterable

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("o2recon_core", "o2recon_blender")

#: The design's layers, lowest first (docs/architecture.md): a module may import its own layer and
#: the layers below, never one above. A module's layer is that of its longest listed prefix.
LAYERS: tuple[tuple[str, ...], ...] = (
    # what every part shares, torch-free: names, errors, files, cameras, masks, reporting, pictures
    ("o2recon_core.contract", "o2recon_core.errors", "o2recon_core.fileio", "o2recon_core.camera",
     "o2recon_core.masks", "o2recon_core.progress", "o2recon_core.provenance", "o2recon_core.figures",
     "o2recon_core.workfolder"),
    ("o2recon_core.scan",),  # scan readers, ground-truth paths, up, seen-through evidence
    ("o2recon_core.views", "o2recon_core.objects", "o2recon_core.mesh", "o2recon_core.mesh_attributes",
     "o2recon_core.mesh_products", "o2recon_core.texture_bake"),  # scene -> ObjectViews; meshes and their products
    ("o2recon_core.synth",),  # generated scenes (write scans, use objects' rules)
    ("o2recon_core.evaluate",),  # metrics against ground truth
    ("o2recon_core.inpaint",),  # sketches, depth in-painting, projection: ObjectViews -> ObjectViews
    ("o2recon_core.field",),  # encodings, grids, SDFs
    ("o2recon_core.render",),  # NeuS sampling and compositing
    ("o2recon_core.fusion",),  # TSDF, blending, carving
    ("o2recon_core.priors",),  # weight-free shape priors, read from the views and their fusion
    ("o2recon_core.train.config",),  # training's own sections (field, renderer, rays, losses, schedule, extract)
    ("o2recon_core.config",),  # the settings root: assembles every stage's section, presets, --set (#26)
    ("o2recon_core.train",),  # rays, losses, trainer, callbacks, checkpoints (they store the whole tree), extraction
    ("o2recon_core.run", "o2recon_core.room"),  # run/object.py (the one chain of stages), run-scene, executors; the room
    ("o2recon_core.demo",),  # one object of a generated scene, drawn: never the benchmark
    ("o2recon_core.benchmark",),  # suites, methods, runner, reports
    ("o2recon_core.cli", "o2recon_core.__main__"),
    # the add-on: its io never reaches its Blender side; the core never reaches the add-on
    ("o2recon_blender.io",),
    ("o2recon_blender.blender", "o2recon_blender"),
)

def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(name: str, modules: set[str]) -> str | None:
    """The module an import of `name` loads among `modules`: the longest module prefix of it."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _imported(tree: ast.AST, module: str, is_package: bool, modules: set[str]) -> set[str]:
    """The modules among `modules` that the imports anywhere in `tree` load, parents aside: `import
    a.b.c` is `a.b.c`; `from a import b` is `a.b` where that is a module, else `a`. Imports under
    `if TYPE_CHECKING:` are left out: they name a type for the reader and never run (the trainer's
    callbacks are typed with the trainer that calls them)."""
    package = module if is_package else module.rpartition(".")[0]
    names: list[str] = []
    type_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                 and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
                 for stmt in block.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            names.extend(f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names)
    return {t for t in (_resolve(n, modules) for n in names) if t is not None and t != module}


def module_graph(root: Path, packages: Iterable[str]) -> dict[str, set[str]]:
    """Every module of `packages` under `root` -> the modules of those packages it imports."""
    files = {module_name(root, p): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    modules = set(files)
    return {module: _imported(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), module,
                              path.name == "__init__.py", modules)
            for module, path in files.items()}


def circles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def layer_of(module: str) -> int:
    best, layer = -1, None
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, layer = len(prefix), i
    if layer is None:
        raise AssertionError(f"{module}: in no layer of LAYERS; place it in the design")
    return layer


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((a, b) for a, targets in graph.items() for b in targets if layer_of(b) > layer_of(a))


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return module_graph(REPO, PACKAGES)


def test_no_circles_between_modules(graph: dict[str, set[str]]) -> None:
    found = set(circles(graph))
    assert found == set(), "import circles: " + "; ".join(" <-> ".join(sorted(c)) for c in found)


def test_no_import_reaches_up_a_layer(graph: dict[str, set[str]]) -> None:
    up = upward_imports(graph)
    assert up == [], "imports from a lower layer to a higher one: " + "; ".join(f"{a} -> {b}" for a, b in up)


def test_the_core_never_imports_the_addon_nor_the_addons_io_its_blender_side(graph: dict[str, set[str]]) -> None:
    core = [(a, b) for a, bs in graph.items() for b in bs if a.startswith("o2recon_core") and b.startswith("o2recon_blender")]
    io = [(a, b) for a, bs in graph.items() for b in bs
          if a.startswith("o2recon_blender.io") and b.startswith("o2recon_blender.blender")]
    assert core == [] and io == []


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_graph_sees_every_kind_of_import_and_finds_a_new_circle(tmp_path: Path) -> None:
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg import b\n",  # b is a module: the edge goes to it, not to pkg
        "pkg/b.py": "def f():\n    from .sub.c import thing  # lazy, relative\n",
        "pkg/sub/__init__.py": "",
        "pkg/sub/c.py": "import pkg.d as d\n",
        "pkg/d.py": "import json\nfrom pkg.sub import c\n",  # outside modules are no nodes
    })
    graph = module_graph(tmp_path, ["pkg"])
    assert graph == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.sub.c"}, "pkg.sub": set(),
                     "pkg.sub.c": {"pkg.d"}, "pkg.d": {"pkg.sub.c"}}
    assert circles(graph) == [frozenset({"pkg.sub.c", "pkg.d"})]
    _write(tmp_path, {"pkg/d.py": "import json\n"})  # the circle broken
    assert circles(module_graph(tmp_path, ["pkg"])) == []
    _write(tmp_path, {"pkg/d.py": "def g():\n    from . import a\n"})  # a longer one, through a lazy import
    assert circles(module_graph(tmp_path, ["pkg"])) == [frozenset({"pkg.a", "pkg.b", "pkg.sub.c", "pkg.d"})]
