"""The checkout's own __init__.py (Blender's entry point) imports however the folder is named."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _import_root(name: str, package: bool):
    spec = importlib.util.spec_from_file_location(name, REPO / "__init__.py",
                                                  submodule_search_locations=[str(REPO)] if package else None)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(name, None)
    return module


def test_a_clone_in_a_folder_that_is_no_python_name_still_imports():
    """pytest imports the root as the package of the checkout's folder: `o2recon-main/` has no
    Python name, so there is no parent package; the relative import must not run then."""
    module = _import_root("o2recon-main", package=False)
    assert not hasattr(module, "register")


def test_as_a_package_the_root_hands_on_to_the_addon():
    module = _import_root("o2recon_checkout_as_extension", package=True)
    assert callable(module.register) and callable(module.unregister)
