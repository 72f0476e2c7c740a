"""Realism check of the simulator: classical odometry on raw simulated scans.

    python benchmarks/realism_check.py OUT [--plan default|full] [--metres 200]
                                           [--methods kiss,po2pl] [--only urban:hdl64]

On real drives KISS-ICP is accurate out of the box (about 0.5 % t_rel on KITTI's raw
scans); on a simulator whose ground is a perfect plane and whose ring pattern moves with
the sensor it fails. So a simulator that looks like the world should let KISS-ICP reach
about 1 % or better on every scene family but the tunnel (whose walls leave the motion along
the tube unobserved). Each (scene family, sensor) pair of the plan is simulated raw (sweep
distortion in, as a sensor reports it) for at least ``--metres`` of driving, and each method
runs on its scans: ``kiss`` (KISS-ICP as it runs on KITTI: no per-point time, no
deskewing; one thread, so that runs repeat exactly; the target), ``po2pl`` (our
frame-to-frame ICP-po2pl) and, on request, ``kiss_deskew`` (KISS-ICP deskewing with
per-point times from the azimuth; it refers each scan to the end of its sweep, our ground
truth to its middle, so its figures are for information). The KITTI metric needs 100 m
segments, hence the length.

Plans: ``default`` is every family with the HDL-64E-like sensor (KITTI's) plus each other
sensor on two families (14 sequences); ``full`` is every family with every sensor (30).
Results go to ``OUT/realism.json`` as they come (a rerun skips what is there) and a
markdown table to ``OUT/realism.md``. Seeds are fixed: every machine simulates the same
sequences.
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

# Typical mean speed of each family (m/s), to pick the frame count for the distance.
MEAN_SPEED = {"urban": 7.0, "suburban": 8.0, "highway": 19.0, "rural": 13.0,
              "parking": 4.0, "tunnel": 15.0}
OTHER_SENSORS = {"vlp16": ("urban", "rural"), "hdl32": ("suburban", "parking"),
                 "os64": ("highway", "urban"), "os128": ("rural", "tunnel")}
METHODS = ("kiss", "po2pl", "kiss_deskew", "kiss_sparse")
DEFAULT_METHODS = ("kiss", "po2pl")


def plan(name: str) -> list[tuple[str, str]]:
    from unpwc_svdlo.data.simulate import FAMILY_NAMES, SENSORS

    if name == "full":
        return [(f, s) for f in FAMILY_NAMES for s in SENSORS]
    pairs = [(f, "hdl64") for f in FAMILY_NAMES]
    pairs += [(f, s) for s, fams in OTHER_SENSORS.items() for f in fams]
    return pairs


def seed_of(scene: str, sensor: str) -> int:
    from unpwc_svdlo.data.simulate import FAMILY_NAMES, SENSORS

    return 7000 + 10 * FAMILY_NAMES.index(scene) + list(SENSORS).index(sensor)


def simulate_for(scene, sensor, seed, metres):
    """A raw sequence of at least ``metres`` (more frames if the first guess falls short)."""
    from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence

    frames = int(math.ceil(metres / MEAN_SPEED[scene] * 10 * 1.2))
    for _ in range(4):
        r = simulate_sequence(SimConfig(frames=frames, seed=seed, scene=scene, sensor=sensor))
        if r.info["metres"] >= metres:
            return r
        frames = int(frames * metres / max(r.info["metres"], 1.0) * 1.15)
    return r


def run_method(method, scans):
    from unpwc_svdlo.eval.baselines import run_icp_odometry, run_kiss_icp

    if method == "kiss":
        return run_kiss_icp(iter(scans), threads=1)
    if method == "kiss_deskew":
        return run_kiss_icp(iter(scans), deskew=True, threads=1)
    if method == "kiss_sparse":
        return run_kiss_icp(iter(scans), sparse=True, threads=1)
    return run_icp_odometry(iter(scans), "po2pl")


def table(results: dict) -> str:
    shown = [m for m in METHODS if any(m in r for r in results.values())]
    rows = ["| scene | sensor | frames | metres | " +
            " | ".join(f"{m} t_rel % / r_rel" for m in shown) + " |",
            "| --- | --- | --- | --- | " + " | ".join("---" for _ in shown) + " |"]
    for key, r in results.items():
        scene, sensor = key.split(":")
        cells = []
        for m in shown:
            v = r.get(m)
            cells.append(f"{v['t_rel']:.2f} / {v['r_rel']:.2f}" if v else "–")
        rows.append(f"| {scene} | {sensor} | {r['frames']} | {r['metres']:.0f} | " +
                    " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None):
    from unpwc_svdlo.eval import kitti_metrics

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--plan", choices=("default", "full"), default="default")
    p.add_argument("--metres", type=float, default=200.0)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--only", default="", help="scene:sensor pairs, comma-separated")
    a = p.parse_args(argv)
    methods = a.methods.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        sys.exit(f"realism_check: unknown methods {bad}; known: {list(METHODS)}")
    pairs = plan(a.plan)
    if a.only:
        want = [tuple(x.split(":")) for x in a.only.split(",")]
        unknown = [w for w in want if w not in plan("full")]
        if unknown:
            sys.exit(f"realism_check: unknown scene:sensor pairs {unknown}")
        pairs = want
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "realism.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results.setdefault("_machine", f"{platform.processor() or platform.machine()}, "
                                   f"{platform.system()}")
    for scene, sensor in pairs:
        key = f"{scene}:{sensor}"
        entry = results.get(key, {})
        if all(m in entry for m in methods):
            continue
        t0 = time.perf_counter()
        scans, gt, _ = r = simulate_for(scene, sensor, seed_of(scene, sensor), a.metres)
        entry.update(frames=len(scans), metres=r.info["metres"], seed=seed_of(scene, sensor),
                     drawn=r.info, sim_seconds=round(time.perf_counter() - t0, 1))
        for m in methods:
            if m in entry:
                continue
            t0 = time.perf_counter()
            poses, _ = run_method(m, scans)
            met = kitti_metrics(gt, poses)
            entry[m] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in met.items()}
            entry[m]["seconds"] = round(time.perf_counter() - t0, 1)
            print(key, m, f"t_rel {met['t_rel']:.3f} % r_rel {met['r_rel']:.3f}", flush=True)
        results[key] = entry
        path.write_text(json.dumps(results, indent=1))
    body = {k: v for k, v in results.items() if not k.startswith("_")}
    (a.out / "realism.md").write_text(table(body) + "\n")
    print(table(body))


if __name__ == "__main__":
    main()
