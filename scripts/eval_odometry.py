"""The Odometry API end to end on simulated test sequences: the learned pose alone and the
hybrid mode (``refine="p2pl"``), scored with the KITTI metric.

    python scripts/eval_odometry.py ROOT --weights W.pt --out results.json [--seqs 07,08]
        [--modes none,p2pl] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def score(odo, seq) -> dict:
    """``odo.run`` over a sequence with ground truth: the KITTI metric of its trajectory,
    frames per second (reading and preprocessing included), skipped and degenerate frames."""
    from unpwc_svdlo.eval import kitti_metrics

    t0 = time.perf_counter()
    traj = odo.run(seq, progress=False)
    wall = time.perf_counter() - t0
    m = kitti_metrics(np.linalg.inv(seq.poses[0]) @ seq.poses, traj.poses)
    m.update(fps=len(seq) / wall, skipped=len(traj.skipped_frames),
             degenerate=int(np.sum(traj.degenerate)))
    return m


def main(argv=None):
    from unpwc_svdlo import Odometry
    from unpwc_svdlo.data import open_sequence

    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seqs", default="07,08,09,10")
    p.add_argument("--modes", default="none,p2pl")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--name", default=None, help="row name (default: the weights' stem)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    name = a.name or a.weights.stem
    a.out.parent.mkdir(parents=True, exist_ok=True)
    results = json.loads(a.out.read_text()) if a.out.exists() else {}
    for seq in a.seqs.split(","):
        s = open_sequence(a.root, seq)
        for mode in a.modes.split(","):
            key = f"{name}{'' if mode == 'none' else '+' + mode}/{seq}"
            if key in results:
                continue
            odo = Odometry(weights=a.weights, device="cpu",
                           refine=None if mode == "none" else mode)
            results[key] = m = score(odo, s)
            print(key, {k: round(v, 4) for k, v in m.items() if isinstance(v, float)},
                  flush=True)
            a.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
