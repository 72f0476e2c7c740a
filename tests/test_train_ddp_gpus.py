"""DDP on several GPUs of one host (NCCL, launched by torchrun): both ranks end on the same
parameters, the loss follows a one-GPU run on the same global batch, only rank 0 writes
checkpoints, and a run resumed from its mid-run checkpoint ends where an uninterrupted run
ends. Runs only where two GPUs and the CUDA kernels are there; skips cleanly otherwise.

Run as a script (under torchrun) this file is the worker."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import unpwc_svdlo
from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.train import build_trainer
from unpwc_svdlo.train.distributed import teardown_distributed

TINY = {"model": {"num_points": [256, 64, 32, 16], "width": 0.125, "conv_k": 8, "cost_k": 8,
                  "predictor_k": 8, "context_points": 8},
        "batch_size": 4, "log_interval": 1, "max_steps_per_epoch": 3,
        "preprocess.ransac_sample": 1024}

needs_gpus = pytest.mark.skipif(
    torch.cuda.device_count() < 2 or not unpwc_svdlo.build_info()["cuda"],
    reason="needs two CUDA GPUs and the CUDA kernels")
pytestmark = [pytest.mark.cuda, needs_gpus]


def train(root, out, epochs, resume=False):
    trainer = build_trainer(None, root, ["00"], [], out, device="cuda", epochs=epochs,
                            resume=resume, overrides=None if resume else TINY)
    trainer.fit()
    return trainer


def worker(root, out, epochs, resume):
    trainer = train(root, out, int(epochs), resume == "1")
    torch.save(trainer.raw_model.state_dict(), Path(out) / f"rank{trainer.dist.rank}.pt")
    teardown_distributed(trainer.dist)


def torchrun(root, out, nproc, epochs, resume=False):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NCCL_NVLS_ENABLE": "0"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
           "--nproc_per_node", str(nproc), __file__, str(root), str(out), str(epochs),
           "1" if resume else "0"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def losses(out):
    lines = [json.loads(x) for x in (Path(out) / "log.jsonl").read_text().splitlines()]
    return [x["loss"] for x in lines if x.get("event") == "train"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=9, seed=3, scene="legacy-street")
    return out


def test_two_gpus_agree_with_one_and_resume_exactly(root, tmp_path):
    two, one = tmp_path / "two", tmp_path / "one"
    torchrun(root, two, 2, epochs=2)
    torchrun(root, one, 1, epochs=2)
    p0 = torch.load(two / "rank0.pt", weights_only=True)
    p1 = torch.load(two / "rank1.pt", weights_only=True)
    assert all(torch.equal(p0[k], p1[k]) for k in p0)          # the ranks never diverge
    start = json.loads((two / "log.jsonl").read_text().splitlines()[0])
    assert start["world_size"] == 2 and start["global_batch"] == 4
    # Checkpoints come from rank 0 only: one last.pt, one log, no second writer's files.
    assert (two / "last.pt").is_file() and not list(two.glob("*rank1*.pt.tmp"))
    # The same global batch on one GPU: the same losses, within float32 reduction order.
    a, b = losses(two), losses(one)
    assert len(a) == len(b) == 6
    for x, y in zip(a, b):
        assert abs(x - y) <= 1e-3 * max(1.0, abs(y)), (a, b)
    # Resume: one epoch, then a resumed second, ends where the two epochs in one go end.
    half = tmp_path / "half"
    torchrun(root, half, 2, epochs=1)
    torchrun(root, half, 2, epochs=2, resume=True)
    q = torch.load(half / "rank0.pt", weights_only=True)
    worst = max(float((q[k] - p0[k]).abs().max()) for k in p0)
    assert worst < 1e-4, worst


if __name__ == "__main__":
    worker(*sys.argv[1:5])
