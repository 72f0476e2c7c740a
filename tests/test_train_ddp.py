"""DDP: two CPU processes (gloo, launched by torchrun) train a tiny model; both ranks end
with identical parameters, equal to one process on the same global batch.

Run as a script (under torchrun) this file is the worker."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.train import build_trainer
from unpwc_svdlo.train.distributed import teardown_distributed
from unpwc_svdlo.train.trainer import seed_everything

TINY = {"model": {"num_points": [256, 64, 32, 16], "width": 0.125, "conv_k": 8, "cost_k": 8,
                  "predictor_k": 8, "context_points": 8},
        "batch_size": 2, "log_interval": 1, "max_steps_per_epoch": 2,
        "preprocess.ransac_sample": 1024}


def train_tiny(root, out):
    """One epoch of two steps on the global batch of 2; returns the trainer."""
    trainer = build_trainer(None, root, ["00"], [], out, device="cpu", epochs=1,
                            overrides=TINY)
    trainer.fit()
    return trainer


def worker(root, out):
    trainer = train_tiny(root, out)
    torch.save(trainer.raw_model.state_dict(), Path(out) / f"rank{trainer.dist.rank}.pt")
    teardown_distributed(trainer.dist)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=5, seed=3, scene="legacy-street")
    return out


def test_two_gloo_processes_match_each_other_and_one_process(root, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
           "--nproc_per_node", "2", __file__, str(root), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    p0 = torch.load(out / "rank0.pt", weights_only=True)
    p1 = torch.load(out / "rank1.pt", weights_only=True)
    assert all(torch.equal(p0[k], p1[k]) for k in p0)
    start = json.loads((out / "log.jsonl").read_text().splitlines()[0])
    assert start["world_size"] == 2 and start["global_batch"] == 2
    last = torch.load(out / "last.pt", weights_only=True)
    assert last["step"] == 2 and all(torch.equal(last["model"][k], p0[k]) for k in p0)

    single = train_tiny(root, tmp_path / "one").raw_model.state_dict()
    worst = max(float((p0[k] - single[k]).abs().max()) for k in p0)
    for k in p0:
        torch.testing.assert_close(p0[k], single[k], rtol=1e-4, atol=1e-5)
    # Not vacuous: two Adam steps moved the parameters far more than the two runs differ.
    seed_everything(0)
    initial = UnPWCSVDLO(ModelConfig(**TINY["model"])).state_dict()
    moved = max(float((single[k] - initial[k]).abs().max()) for k in single)
    assert moved > 1e-3 > 100 * worst, (moved, worst)



def test_torchrun_runs_the_training_command_as_a_module(root, tmp_path):
    """``torchrun -m unpwc_svdlo.train``: the typer command in every process, one run
    folder, one printed line (rank 0's)."""
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
           "--nproc_per_node", "2", "-m", "unpwc_svdlo.train", "--data", str(root),
           "--train-seqs", "00", "--out", str(out), "--device", "cpu", "--epochs", "1"]
    cmd += sum((["--set", f"{k}={json.dumps(v)}"] for k, v in TINY.items()), [])
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("run folder") == 1, proc.stdout
    start = json.loads((out / "log.jsonl").read_text().splitlines()[0])
    assert start["world_size"] == 2
    assert torch.load(out / "last.pt", weights_only=True)["step"] == 2


if __name__ == "__main__":
    worker(*sys.argv[1:3])
