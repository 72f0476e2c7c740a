"""Trajectory and segment-error plots (PNG, matplotlib with the Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unpwc_svdlo.eval.kitti_metric import LENGTHS, sequence_metrics


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(path, gt, est=None, title: str = "", axes: str = "xy") -> Path:
    """Top view of ground truth and estimate (either may be None, not both): axes "xy" for
    lidar-frame poses (x forward, y left), "xz" for KITTI cam0 poses; the start marked at
    the ground truth's first pose, else the estimate's. Returns the PNG path."""
    ia, ib = {"xy": (0, 1), "xz": (0, 2)}[axes]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    for poses, label, style in ((gt, "ground truth", "k-"), (est, "estimate", "r-")):
        if poses is None:
            continue
        p = np.asarray(poses, dtype=np.float64)[:, :3, 3]
        ax.plot(p[:, ia], p[:, ib], style, lw=1.2, label=label)
    start = np.asarray(est if gt is None else gt, dtype=np.float64)[0, :3, 3]
    ax.plot([start[ia]], [start[ib]], "bo", ms=4, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{axes[0]} [m]")
    ax.set_ylabel(f"{axes[1]} [m]")
    ax.set_title(title)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_comparison(path, gt, estimates: dict, errors: dict, title: str = "") -> Path:
    """Several methods on the same frames: top, the top view (lidar frame: x forward, y
    left) of the ground truth and of every trajectory in ``estimates`` ``{label: (K, 4, 4)
    poses}``; under it, each method's per-frame translation error ``errors`` ``{label:
    (K-1,) metres}`` (:func:`~unpwc_svdlo.eval.frame_errors` against the ground truth),
    plotted in cm at the frame it ends. Returns the PNG path."""
    plt = _pyplot()
    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(8, 8.5), dpi=120,
                                   gridspec_kw={"height_ratios": [1.8, 1]})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    p = np.asarray(gt, dtype=np.float64)[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], "k-", lw=2.4, alpha=0.35, label="ground truth")
    for i, (label, poses) in enumerate(estimates.items()):
        q = np.asarray(poses, dtype=np.float64)[:, :3, 3]
        ax.plot(q[:, 0], q[:, 1], "-", color=colours[i % len(colours)], lw=1.1, label=label)
    ax.plot(p[:1, 0], p[:1, 1], "ko", ms=5, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    for i, (label, err) in enumerate(errors.items()):
        err = 100.0 * np.asarray(err, dtype=np.float64)
        ax_e.plot(np.arange(1, len(err) + 1), err, "-", color=colours[i % len(colours)],
                  lw=1.0, label=f"{label} (mean {err.mean():.1f} cm)")
    ax_e.set(xlabel="frame", ylabel="per-frame translation error [cm]")
    ax_e.set_ylim(bottom=0)
    ax_e.legend(loc="upper left", fontsize=8)
    ax_e.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_segment_errors(path, gt, est, title: str = "") -> Path:
    """Translational (%) and rotational (deg / 100 m) error against segment length, as the
    devkit plots them. Returns the PNG path."""
    _, errs = sequence_metrics(gt, est)
    plt = _pyplot()
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4), dpi=120)
    lengths = [L for L in LENGTHS if np.any(errs[:, 2] == L)] if len(errs) else []
    t = [100 * errs[errs[:, 2] == L, 0].mean() for L in lengths]
    r = [100 * np.degrees(errs[errs[:, 2] == L, 1].mean()) for L in lengths]
    ax_t.plot(lengths, t, "bo-")
    ax_r.plot(lengths, r, "bo-")
    ax_t.set_xlabel("path length [m]")
    ax_t.set_ylabel("translation error [%]")
    ax_r.set_xlabel("path length [m]")
    ax_r.set_ylabel("rotation error [deg / 100 m]")
    for ax in (ax_t, ax_r):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
