"""The fixed cost of one op call on a tiny input, layer by layer: what a small system pays
before any arithmetic (docs/benchmarks.md, "Call overhead").

    python benchmarks/bench_call_overhead.py [--reps 20000] [--rounds 5] [--json out.json]

For ``p2pl_solve`` on (1, 8, 3) and ``knn`` k=4 on (1, 16, 3) against itself, three ways of
calling the same kernel, the best of ``--rounds`` loops of ``--reps`` calls each on one
thread:

- ``unpwc_svdlo.ops.<op>``: the public wrapper (the Python argument checks, then the next);
- ``torch.ops.unpwc_svdlo.<op>``: the dispatcher with its autograd layer;
- the same under ``torch._C._AutoDispatchBelowAutograd``: the dispatcher to the CPU kernel
  without the autograd layer (the kernel's own time is in every row).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo import ops  # noqa: E402


def best_us(fn, reps: int, rounds: int) -> float:
    for _ in range(min(reps, 500)):
        fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        times.append((time.perf_counter() - t0) / reps * 1e6)
    return min(times)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--reps", type=int, default=20000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    s, t, n = (torch.randn(1, 8, 3, generator=g) for _ in range(3))
    n = n / n.norm(dim=-1, keepdim=True)
    q = torch.randn(1, 16, 3, generator=g)
    raw = torch.ops.unpwc_svdlo
    cases = {
        "p2pl_solve (1, 8, 3)": (lambda: ops.p2pl_solve(s, t, n),
                                 lambda: raw.p2pl_solve(s, t, n, None, None)),
        "knn k=4 (1, 16, 3)": (lambda: ops.knn(q, q, 4), lambda: raw.knn(q, q, 4)),
    }
    out = {"cpu": cpu_model(), "threads": 1, "reps": a.reps, "rounds": a.rounds, "rows": {}}
    print(f"{out['cpu']}, 1 thread, best of {a.rounds} x {a.reps} calls (us a call)")
    for name, (wrapper, direct) in cases.items():
        row = {"wrapper": best_us(wrapper, a.reps, a.rounds),
               "torch.ops": best_us(direct, a.reps, a.rounds)}
        with torch._C._AutoDispatchBelowAutograd():
            row["below autograd"] = best_us(direct, a.reps, a.rounds)
        out["rows"][name] = row
        print(f"{name:22s} " + "  ".join(f"{k} {v:6.1f}" for k, v in row.items()), flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
