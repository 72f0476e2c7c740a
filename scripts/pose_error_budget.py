"""Which part of a learned model's frame-to-frame pose its trajectory error comes from, on
simulated sequences with ground truth.

    python scripts/pose_error_budget.py ROOT --weights W.pt [--seqs 07,10] [--json out.json]

It runs ``Odometry`` (the public API, CPU) over each sequence, then scores the trajectory
with the KITTI metric again and again, each time with some components of every
frame-to-frame pose replaced by the truth: ``r``, ``p``, ``y`` the roll, pitch or yaw part
of the rotation error (the rotation vector of R_est R_true^T about x, y or z is zeroed),
``X``, ``Y``, ``Z`` the translation along that axis. ``rp`` replaces roll and pitch, and so
on; ``rpyXYZ`` is the ground truth itself (t_rel 0). A component whose replacement takes
most of the error away is where the model falls short (docs/decisions.md 45).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo.geometry import rotation_vector as so3_log

VARIANTS = ("none", "r", "p", "y", "rp", "rpy", "X", "Y", "Z", "XYZ", "rpZ")


def rotation_from_vector(v: np.ndarray) -> np.ndarray:
    """The rotation by |v| radians about v / |v| (the matrix exponential of its skew)."""
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return torch.linalg.matrix_exp(torch.from_numpy(K)).numpy()


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """The rotation vector (radians) of R, angle below pi."""
    return so3_log(torch.from_numpy(R)).numpy()


def with_truth(est: np.ndarray, gt: np.ndarray, parts: str) -> np.ndarray:
    """The trajectory of ``est``'s frame-to-frame poses with ``parts`` taken from ``gt``'s
    (both (N, 4, 4), frame 0 at the identity)."""
    keep_rot = np.array([c not in parts for c in "rpy"], float)
    out = [np.eye(4)]
    for i in range(len(est) - 1):
        e, g = np.linalg.inv(est[i]) @ est[i + 1], np.linalg.inv(gt[i]) @ gt[i + 1]
        rel = e.copy()
        err = rotation_vector(e[:3, :3] @ g[:3, :3].T)
        rel[:3, :3] = rotation_from_vector(err * keep_rot) @ g[:3, :3]
        for j, c in enumerate("XYZ"):
            if c in parts:
                rel[j, 3] = g[j, 3]
        out.append(out[-1] @ rel)
    return np.asarray(out)


def main(argv=None):
    from unpwc_svdlo import Odometry
    from unpwc_svdlo.data import open_sequence
    from unpwc_svdlo.eval import kitti_metrics

    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--seqs", default="07,10")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    report = {}
    for name in a.seqs.split(","):
        seq = open_sequence(a.root, name)
        gt = np.linalg.inv(seq.poses[0]) @ seq.poses
        est = Odometry(weights=a.weights, device="cpu").run(seq, progress=False).poses
        rows = {}
        for parts in VARIANTS:
            m = kitti_metrics(gt, est if parts == "none" else with_truth(est, gt, parts))
            rows[parts] = {"t_rel": float(m["t_rel"]), "r_rel": float(m["r_rel"])}
        report[name] = rows
        print(f"sequence {name} (t_rel %, r_rel deg/100 m) with the truth's: " + ", ".join(
            f"{k} {v['t_rel']:.2f}/{v['r_rel']:.2f}" for k, v in rows.items()), flush=True)
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
