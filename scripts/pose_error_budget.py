"""Which part of a learned model's frame-to-frame pose its trajectory error comes from, on
simulated sequences with ground truth.

    python scripts/pose_error_budget.py ROOT --weights W.pt [--seqs 07,10] [--json out.json]

It runs ``Odometry`` (the public API, CPU, the network alone: ``refine=None``) over each
sequence, then scores the trajectory
with the KITTI metric again and again, each time with some components of every
frame-to-frame pose replaced by the truth: ``r``, ``p``, ``y`` the roll, pitch or yaw part
of the rotation error (the rotation vector of R_est R_true^T about x, y or z is zeroed),
``X``, ``Y``, ``Z`` the translation along that axis. ``rp`` replaces roll and pitch, and so
on; ``rpyXYZ`` is the ground truth itself (t_rel 0). A component whose replacement takes
most of the error away is where the model falls short.

It also fits every frame's estimated yaw (the z part of the rotation vector of the
frame-to-frame rotation) against the true one, by least squares: ``turn.gain`` is the slope
(1: turns as much as the truth; 0.92: 8 % too little, a turn-rate prior), ``turn.bias_deg``
the intercept, ``turn.residual_std_deg`` what the line does not explain, and ``turn.corr``
the correlation of the yaw error with the true yaw.

``axes`` is the per-frame error itself, axis by axis: for ``r``, ``p``, ``y`` the mean and
the spread of the rotation vector of R_est R_true^T (degrees a frame; a mean far from 0
beside a small spread is a bias, which a trajectory integrates into drift), for ``X``,
``Y``, ``Z`` those of t_est - t_true (metres a frame). ``--save-poses DIR`` writes each
estimated trajectory in the KITTI layout (DIR/NN.txt) for further study.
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


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """The frame-to-frame poses of an (N, 4, 4) trajectory: (N - 1, 4, 4)."""
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def with_truth(est: np.ndarray, gt: np.ndarray, parts: str) -> np.ndarray:
    """The trajectory of ``est``'s frame-to-frame poses with ``parts`` taken from ``gt``'s
    (both (N, 4, 4), frame 0 at the identity)."""
    keep_rot = np.array([c not in parts for c in "rpy"], float)
    out = [np.eye(4)]
    for e, g in zip(relative_poses(est), relative_poses(gt)):
        rel = e.copy()
        err = rotation_vector(e[:3, :3] @ g[:3, :3].T)
        rel[:3, :3] = rotation_from_vector(err * keep_rot) @ g[:3, :3]
        for j, c in enumerate("XYZ"):
            if c in parts:
                rel[j, 3] = g[j, 3]
        out.append(out[-1] @ rel)
    return np.asarray(out)


def frame_yaws(poses: np.ndarray) -> np.ndarray:
    """The yaw (degrees, the z part of the rotation vector) of each frame-to-frame rotation
    of an (N, 4, 4) trajectory: (N - 1,)."""
    return np.degrees([rotation_vector(r[:3, :3])[2] for r in relative_poses(poses)])


def turn_gain(est: np.ndarray, gt: np.ndarray) -> dict:
    """The least-squares line est_yaw = gain * true_yaw + bias over the frames (degrees a
    frame), what it leaves, and the correlation of the yaw error with the true yaw."""
    g, e = frame_yaws(gt), frame_yaws(est)
    if len(g) < 2 or np.std(g) < 1e-6:
        raise ValueError("turn_gain: the true yaw must vary over at least two frames")
    A = np.stack([g, np.ones_like(g)], axis=1)
    (gain, bias), *_ = np.linalg.lstsq(A, e, rcond=None)
    err = e - g
    corr = float(np.corrcoef(g, err)[0, 1]) if np.std(err) > 0 else 0.0
    return {"gain": float(gain), "bias_deg": float(bias),
            "residual_std_deg": float(np.std(e - A @ [gain, bias])),
            "error_std_deg": float(np.std(err)), "corr": corr,
            "true_yaw_std_deg": float(np.std(g))}


def axis_errors(est: np.ndarray, gt: np.ndarray) -> dict:
    """Mean and standard deviation over the frames of each axis of the frame-to-frame error:
    the rotation vector of R_est R_true^T (``r``, ``p``, ``y``, degrees) and t_est - t_true
    (``X``, ``Y``, ``Z``, metres)."""
    if len(est) != len(gt) or len(gt) < 2:
        raise ValueError(f"axis_errors: needs two trajectories of the same length, at least 2 "
                         f"frames (got {len(est)} and {len(gt)})")
    e, g = relative_poses(est), relative_poses(gt)
    rot = np.degrees([rotation_vector(a[:3, :3] @ b[:3, :3].T) for a, b in zip(e, g)])
    tra = e[:, :3, 3] - g[:, :3, 3]
    out = {c: {"mean_deg": float(rot[:, j].mean()), "std_deg": float(rot[:, j].std())}
           for j, c in enumerate("rpy")}
    out.update({c: {"mean_m": float(tra[:, j].mean()), "std_m": float(tra[:, j].std())}
                for j, c in enumerate("XYZ")})
    return out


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
    p.add_argument("--save-poses", type=Path, default=None,
                   help="write each estimated trajectory to DIR/NN.txt (KITTI layout)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    report = {}
    for name in a.seqs.split(","):
        seq = open_sequence(a.root, name)
        gt = np.linalg.inv(seq.poses[0]) @ seq.poses
        est = Odometry(weights=a.weights, device="cpu", refine=None).run(seq, progress=False).poses
        if a.save_poses:
            a.save_poses.mkdir(parents=True, exist_ok=True)
            np.savetxt(a.save_poses / f"{name}.txt", est[:, :3, :4].reshape(len(est), 12))
        rows = {}
        for parts in VARIANTS:
            m = kitti_metrics(gt, est if parts == "none" else with_truth(est, gt, parts))
            rows[parts] = {"t_rel": float(m["t_rel"]), "r_rel": float(m["r_rel"])}
        print(f"sequence {name} (t_rel %, r_rel deg/100 m) with the truth's: " + ", ".join(
            f"{k} {v['t_rel']:.2f}/{v['r_rel']:.2f}" for k, v in rows.items()), flush=True)
        try:
            rows["turn"] = turn = turn_gain(est, gt)
            print(f"sequence {name} yaw: gain {turn['gain']:.4f}, bias {turn['bias_deg']:.4f}"
                  f" deg/frame, error std {turn['error_std_deg']:.4f}, corr "
                  f"{turn['corr']:.3f}", flush=True)
        except ValueError:   # a straight drive: no yaw to fit against
            rows["turn"] = None
            print(f"sequence {name} yaw: the drive does not turn, no gain", flush=True)
        rows["axes"] = axes = axis_errors(est, gt)
        print(f"sequence {name} error a frame, mean/std: " + ", ".join(
            f"{c} {axes[c]['mean_deg']:+.4f}/{axes[c]['std_deg']:.4f} deg" for c in "rpy")
            + ", " + ", ".join(f"{c} {axes[c]['mean_m']:+.4f}/{axes[c]['std_m']:.4f} m"
                               for c in "XYZ"), flush=True)
        report[name] = rows
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
