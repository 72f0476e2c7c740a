"""Where the hybrid mode's refinement time goes: each step of the local map and its ICP,
timed with the device synchronised around it.

    python benchmarks/profile_refine.py [--device cuda] [--frames 40] [--json out.json]

A simulated street (the one ``bench_odometry.py`` uses) goes frame by frame through the
refinement post-step (``unpwc_svdlo.localmap.MapRefinement``) with the ground-truth motion
of each pair as the learned guess moved by a small error, so the network is not in the
picture. Each wrapped step (the scan's downsampling, the map's assembly, its normals, the
radius index, the correspondence search, the point-to-plane solve) is timed with
``torch.cuda.synchronize`` before and after it, so the figures add the syncs a plain run
does not pay: a diagnosis tool, not a claim (speed claims live in bench_odometry.py).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo import localmap, ops, registration
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence

SPENT: dict = defaultdict(float)
CALLS: dict = defaultdict(int)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextmanager
def timed(name, device):
    sync(device)
    t0 = time.perf_counter()
    yield
    sync(device)
    SPENT[name] += time.perf_counter() - t0
    CALLS[name] += 1


def wrap(owner, attr, name, device):
    """Replace ``owner.attr`` by a timed call of itself."""
    inner = getattr(owner, attr)

    def call(*args, **kwargs):
        with timed(name, device):
            return inner(*args, **kwargs)
    setattr(owner, attr, call)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    scans, poses, _ = simulate_sequence(SimConfig(frames=args.frames, seed=5,
                                                  scene="legacy-street"))
    raws = [torch.from_numpy(s[:, :3]).contiguous().to(device) for s in scans]
    step = localmap.MapRefinement()
    wrap(ops, "estimate_normals", "map normals (estimate_normals)", device)
    wrap(ops, "voxel_mean", "voxel means (scan and map)", device)
    wrap(ops, "p2pl_solve", "point-to-plane solve", device)
    wrap(registration.RadiusIndex, "__init__", "radius index build", device)
    wrap(registration.RadiusIndex, "nearest", "correspondences (radius index)", device)
    wrap(ops, "knn", "correspondences (knn)", device)
    wrap(step.map, "build", "map assembly (all of build)", device)
    err = np.eye(4)
    err[:3, 3] = [0.05, -0.03, 0.01]
    total = 0.0
    with torch.inference_mode():
        for k, raw in enumerate(raws):
            if k == 2:                      # the first two frames warm the allocator
                SPENT.clear(), CALLS.clear()
                total = 0.0
            sync(device)
            t0 = time.perf_counter()
            state = step.begin(raw)
            pose = poses[k] @ err if k else poses[0]
            pose = step.refine(state, pose)
            step.commit(state, pose)
            sync(device)
            total += time.perf_counter() - t0
    n = len(raws) - 2
    rows = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "frames": n, "ms_a_frame": round(total / n * 1e3, 3),
            "steps": {k: {"ms_a_frame": round(v / n * 1e3, 3), "calls_a_frame": CALLS[k] / n}
                      for k, v in sorted(SPENT.items(), key=lambda kv: -kv[1])}}
    print(f"{rows['device']}: the refinement {rows['ms_a_frame']:.2f} ms a frame "
          f"({n} frames, synchronised around each step)")
    for k, v in rows["steps"].items():
        print(f"  {k:36s} {v['ms_a_frame']:7.3f} ms  ({v['calls_a_frame']:.1f} calls)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
