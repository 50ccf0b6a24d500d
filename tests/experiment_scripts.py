"""The scripts of ``experiments/`` loaded as modules, for the tests that call their functions."""

import importlib.util
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_experiment(name: str):
    """``experiments/NAME.py`` as a fresh module (registered in ``sys.modules``: dataclasses look their
    module up)."""
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
