"""Thinned rings, real against simulated: does a sparse sensor's drift come from the world
or from our simulator?

    python benchmarks/ring_thinning.py OUT [--scans FOLDER] [--sim urban:hdl64]
                                           [--frames 490] [--keep 1,2,4] [--methods kiss,po2pl]
                                           [--window 22]

The realism check (``benchmarks/realism_check.py``) finds KISS-ICP drifting in pitch with the
16- and 32-beam sensors among facades, and we have no real sparse-sensor drive with ground
truth. This script makes sparse scans from dense ones, real and simulated alike, by keeping
every K-th laser ring of an HDL-64E (64 rings to 32 or 16), and measures what the thinning
does to each method's frame-to-frame motion:

- ``--scans``: real raw HDL-64E scans in KITTI's point order (laser by laser, each ring
  starting and ending facing forward; KITTI raw and ``../shared/realdata/kitti_unlabeled_22``
  are stored so), a folder of ``.bin`` or that folder's ``velodyne/*.bin.xz``. With no ground
  truth, each method's run on all 64 rings is the reference.
- ``--sim``: a raw simulated drive (the realism check's seed for that scene and sensor);
  each point's beam is the nominal elevation it lies on. Reported against the same method
  on all rings and against ground truth, over the whole drive (with t_rel) and over windows
  of ``--window`` frames each started from rest, as long as the real drive.

For every (source, rings, method): the mean and standard deviation of the per-frame
difference of the relative motion, ``inv(rel_ref) @ rel_thinned``, as translation (m) and
small-angle rotation about x, y (pitch), z (deg). Results go to ``OUT/ring_thinning.json``
(a rerun skips rows already there) and a table to ``OUT/ring_thinning.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cross_domain import real_scans  # noqa: E402
import realism_check  # noqa: E402
from realism_check import plan, seed_of  # noqa: E402

METHODS = ("kiss", "po2pl")
PARTS = ("x", "y", "z", "roll", "pitch", "yaw")


def rings_from_order(points: np.ndarray) -> np.ndarray:
    """(N,) laser ring of every point of a raw scan in KITTI's order: the points run ring
    by ring, each ring counter-clockwise from just left of forward round to just right of it,
    so a new ring starts where the azimuth steps from below zero to zero or above (the step
    from +pi to -pi behind the car is inside a ring); points on the sensor's axis (zeros)
    get ring -1, which thinning drops. Raises ``ValueError`` when the scan is
    not in that order: under 99 % of the steps from one point to the next turn a little
    counter-clockwise (on real KITTI scans 99.95 % do), or fewer than 2 or more than 256
    rings are found."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3 or len(p) < 2:
        raise ValueError(f"rings_from_order: expected an (N>=2, >=3) scan, got {p.shape}")
    on_axis = np.hypot(p[:, 0], p[:, 1]) < 1e-3        # no azimuth (KITTI pads with zeros)
    az = np.arctan2(p[~on_axis, 1], p[~on_axis, 0])
    step = np.angle(np.exp(1j * np.diff(az)))
    start = (az[:-1] < 0) & (az[1:] >= 0) & (step < 1.0)
    ring = np.full(len(p), -1)
    ring[~on_axis] = np.concatenate([[0], np.cumsum(start)])
    ordered = float(np.mean((step >= 0) & (step < 0.2))) if len(step) else 0.0
    if ordered < 0.99 or not 2 <= ring.max() + 1 <= 256:
        raise ValueError(f"rings_from_order: {100 * ordered:.1f} % of the steps between "
                         f"points turn counter-clockwise, {ring.max() + 1} rings found: the "
                         "scan is not in KITTI's laser-by-laser point order")
    return ring


def beams_from_elevation(points: np.ndarray, elevation_deg) -> np.ndarray:
    """(N,) beam of every point of a raw simulated scan: the nominal elevation nearest its
    own (a raw simulated point lies exactly on its beam's nominal elevation)."""
    p = np.asarray(points, dtype=np.float64)
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    nominal = np.deg2rad(np.asarray(elevation_deg, dtype=np.float64))
    return np.argmin(np.abs(el[:, None] - nominal[None, :]), axis=1)


def thin(scans, rings, keep: int) -> list:
    """Every scan with only the rings whose index is a multiple of ``keep`` (all of it for
    ``keep=1``)."""
    return [s if keep == 1 else s[(r >= 0) & (r % keep == 0)] for s, r in zip(scans, rings)]


def motion_difference(ref: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(K-1, 6) per-frame ``inv(rel_ref) @ rel_est`` as x, y, z (m) and small-angle rotation
    about x, y, z (deg)."""
    from unpwc_svdlo.eval.kitti_metric import frame_error_transforms

    d = frame_error_transforms(ref, est)
    r = d[:, :3, :3]
    rot = np.c_[r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]] / 2
    return np.c_[d[:, :3, 3], np.degrees(rot)]


def _stats(diff: np.ndarray) -> dict:
    out = {}
    for i, name in enumerate(PARTS):
        out[name] = {"mean": round(float(diff[:, i].mean()), 5),
                     "std": round(float(diff[:, i].std()), 5),
                     "se": round(float(diff[:, i].std() / math.sqrt(len(diff))), 5)}
    return out


def run_method(method: str, scans) -> np.ndarray:
    """The method's poses of ``scans``, run as the realism check runs it."""
    return np.asarray(realism_check.run_method(method, scans)[0])


def _real(folder: Path, work: Path):
    from unpwc_svdlo.data import read_scan

    files = sorted(real_scans(folder, work).glob("*.bin"))
    if len(files) < 3:
        raise ValueError(f"{folder}: {len(files)} .bin scans; at least 3 are needed")
    scans = [read_scan(f) for f in files]
    return scans, [rings_from_order(s) for s in scans], None


def _sim(key: str, frames: int):
    from unpwc_svdlo.data.simulate import SENSORS, SimConfig, simulate_sequence

    scene, sensor = key.split(":")
    r = simulate_sequence(SimConfig(frames=frames, seed=seed_of(scene, sensor), scene=scene,
                                    sensor=sensor))
    scans, gt, _ = r
    el = SENSORS[sensor].elevation_deg
    return scans, [beams_from_elevation(s, el) for s in scans], np.asarray(gt)


def _windows(scans, gt, method: str, window: int) -> dict:
    """Each window of ``window`` frames (every other one, no overlap) run from rest: the
    mean pitch error of each window against ground truth, and their spread."""
    means = []
    for s0 in range(0, len(scans) - window + 1, 2 * window):
        est = run_method(method, scans[s0:s0 + window])
        means.append(motion_difference(gt[s0:s0 + window], est)[:, PARTS.index("pitch")].mean())
    m = np.asarray(means)
    return {"windows": len(m), "frames": window, "pitch_mean": round(float(m.mean()), 5),
            "pitch_std_of_window_means": round(float(m.std()), 5)}


def table(results: dict) -> str:
    rows = ["| source | rings kept | method | pitch change a frame, deg (mean +- se) | "
            "pitch error a frame vs truth | t_rel % | windows from rest: pitch error (std) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for key, r in results.items():
        if key.startswith("_"):
            continue
        ch = r["change"]["pitch"]
        truth = r.get("truth")
        win = r.get("windows")
        rows.append(
            f"| {r['source']} | {r['rings']} | {r['method']} | {ch['mean']:+.4f} +- {ch['se']:.4f} | "
            + (f"{truth['pitch']['mean']:+.4f} | {r['t_rel']:.2f} | " if truth else "– | – | ")
            + (f"{win['pitch_mean']:+.4f} ({win['pitch_std_of_window_means']:.4f}, "
               f"{win['windows']} x {win['frames']}) |" if win else "– |"))
    return "\n".join(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--scans", type=Path, help="real raw HDL-64E scans in KITTI's point order")
    p.add_argument("--sim", default="", help="scene:sensor of a raw simulated drive")
    p.add_argument("--frames", type=int, default=490)
    p.add_argument("--keep", default="1,2,4", help="keep every K-th ring, comma-separated")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--window", type=int, default=22)
    a = p.parse_args(argv)
    try:
        keeps = [int(k) for k in a.keep.split(",")]
    except ValueError:
        keeps = [0]
    if not keeps or min(keeps) < 1:
        sys.exit(f"ring_thinning: --keep {a.keep!r}: expected positive integers, e.g. 1,2,4")
    methods = a.methods.split(",")
    if any(m not in METHODS for m in methods):
        sys.exit(f"ring_thinning: --methods {a.methods!r}: known methods are {list(METHODS)}")
    if a.scans is None and not a.sim:
        sys.exit("ring_thinning: give --scans FOLDER, --sim scene:sensor or both")
    if a.sim:
        if tuple(a.sim.split(":")) not in plan("full"):
            sys.exit(f"ring_thinning: --sim {a.sim!r}: not a scene:sensor pair of the "
                     "realism check (e.g. urban:hdl64)")
    if a.frames < 3 or a.window < 3:
        sys.exit("ring_thinning: --frames and --window must be at least 3")
    if a.scans is not None and not a.scans.is_dir():
        sys.exit(f"ring_thinning: --scans {a.scans}: no such folder")
    if 1 not in keeps:
        keeps = [1] + keeps                     # the reference: all rings
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "ring_thinning.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results["_machine"] = f"{platform.processor() or platform.machine()}, {platform.system()}"
    sources = ([("real", lambda: _real(a.scans, a.out / "scans"))] if a.scans is not None
               else []) + ([(f"sim {a.sim}", lambda: _sim(a.sim, a.frames))] if a.sim else [])
    from unpwc_svdlo.eval import kitti_metrics

    for source, load in sources:
        keys = {(k, m): f"{source} / {k} / {m}" for k in keeps for m in methods}
        if all(key in results for key in keys.values()):
            continue
        t0 = time.perf_counter()
        scans, rings, gt = load()
        print(f"{source}: {len(scans)} frames read in {time.perf_counter() - t0:.0f} s",
              flush=True)
        beams = int(max(r.max() for r in rings)) + 1
        for m in methods:
            ref = run_method(m, scans)
            for k in keeps:
                key = keys[(k, m)]
                if key in results:
                    continue
                th = thin(scans, rings, k) if k > 1 else scans
                est = ref if k == 1 else run_method(m, th)
                row = {"source": source, "rings": len(range(0, beams, k)), "keep_every": k,
                       "method": m, "frames": len(scans),
                       "points_mean": round(float(np.mean([len(s) for s in th])), 1),
                       "change": _stats(motion_difference(ref, est))}
                if gt is not None:
                    row["truth"] = _stats(motion_difference(gt, est))
                    row["t_rel"] = round(kitti_metrics(gt, est)["t_rel"], 4)
                    row["windows"] = _windows(th, gt, m, a.window)
                results[key] = row
                print(key, f"pitch change {row['change']['pitch']['mean']:+.4f} deg a frame",
                      flush=True)
                path.write_text(json.dumps(results, indent=1))
    (a.out / "ring_thinning.md").write_text(table(results) + "\n")
    print(table(results))


if __name__ == "__main__":
    main()
