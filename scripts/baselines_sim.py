"""The model-based baselines on the simulated test sequences (CPU): ICP-po2po, ICP-po2pl,
GICP (small_gicp) and KISS-ICP, each frame to frame (KISS-ICP: scan to its local map).

    python scripts/baselines_sim.py ROOT --out results.json [--seqs 07,08,09,10]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None):
    from unpwc_svdlo.data import open_sequence
    from unpwc_svdlo.eval import kitti_metrics
    from unpwc_svdlo.eval.baselines import run_icp_odometry, run_kiss_icp

    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seqs", default="07,08,09,10")
    p.add_argument("--methods", default="po2po,po2pl,gicp,kiss_icp,kiss_icp_u50")
    a = p.parse_args(argv)
    results = json.loads(a.out.read_text()) if a.out.exists() else {}
    for seq in a.seqs.split(","):
        s = open_sequence(a.root, seq)
        for method in a.methods.split(","):
            key = f"{method}/{seq}"
            if key in results:
                continue
            if method.startswith("kiss_icp"):
                poses, secs = run_kiss_icp(iter(s), drop_lowest=0.5 if method.endswith("u50")
                                           else 0.0)
            else:
                poses, secs = run_icp_odometry(iter(s), method)
            m = kitti_metrics(s.poses, poses)
            m["fps"] = float(len(secs) / max(np.sum(secs), 1e-9))
            results[key] = m
            print(key, {k: round(v, 4) for k, v in m.items() if isinstance(v, float)},
                  flush=True)
            a.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
