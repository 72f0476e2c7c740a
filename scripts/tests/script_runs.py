"""Shared by the tests of the research scripts and of the benchmarks (each beside its
scripts: scripts/tests, benchmarks/tests): loading a script as a module, and the tiny
training overrides that give those scripts a checkpoint in seconds."""

import importlib.util
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1]
BENCHMARKS = SCRIPTS.parent / "benchmarks"
TINY = {"model": {"num_points": [256, 64, 32, 16], "width": 0.125, "conv_k": 8, "cost_k": 8,
                  "predictor_k": 8, "context_points": 8},
        "batch_size": 2, "log_interval": 1, "preprocess.ransac_sample": 1024}


def load_script(name: str, folder: Path = SCRIPTS):
    """``scripts/<name>.py`` (or ``<folder>/<name>.py``, e.g. :data:`BENCHMARKS`) as a module
    (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
