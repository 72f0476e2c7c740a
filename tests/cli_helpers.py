"""Shared by the command-line tests: invoking the ``unpwc-svdlo`` app, checking its
one-line errors, and a tiny randomly initialised network to run it with."""

import torch
from typer.testing import CliRunner

from unpwc_svdlo.cli import app
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO

runner = CliRunner()
TINY = dict(num_points=[256, 64, 32, 16], width=0.125, conv_k=8, cost_k=8, predictor_k=8,
            context_points=8)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def failed(r, *words):
    """Exit code 1 with one ``error:`` line holding every word."""
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1, r.output
    assert len(lines) == 1 and all(w in lines[0] for w in words), r.output
    return lines[0]


def write_tiny(path):
    """Save a randomly initialised tiny network (seed 0) as a checkpoint at ``path``."""
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY)
    torch.save({"config": {"model": cfg.to_dict()}, "model": UnPWCSVDLO(cfg).state_dict()},
               path)
    return path
