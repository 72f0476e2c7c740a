"""Deskewing on distorted scans: does ``Odometry(deskew=True)`` make the trajectory better,
and what does it cost a frame? The benchmark that decides the option's default.

    python benchmarks/bench_deskew.py [--device cpu|cuda] [--models lite,default]
                                      [--frames 60] [--scene urban] [--sensor hdl64]
                                      [--seeds 0,1] [--refine p2pl] [--threads N]
                                      [--azimuth-steps N] [--json out.json]

Each seed simulates one drive twice: raw (every column in the sensor pose of its own firing
time, as a spinning lidar reports it) and motion-compensated (every point in the frame's
mid-sweep pose: what deskewing with the true motion would give, the ceiling). Every model
runs three ways on them: raw scans as they are, raw scans deskewed (the constant-velocity
model with the motion the odometry estimated for the frame before), and the compensated
scans. Printed: t_rel and r_rel (the KITTI metric; frame to frame under 100 m, as
``kitti_metrics`` says), the mean per-frame translation error (cm), and the milliseconds a
frame the deskewing itself takes on the device (timed alone on the raw scans).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo import build_info  # noqa: E402
from unpwc_svdlo import odometry as odo_mod  # noqa: E402
from unpwc_svdlo.data.deskew import deskew  # noqa: E402
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence  # noqa: E402
from unpwc_svdlo.eval import kitti_metrics  # noqa: E402


def frame_error_cm(gt: np.ndarray, est: np.ndarray) -> float:
    """Mean translation error of the frame-to-frame motions, in cm."""
    err = []
    for k in range(1, len(gt)):
        d = np.linalg.inv(np.linalg.inv(gt[k - 1]) @ gt[k]) @ (np.linalg.inv(est[k - 1]) @ est[k])
        err.append(np.linalg.norm(d[:3, 3]))
    return 100.0 * float(np.mean(err))


def deskew_ms(scans, poses, device: str) -> float:
    """Milliseconds a frame of :func:`deskew` alone (the true motion; the same work as any)."""
    dev = torch.device(device)
    pts = [torch.from_numpy(s[:, :3]).to(dev) for s in scans]
    motions = [np.linalg.inv(poses[k - 1]) @ poses[k] for k in range(1, len(poses))]
    deskew(pts[1], motions[0])                           # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for p, m in zip(pts[1:], motions):
        deskew(p, m)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0) / len(motions)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--models", default="lite,default")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--scene", default="urban")
    p.add_argument("--sensor", default="hdl64")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--azimuth-steps", type=int, default=None,
                   help="columns a sweep (default: the sensor's; fewer: a quick look)")
    p.add_argument("--refine", default=None, choices=["p2pl"])
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not (torch.cuda.is_available() and build_info()["cuda"]):
        sys.exit("bench_deskew: --device cuda needs a GPU and a build with CUDA kernels")
    machine = torch.cuda.get_device_name() if args.device == "cuda" else cpu_model()
    print(f"{machine}, {torch.get_num_threads()} threads, torch {torch.__version__}", flush=True)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    rows = []
    for seed in [int(s) for s in args.seeds.split(",") if s.strip()]:
        kw = dict(frames=args.frames, seed=seed, scene=args.scene, sensor=args.sensor,
                  azimuth_steps=args.azimuth_steps)
        raw, poses, _ = simulate_sequence(SimConfig(**kw))
        comp, _, _ = simulate_sequence(SimConfig(motion_compensated=True, **kw))
        ms = deskew_ms(raw, poses, args.device)
        print(f"seed {seed}: {len(raw)} frames, {len(raw[0])} points in frame 0; deskew "
              f"{ms:.1f} ms a frame on {args.device}", flush=True)
        for name in models:
            for way, scans, on in (("raw", raw, False), ("raw, deskewed", raw, True),
                                   ("compensated", comp, False)):
                odo = odo_mod.Odometry.from_pretrained(device=args.device, name=name,
                                                       refine=args.refine, deskew=on)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    traj = odo.run(scans, progress=False)
                    wall = time.perf_counter() - t0
                m = kitti_metrics(poses, traj.poses)
                rows.append(dict(seed=seed, model=name, refine=args.refine, scans=way,
                                 t_rel=round(m["t_rel"], 3), r_rel=round(m["r_rel"], 3),
                                 mode=m["mode"],
                                 frame_error_cm=round(frame_error_cm(poses, traj.poses), 2),
                                 fps=round(len(scans) / wall, 2), deskew_ms=round(ms, 2)))
                print(json.dumps(rows[-1]), flush=True)
    print(f"\n{machine}\n")
    print("| model | scans | seed | t_rel % | r_rel deg/100 m | frame error cm | frames/s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['model']}{' + ' + r['refine'] if r['refine'] else ''} | {r['scans']} | "
              f"{r['seed']} | {r['t_rel']} | {r['r_rel']} | {r['frame_error_cm']} | "
              f"{r['fps']} |")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
