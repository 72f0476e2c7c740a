"""How long ``Odometry.adapt`` takes, and what it does to the held-back loss (and, with the
sequence's ground truth, to t_rel): unsupervised fine-tuning on a simulated or given drive.

    python benchmarks/bench_adapt.py [--device cpu|cuda] [--model lite|default] [--frames 200]
                                     [--data ROOT --seq NAME] [--scene urban] [--sensor hdl64]
                                     [--seed 0] [--sim-dir DIR] [--sim-workers N]
                                     [--steps N] [--time-budget S]
                                     [--azimuth-steps N]
                                     [--threads N] [--score] [--profile N] [--peer]
                                     [--json out.json]

Targets (docs/benchmarks.md): the default model adapts on 1000 frames in at most 2 minutes on
one H100; lite on 200 frames in at most 10 minutes on 2 CPU cores, each with adapt's default
number of steps (5 epochs over the pairs trained on) and everything included: preprocessing
the frames, the held-back evaluations and the steps. The drive is simulated (``--scene``,
``--sensor``, raw scans as a real sensor gives them) into a temporary KITTI layout, or into
``--sim-dir`` once and reused, or read from ``--data ROOT --seq NAME``. A run on fewer frames
than a target names prints, beside what it measured, the time the target's frame count would
take by scaling its preprocessing and its steps linearly with the frames (adapt's default
steps grow with the pairs), marked as extrapolated. ``--score`` runs the odometry over the
drive before and after and prints t_rel against the ground truth (not counted in the time).
The shipped weights are adapted in memory only; nothing is written. ``--profile N`` (CUDA):
after the timed run, N more steps of adapt under torch.profiler, printing the ops by their
own CUDA time and by their own CPU time and how long the GPU was busy (a diagnosis of where
a step's time goes, not a speed). ``--peer``: the same adaptation once more, from the same
weights, with every step's loss read back from the device at once
(``adapt.LOSS_READ_EVERY = 1``) and the backward formulas of knn and group re-checking their
forward's indices (``ops._registrations.BACKWARD_CHECKS``): the row the host waits removed
are measured against, in the same run. With it both ways run three untimed steps first, then
``--repeat`` (2) timed runs each, in turn, from fresh weights; the fastest of each is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _gpu_timeline import activities, kernel_summary  # noqa: E402
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo import adapt as adapt_mod  # noqa: E402
from unpwc_svdlo import build_info  # noqa: E402
from unpwc_svdlo import odometry as odo_mod  # noqa: E402
from unpwc_svdlo.data import open_sequence, simulate  # noqa: E402
from unpwc_svdlo.ops import _registrations  # noqa: E402

TARGETS = {("cuda", "default"): (1000, 120.0, "one H100, default model, 1000 frames"),
           ("cpu", "lite"): (200, 600.0, "2 CPU cores, lite model, 200 frames")}


def t_rel(odo, seq) -> float | None:
    from unpwc_svdlo.eval import kitti_metrics

    if seq.poses is None:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traj = odo.run(seq, progress=False)
    return float(kitti_metrics(seq.poses, traj.poses)["t_rel"])


def sequence(args, tmp: str):
    if args.data is not None:
        return open_sequence(args.data, args.seq)
    root = Path(args.sim_dir or tmp)
    mark = root / (f"{args.scene}-{args.sensor}-{args.seed}-{args.frames}-"
                   f"{args.azimuth_steps}.done")
    if not mark.is_file():
        t0 = time.perf_counter()
        simulate(root, seq="00", frames=args.frames, seed=args.seed, scene=args.scene,
                 sensor=args.sensor, azimuth_steps=args.azimuth_steps,
                 workers=args.sim_workers)
        mark.write_text("simulated\n")
        print(f"simulated {args.frames} frames ({args.scene}, {args.sensor}) in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return open_sequence(root, "00")


def profile_steps(odo, seq, steps: int, top: int = 15) -> dict:
    """``steps`` more steps of ``odo.adapt`` on ``seq`` under torch.profiler (the frames'
    preprocessing included, as adapt does it): the ops by own CUDA and own CPU time, printed,
    and the GPU's busy time."""
    with torch.profiler.profile(activities=activities()) as prof:
        t0 = time.perf_counter()
        s = odo.adapt(seq, steps=steps, progress=False)
        torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    avg = prof.key_averages()
    for key in ("self_cuda_time_total", "self_cpu_time_total"):
        print(avg.table(sort_by=key, row_limit=top), flush=True)
    out = {"steps": s.steps, "wall_s": round(wall, 3), "preprocess_s": s.preprocess_seconds,
           **kernel_summary(prof)}
    print(f"profiled adapt: {s.steps} steps, {wall:.2f} s wall (preprocessing "
          f"{s.preprocess_seconds:.2f} s), the GPU busy {out['gpu_busy_s']:.2f} s", flush=True)
    return out


def timed_adapt(args, seq, odo):
    """``(summary, odo)`` of one adaptation of ``odo`` on ``seq`` with the options given."""
    if args.device == "cuda":
        torch.cuda.synchronize()
    return odo.adapt(seq, steps=args.steps, time_budget=args.time_budget, progress=False), odo


def fresh(args):
    """The shipped weights of ``args.model`` on ``args.device``, loaded anew."""
    return odo_mod.Odometry.from_pretrained(device=args.device, name=args.model)


def warm_up(args, seq) -> None:
    """Three steps of each way, untimed (the allocator's blocks, cuBLAS's handles, the
    pinned pool), so that neither timed way pays them."""
    short = argparse.Namespace(**{**vars(args), "steps": 3, "time_budget": None})
    timed_adapt(short, seq, fresh(args))
    peer_run(short, seq, quiet=True)


def peer_run(args, seq, quiet=False) -> dict:
    """The same adaptation from the same weights, every step's loss read at once and the
    backward re-checking the forward's indices (module settings put back after it)."""
    odo = fresh(args)
    saved = adapt_mod.LOSS_READ_EVERY, _registrations.BACKWARD_CHECKS
    adapt_mod.LOSS_READ_EVERY, _registrations.BACKWARD_CHECKS = 1, True
    try:
        if args.device == "cuda":
            torch.cuda.synchronize()
        s = odo.adapt(seq, steps=args.steps, time_budget=args.time_budget, progress=False)
    finally:
        adapt_mod.LOSS_READ_EVERY, _registrations.BACKWARD_CHECKS = saved
    train_s = s.seconds - s.preprocess_seconds
    out = dict(what="every loss read at once, the backward re-checking indices",
               seconds=s.seconds, steps=s.steps, train_s=round(train_s, 2),
               s_per_step=round(train_s / s.steps, 3) if s.steps else None,
               loss_after=s.loss_after)
    if not quiet:
        print(f"peer: {s.steps} steps in {s.seconds:.1f} s ({out['s_per_step']} s a step)",
              flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--model", default="lite", choices=["default", "lite"])
    p.add_argument("--frames", type=int, default=60, help="frames to simulate")
    p.add_argument("--data", type=Path, default=None, help="a KITTI layout instead")
    p.add_argument("--seq", default=None, help="the sequence under --data")
    p.add_argument("--scene", default="urban")
    p.add_argument("--sensor", default="hdl64")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--azimuth-steps", type=int, default=None,
                   help="columns a sweep (default: the sensor's; fewer: a quick look)")
    p.add_argument("--sim-dir", type=Path, default=None,
                   help="simulate into this folder once and reuse it")
    p.add_argument("--sim-workers", type=int, default=max(1, (os.cpu_count() or 1) - 1),
                   help="processes casting the drive's frames (default: the cores but one; "
                        "the scans are the same)")
    p.add_argument("--steps", type=int, default=None, help="adapt's steps (default: its own)")
    p.add_argument("--time-budget", type=float, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--score", action="store_true", help="t_rel before and after")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="CUDA: N more adapt steps under torch.profiler, ops ranked")
    p.add_argument("--peer", action="store_true",
                   help="also with every loss read at once and the backward checked")
    p.add_argument("--repeat", type=int, default=2,
                   help="with --peer: timed runs of each way, in turn (the fastest kept)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    if (args.data is None) != (args.seq is None):
        sys.exit("bench_adapt: --data and --seq go together")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not (torch.cuda.is_available() and build_info()["cuda"]):
        sys.exit("bench_adapt: --device cuda needs a GPU and a build with CUDA kernels")
    if args.profile < 0 or (args.profile and args.device != "cuda"):
        sys.exit("bench_adapt: --profile takes a number of steps >= 0, on --device cuda")
    machine = torch.cuda.get_device_name() if args.device == "cuda" else cpu_model()
    print(f"{machine}, {torch.get_num_threads()} threads, torch {torch.__version__}",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_adapt_") as tmp:
        seq = sequence(args, tmp)
        odo = fresh(args)
        before = t_rel(odo, seq) if args.score else None
        if args.peer:       # both ways timed after the same warm-up, in turn, best kept
            warm_up(args, seq)
            runs, peers = [], []
            for _ in range(args.repeat):
                runs.append(timed_adapt(args, seq, fresh(args)))
                peers.append(peer_run(args, seq))
            runs.sort(key=lambda r: r[0].seconds)
            s, odo = runs[0]
            peer = min(peers, key=lambda r: r["seconds"])
            peer["seconds_runs"] = [r["seconds"] for r in peers]
        else:
            s, odo = timed_adapt(args, seq, odo)
            peer = None
        after = t_rel(odo, seq) if args.score else None
        profiled = profile_steps(odo, seq, args.profile) if args.profile else None
    train_s = s.seconds - s.preprocess_seconds
    row = dict(machine=machine, threads=torch.get_num_threads(), device=args.device,
               model=args.model, frames=s.frames, steps=s.steps, batch=s.batch_size,
               seconds=s.seconds, preprocess_s=s.preprocess_seconds,
               preprocess_ms_per_frame=round(1e3 * s.preprocess_seconds / s.frames, 1),
               train_s=round(train_s, 2),
               s_per_step=round(train_s / s.steps, 3) if s.steps else None,
               pairs_per_s=round(s.steps * s.batch_size / train_s, 2) if s.steps else None,
               loss_before=s.loss_before, loss_after=s.loss_after, kept=s.kept,
               stopped=s.stopped, t_rel_before=before, t_rel_after=after)
    target = TARGETS.get((args.device, args.model))
    if target is not None and args.steps is None and args.time_budget is None:
        frames, limit, what = target
        scale = frames / s.frames
        est = s.seconds * scale
        row["target"] = f"<= {limit:g} s on {what}"
        row["target_estimate_s" if scale != 1 else "target_measured_s"] = round(est, 1)
        note = "measured" if scale == 1 else f"extrapolated linearly from {s.frames} frames"
        row["target_note"] = f"{est:.0f} s ({note}): " + ("met" if est <= limit else "missed")
    if profiled is not None:
        row["profile"] = profiled
    if peer is not None:
        row["peer"] = peer
        row["vs_peer"] = round(peer["seconds"] / s.seconds, 3)
    print(json.dumps(row), flush=True)
    print(f"\n{s.message}")
    if "target_note" in row:
        print(f"target {row['target']}: {row['target_note']}")
    if args.json:
        args.json.write_text(json.dumps(row, indent=1))


if __name__ == "__main__":
    main()
