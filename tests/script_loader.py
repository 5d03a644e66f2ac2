"""The repository's command-line scripts as modules, for tests that call their ``main`` in-process."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str):
    """The module of a script file of the repository (e.g. ``"scripts/soak.py"``), executed fresh."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem + "_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
