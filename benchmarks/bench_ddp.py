"""Training throughput on 1 and more GPUs of one host: torchrun + NCCL, the same global
batch, samples (frame pairs) per second.

    python benchmarks/bench_ddp.py OUT [--gpus 1,2] [--config configs/default.json]
                                      [--steps 40] [--batch 8] [--data ROOT --seqs 00,01]

Each GPU count trains the model from the same start for ``--steps`` steps of ``--batch``
pairs (the global batch: each of W processes takes batch / W a step) on the same
sequences (simulated legacy streets in ``OUT/data`` unless ``--data`` is given), under
``torchrun --standalone --nproc_per_node W`` with ``NCCL_NVLS_ENABLE=0``. Pairs per second
are the trainer's own figure (``log.jsonl``), averaged over the log lines after the first
quarter of the steps (warm-up). The table gives each count's rate and its ratio to one
GPU. Run it where the GPUs are; the speed-up target of the multi-GPU issue is 1.8x on 2.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path


def rate(run: Path, steps: int) -> float:
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    rates = [x["pairs_per_s"] for x in lines
             if x.get("event") == "train" and x["step"] > steps // 4]
    if not rates:
        raise RuntimeError(f"{run}: no training log lines after the warm-up")
    return sum(rates) / len(rates)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--gpus", default="1,2")
    p.add_argument("--config", default="configs/default.json")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--seqs", default="00,01")
    a = p.parse_args(argv)
    counts = [int(g) for g in a.gpus.split(",")]
    if any(a.batch % g for g in counts):
        sys.exit(f"bench_ddp: --batch {a.batch} must be divisible by every GPU count {counts}")
    import torch
    have = torch.cuda.device_count()
    if max(counts) > have:
        sys.exit(f"bench_ddp: {max(counts)} GPUs asked for, {have} present")
    data = a.data or a.out / "data"
    if a.data is None:
        from unpwc_svdlo.data.simulate import simulate
        for i, seq in enumerate(a.seqs.split(",")):
            if not (data / "sequences" / seq).is_dir():
                simulate(data, seq=seq, frames=120, seed=3000 + i, scene="legacy-street")
    results = {"gpu": torch.cuda.get_device_name(0), "batch": a.batch, "steps": a.steps}
    env = {**os.environ, "NCCL_NVLS_ENABLE": "0", "OMP_NUM_THREADS": "2"}
    for g in counts:
        run = a.out / f"gpus{g}"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
               "--nproc_per_node", str(g), "-m", "unpwc_svdlo.train", "--config", a.config,
               "--data", str(data), "--train-seqs", a.seqs, "--out", str(run),
               "--device", "cuda", "--epochs", "1", "--set", f"batch_size={a.batch}",
               "--set", f"max_steps_per_epoch={a.steps}", "--set", "log_interval=2"]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"bench_ddp: {g} GPUs failed:\n{proc.stderr[-3000:]}")
        results[f"gpus{g}"] = rate(run, a.steps)
        print(f"{g} GPU(s): {results[f'gpus{g}']:.1f} pairs/s", flush=True)
    base = results.get("gpus1")
    for g in counts:
        if base and g != 1:
            results[f"speedup{g}"] = results[f"gpus{g}"] / base
            print(f"{g} GPUs: {results[f'speedup{g}']:.2f}x one GPU")
    (a.out / "bench_ddp.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
