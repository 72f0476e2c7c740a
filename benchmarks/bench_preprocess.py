"""The network-side preprocessing of one raw scan (issue 4's target: a 120k-point scan in at
most 10 ms on the 2-core VM), with its stages, on simulated street scans.

    python benchmarks/bench_preprocess.py [--scans 10] [--repeats 15] [--threads N]
                                          [--device cpu|cuda] [--json out.json]

Two sets of scans: the kernel benchmarks' 120k-point street (``_scan.street_scan``, seeds
0..n-1, about 10k occupied 0.3 m cells, more than C0 = 8192 as on KITTI) and frames of the
simulator (whose scenes vary: 1.4k-10k cells). Stages, each timed alone on the same scans: the U-drop (``ops.drop_lowest``; beside it the
torch ops it replaced: an xyz copy, a NaN scan, ``np.partition`` and a boolean mask), the
voxel means, the normals on the distinct cell means, and the whole ``preprocess`` call.
Medians over every scan and repeat after a warm-up. Not a test (it only checks that the previous pipeline, the peer, gives the same output).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scan import street_scan  # noqa: E402
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo import ops  # noqa: E402
from unpwc_svdlo.data.preprocess import PreprocessConfig, preprocess  # noqa: E402
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence  # noqa: E402


def torch_ops_drop(scan: torch.Tensor, drop: int) -> torch.Tensor:
    """The U-drop as written in torch/numpy ops (what preprocess did before drop_lowest)."""
    pts = scan[:, :3].to(torch.float32).contiguous()
    if bool(torch.isnan(pts[:, 2]).any()):
        raise ValueError("non-finite")
    z = pts[:, 2]
    thr = torch.tensor(np.partition(z.numpy(), drop - 1)[drop - 1])
    keep = z > thr
    extra = (pts.shape[0] - drop) - int(keep.sum())
    if extra > 0:
        ties = torch.nonzero(z == thr).flatten()
        keep[ties[len(ties) - extra:]] = True
    return pts[keep]


def previous_preprocess(scan: torch.Tensor, cfg: PreprocessConfig):
    """preprocess as it was before drop_lowest and estimate_normals_at: the torch-op U-drop,
    and normals on every occupied cell before the C0 cells are picked (same output)."""
    pts = torch_ops_drop(scan, int(len(scan) * cfg.drop_lowest))
    centres, counts, _ = ops.voxel_mean(pts, cfg.voxel_size)
    v = centres.shape[0]
    normals = ops.estimate_normals(centres[None], min(cfg.normal_k, v))[0]
    if v > cfg.num_points:
        pick = torch.sort(torch.sort(-counts, stable=True).indices[:cfg.num_points]).values
    else:
        pick = torch.arange(cfg.num_points) % v
    return centres[pick], normals[pick]


def median_ms(fn, inputs, repeats: int, sync) -> float:
    for x in inputs[:2]:
        fn(x)
    times = []
    for _ in range(repeats):
        for x in inputs:
            sync()
            t0 = time.perf_counter()
            fn(x)
            sync()
            times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def stages(raw, cfg, dev, repeats, sync) -> dict:
    scans = [torch.from_numpy(s).to(dev) for s in raw]
    drops = [int(len(s) * cfg.drop_lowest) for s in scans]
    dropped = [ops.drop_lowest(s, d) for s, d in zip(scans, drops)]
    cells = [ops.voxel_mean(d, cfg.voxel_size)[0][None] for d in dropped]
    print(f"{len(scans)} scans, {np.mean([len(s) for s in scans]):.0f} points, "
          f"{np.mean([c.shape[1] for c in cells]):.0f} occupied cells on average")
    pairs = list(zip(scans, drops))
    rows = {"drop_lowest (ours)": median_ms(lambda x: ops.drop_lowest(*x), pairs, repeats, sync)}
    if dev.type == "cpu":
        rows["U-drop in torch/numpy ops"] = median_ms(lambda x: torch_ops_drop(*x), pairs,
                                                      repeats, sync)
    rows["voxel_mean 0.3 m"] = median_ms(lambda x: ops.voxel_mean(x, cfg.voxel_size), dropped,
                                         repeats, sync)
    rows["estimate_normals k=16, all cells"] = median_ms(
        lambda x: ops.estimate_normals(x, cfg.normal_k), cells, repeats, sync)
    rows["preprocess (all)"] = median_ms(lambda x: preprocess(x, cfg), scans, repeats, sync)
    if dev.type == "cpu":
        rows["previous preprocess (all)"] = median_ms(lambda x: previous_preprocess(x, cfg),
                                                      scans, repeats, sync)
        for x in scans[:2]:   # the same output, or the comparison means nothing
            assert all(torch.equal(u, w) for u, w in zip(preprocess(x, cfg),
                                                         previous_preprocess(x, cfg)))
    for k, v in rows.items():
        print(f"  {k:34s} {v:8.2f} ms")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=10)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    cfg = PreprocessConfig()
    name = torch.cuda.get_device_name() if dev.type == "cuda" else cpu_model()
    print(f"{name}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    sets = {"street": [street_scan(seed=i) for i in range(a.scans)],
            "simulator": simulate_sequence(SimConfig(frames=a.scans, seed=7, scene="legacy-street"))[0]}
    results = {}
    for label, raw in sets.items():
        results[label] = rows = stages(raw, cfg, dev, a.repeats, sync)
        total = rows["preprocess (all)"]
        print(f"target <= 10 ms on the 2-core VM ({label}): {total:.2f} ms "
              f"({'met' if total <= 10 else 'missed'})")
    if a.json:
        a.json.write_text(json.dumps({"machine": name, "threads": torch.get_num_threads(),
                                      "device": a.device, "ms": results}, indent=2))


if __name__ == "__main__":
    main()
