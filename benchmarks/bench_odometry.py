"""Odometry throughput on 120k-point scans, reading and preprocessing included, beside
KISS-ICP; and a long stream through ``Odometry.step`` (or ``run``) that shows memory staying
flat.

    python benchmarks/bench_odometry.py [--device cpu|cuda] [--frames 30] [--models default,lite]
                                        [--refine p2pl] [--no-kiss] [--threads N] [--quick]
                                        [--prefetch N] [--repeat R] [--json out.json]
                                        [--breakdown] [--passes 1,2,3] [--deskew]
                                        [--workers 1,2,3] [--[no-]network-thread]
                                        [--shared-encoder on,off] [--device-timeline]
    python benchmarks/bench_odometry.py --stream 10000 [--model lite] [--device cpu|cuda]
                                        [--via step|run]

Throughput: a simulated street (about 118k points a scan) is written to a temporary KITTI
layout and read back through ``open_sequence``, so every frame pays for reading its ``.bin``,
the preprocessing (U-drop, voxel means, C0 points, normals) and the network. Frames per
second = frames / wall time of ``Odometry.run`` after a warm-up (three frames on the CPU;
on CUDA enough to fill the pipeline). Every model gets two rows from the same process: the
pipelined run (``prefetch`` from ``--prefetch``, else run's default: background threads
read, and on CUDA copy and preprocess, the next scans while the network runs) and its peer
with ``prefetch=0`` (everything on the calling thread, one frame after the other). "vs
prefetch 0" is the ratio of their frames/s, and says whether both gave the same poses bit
for bit. ``--repeat R`` runs every row and its peer R times in turns (round r times each
way once, every model, worker count and encoder setting, after all are warmed up, so that a
host whose speed drifts during the call shifts them alike) and keeps the fastest of each
(``fps_runs`` lists every run). KISS-ICP
(``pip install kiss-icp``) runs on the same sequence, on the CPU, with its own threads.
``--threads`` sets torch's CPU threads. On a machine whose cores other processes share,
OpenMP's spinning barriers can make a 2-thread run 20x slower (measured on the 2-core VM);
``OMP_WAIT_POLICY=PASSIVE`` in the environment or ``--threads 1`` avoids it.

``--breakdown``: one more pipelined run per model, its runner's timeline printed as
seconds and shares of the wall time: on the calling thread the batched network call (its
host syncs included), the per-frame steps, the waits for the stage's CUDA events and for
frames from the pipeline; in the background the reading (the reader thread) and the
preprocessing (the stage thread; the calling thread where there is none, as on the CPU).
A diagnosis of where the frames per second go, not a speed claim.

``--passes 1,2,3``: each model runs once per number of network passes a pair
(``Odometry(passes=N)``), so the rows give the cost of each further pass; ``--deskew`` runs
every row with ``Odometry(deskew=True)``. ``--batch-size 16,32``: each model runs once per
batch size. ``--workers 1,2,3``: each model runs once per
number of preparing threads of the staged runner (``StagedRunner(workers=W)``; without the
option, the runner's default); ``--[no-]network-thread`` sets the staged runner's network
thread (``StagedRunner(network_thread=...)``; default: on in the hybrid mode on CUDA).
``--shared-encoder on,off``: each model runs with a batch's consecutive pairs encoded as one
chain (on, ``Odometry``'s way: each cloud through the encoder once) and as separate pairs
(off), the same poses either way. ``--queue-ahead on,off``: the staged runner queues each
batch on the device before reading the one before back (on, its default on CUDA) or not.
``--retain-memory on,off``: each row with freed CPU memory kept in the process for reuse
(on, ``Odometry``'s default on the CPU: ``unpwc_svdlo.retain_cpu_memory``) and handed back
to the system (off), set before each of its runs. ``--device-timeline`` (CUDA): one more pipelined run per
model under torch.profiler, saying how long the GPU ran kernels, per stream, and which
kernels took the most of it (the profiler slows the host: a diagnosis, not a speed).

Stream: a handful of simulated scans are replayed back and forth, each with a small random
rigid perturbation (so 10k frames need no 10k ray casts), through ``Odometry.step`` (or, with
``--via run``, one pipelined ``Odometry.run`` whose reader takes them at most its prefetch
depth ahead); the resident set (VmRSS) and its peak (VmHWM) are printed after 100, 200, 500
frames and every 1000 frames.

Without shipped weights (``src/unpwc_svdlo/weights/*.pt``) the networks are randomly
initialised: the speed does not depend on the values, the accuracy does (none is shown).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _gpu_timeline import activities, kernel_summary  # noqa: E402
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo import build_info  # noqa: E402
from unpwc_svdlo.cpu_memory import retain_cpu_memory, retaining_cpu_memory  # noqa: E402
from unpwc_svdlo import odometry as odo_mod  # noqa: E402
from unpwc_svdlo.runners import StagedRunner, make_runner  # noqa: E402
from unpwc_svdlo.localmap import parse_refine_config  # noqa: E402
from unpwc_svdlo.data import SimConfig, open_sequence, simulate, simulate_sequence  # noqa
from unpwc_svdlo.model import ModelConfig  # noqa: E402

TARGETS = {("cuda", "default"): (200.0, "one H100 with the CUDA kernels, default model"),
           ("cpu", "lite"): (5.0, "a 2-core CPU, lite model")}


def memory_mib() -> tuple[float, float]:
    """(current RSS, peak RSS) of this process in MiB (/proc/self/status, else getrusage)."""
    try:
        fields = dict(line.split(":", 1) for line in
                      Path("/proc/self/status").read_text().splitlines() if ":" in line)
        return (int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024)
    except (OSError, KeyError, ValueError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # KiB on Linux
        return float("nan"), peak


def make_odometry(name: str, device: str, refine: str | None, batch_size: int | None = None,
                  cuda_graphs: bool | None = None, passes: int = 1, deskew: bool = False,
                  refine_config=None):
    """``(Odometry, weights note)``: the shipped weights when there, else random ones."""
    path = Path(odo_mod.WEIGHTS_DIR) / f"{name}.pt"
    kw = dict(device=device, refine=refine, cuda_graphs=cuda_graphs, passes=passes,
              deskew=deskew)
    if refine_config is not None:
        kw["refine_config"] = refine_config
    if batch_size is not None:
        kw["batch_size"] = batch_size
    if path.is_file():
        return odo_mod.Odometry(weights=path, **kw), "shipped"
    cfg = ModelConfig.lite() if name == "lite" else ModelConfig()
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return odo_mod.Odometry(cfg, **kw), "random (not shipped yet)"


def timed_reads(seq, spent: dict):
    """``seq``'s scans, the seconds taken to read each added to ``spent`` (reader thread)."""
    it = iter(seq)
    while True:
        t0 = time.perf_counter()
        try:
            scan = next(it)
        except StopIteration:
            return
        spent["reading (reader)"] += time.perf_counter() - t0
        yield scan


def pipelined(args, workers, queue=None):
    """``Odometry.run``'s runner arguments of a pipelined row: ``--runner`` and
    ``--prefetch``, or a staged runner with ``workers`` preparing threads (and ``queue``:
    its ``queue_ahead``)."""
    if workers is None and args.network_thread is None and queue is None:
        return dict(prefetch=args.prefetch, runner=args.runner)
    return dict(runner=StagedRunner(args.prefetch, workers, args.network_thread, queue))


def breakdown(odo, seq, runner) -> dict:
    """One pipelined run of ``odo`` over ``seq``: the seconds of each stage of its runner's
    timeline (calling thread; the preparation as the stage thread reports it), the reader
    thread's reading, and the wall time."""
    spent: dict = defaultdict(float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        odo.run(timed_reads(seq, spent), progress=False, **runner)
        wall = time.perf_counter() - t0
    out = {"wall_s": round(wall, 3), "frames": len(seq), "runner": type(odo.runner).__name__}
    where = "stage" if isinstance(odo.runner, StagedRunner) else "main"
    for k, v in odo.runner.timeline.items():
        spent[f"{k} ({where if k == 'preparation' else 'main'})"] += v
    out.update({k: round(v, 3) for k, v in sorted(spent.items())})
    return out


def device_timeline(odo, seq, runner, top: int = 8) -> dict:
    """One pipelined run of ``odo`` over ``seq`` under torch.profiler (CUDA activity, every
    thread's kernels): the wall time, the seconds the GPU ran at least one kernel of the run
    (the union of the kernels' spans), each stream's, and the kernels taking the most GPU
    time. The profiler slows the host down, so the wall time is longer than an unprofiled
    run's; the busy share says whether the GPU or the host is the bound."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with torch.profiler.profile(activities=activities()) as prof:
            t0 = time.perf_counter()
            odo.run(seq, progress=False, **runner)
            torch.cuda.synchronize()
            wall = time.perf_counter() - t0
    return {"wall_s": round(wall, 3), "frames": len(seq), **kernel_summary(prof, top)}


def set_retain(retain: bool | None) -> None:
    """``--retain-memory``'s choice for the next run (None: leave it as Odometry set it)."""
    if retain is not None:
        retain_cpu_memory(retain)


def on_off(text: str, option: str) -> list[bool]:
    """``on``, ``off`` or ``on,off`` -> [True], [False], [True, False]; a clear exit else."""
    words = [w.strip() for w in text.split(",") if w.strip()]
    if not words or any(w not in ("on", "off") for w in words):
        sys.exit(f"bench_odometry: {option} takes on, off or on,off, got {text!r}")
    return [w == "on" for w in words]


def throughput(args, device: str) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_odometry_") as tmp:
        t0 = time.perf_counter()
        # One folder per frame count: a drive of another length is another simulation.
        root = Path(args.sim_dir) / f"frames_{args.frames}" if args.sim_dir else Path(tmp)
        kept = args.sim_dir is not None and (root / "done").is_file()
        if not kept:
            simulate(root, seq="00", frames=args.frames, seed=5, scene="legacy-street",
                     workers=args.sim_workers)
            if args.sim_dir is not None:
                (root / "done").write_text("simulate seq 00, seed 5\n")
        seq = open_sequence(root, "00")
        print(f"{'reused' if kept else 'simulated'} {len(seq)} frames in "
              f"{time.perf_counter() - t0:.1f} s ({len(seq[0])} points in frame 0), in a KITTI "
              f"layout", flush=True)
        t0 = time.perf_counter()
        for _ in seq:
            pass
        read_ms = (time.perf_counter() - t0) / len(seq) * 1e3
        print(f"reading alone: {read_ms:.1f} ms a frame", flush=True)
        # Every way is set up and warmed up first, then timed in turns (round r runs each
        # way once, pipelined and serial), so that a host whose speed drifts during the call
        # shifts every way alike.
        ways_all = []
        for name, passes, workers, shared, size, queue, retain in [
                (m, n, w, s, b, q, r) for m in args.models for n in args.passes
                for w in args.workers for s in args.shared for b in args.batch_sizes
                for q in args.queue for r in args.retain]:
            odo, note = make_odometry(name, device, args.refine, size,
                                      args.cuda_graphs, passes, args.deskew, args.refine_config)
            odo.estimator.shared_encoder = shared
            label = f"UnPWC-SVDLO {name}" + (f" + {args.refine}" if args.refine else "") + \
                (f" ({args.refine_text})" if args.refine_text else "") + \
                (f", {passes} passes" if passes != 1 else "") + \
                (", deskew" if args.deskew else "") + \
                (f", {workers} workers" if workers is not None else "") + \
                (f", batch {size}" if len(args.batch_sizes) > 1 else "") + \
                ({True: ", queued ahead", False: ", not queued ahead", None: ""}[queue]) + \
                ({True: ", memory retained", False: ", memory not retained", None: ""}[retain]) + \
                ("" if shared else ", pairs encoded apart")
            kw = pipelined(args, workers, queue)
            runner = kw["runner"] if not isinstance(kw["runner"], (str, type(None))) else \
                make_runner(args.runner, args.prefetch, odo.device)
            depth = runner.read_ahead(odo.estimator, odo.batch_size)
            # Warm-up: both ways, on enough frames to fill the pipeline (pinned buffers,
            # the side stream, the allocator's blocks) on CUDA; three frames on the CPU.
            warm = [seq[i] for i in range(min(len(seq), 3 if device == "cpu"
                                              else depth + 2 * odo.batch_size))]
            ways = {args.prefetch: kw, 0: dict(prefetch=0)}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for pf in (args.prefetch, 0):
                    set_retain(retain)
                    odo.run(warm, progress=False, **ways[pf])
            ways_all.append(dict(name=name, passes=passes, shared=shared, odo=odo, note=note,
                                 retain=retain,
                                 label=label, kw=kw, runner=runner, depth=depth, ways=ways,
                                 best={}, walls=defaultdict(list)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(args.repeat):       # in turns, the faster of each kept
                for way in ways_all:
                    for pf in (args.prefetch, 0):
                        set_retain(way["retain"])
                        t0 = time.perf_counter()
                        traj = way["odo"].run(seq, progress=False, **way["ways"][pf])
                        wall = time.perf_counter() - t0
                        way["walls"][pf].append(wall)
                        if pf not in way["best"] or wall < way["best"][pf][0]:
                            way["best"][pf] = (wall, traj)
        for way in ways_all:
            name, passes, shared, odo, note, label, kw, runner, depth, best, walls = (
                way[k] for k in ("name", "passes", "shared", "odo", "note", "label", "kw",
                                 "runner", "depth", "best", "walls"))
            (wall, traj), (wall0, traj0) = best[args.prefetch], best[0]
            same = bool(np.array_equal(traj.poses, traj0.poses) and
                        np.array_equal(traj.score, traj0.score, equal_nan=True) and
                        np.array_equal(traj.skipped, traj0.skipped))
            diff = float(np.abs(traj.poses - traj0.poses).max())
            for pf, w, t, runs in ((depth, wall, traj, walls[args.prefetch]),
                                   (0, wall0, traj0, walls[0])):
                rows.append(dict(method=label, model=name, device=device, weights=note,
                                 network_thread=(runner.batches_ahead(odo.estimator)
                                                 if pf and hasattr(runner, "batches_ahead")
                                                 else None),
                                 passes=passes, deskew=args.deskew, shared_encoder=shared,
                                 workers=(runner.workers_for(odo.estimator)
                                          if pf and hasattr(runner, "workers_for") else None),
                                 queued_ahead=(runner.queues_ahead(odo.estimator)
                                               if pf and hasattr(runner, "queues_ahead")
                                               else None),
                                 memory_retained=(way["retain"] if way["retain"] is not None
                                                  else retaining_cpu_memory()),
                                 frames=len(seq), batch=odo.batch_size, prefetch=pf,
                                 cuda_graphs=bool(getattr(odo.forward, "replays", 0)),
                                 fps=round(len(seq) / w, 2),
                                 fps_runs=[round(len(seq) / x, 2) for x in runs],
                                 step_ms=round(float(np.median(t.runtime[1:])) * 1e3, 1)))
                if pf:
                    rows[-1].update(vs_prefetch_0=round(wall0 / wall, 3), same_as_prefetch_0=same,
                                    max_pose_diff=diff)
                    if args.breakdown:
                        parts = breakdown(odo, seq, kw)
                        rows[-1]["breakdown"] = parts
                        print(f"  {label}, where a pipelined run's time goes ("
                              f"{parts['wall_s']:.2f} s wall, {len(seq)} frames, "
                              f"{parts['runner']}):", flush=True)
                        for k, v in parts.items():
                            if k not in ("wall_s", "frames", "runner"):
                                print(f"    {k:34s} {v:7.3f} s  {v / parts['wall_s']:6.1%}")
                    if args.device_timeline and device == "cuda":
                        dt = device_timeline(odo, seq, kw)
                        rows[-1]["device_timeline"] = dt
                        print(f"  {label}, the GPU under the profiler: busy "
                              f"{dt['gpu_busy_s']:.3f} s of {dt['wall_s']:.3f} s wall "
                              f"({dt['gpu_busy_s'] / dt['wall_s']:.1%}), {dt['kernels']} "
                              f"kernels on {len(dt['streams'])} streams", flush=True)
                print(json.dumps(rows[-1]), flush=True)
        if args.kiss:
            from unpwc_svdlo.eval.baselines import run_kiss_icp
            try:
                t0 = time.perf_counter()
                _, secs = run_kiss_icp(seq)
                wall = time.perf_counter() - t0
                rows.append(dict(method="KISS-ICP", model="", device="cpu", weights="", batch="",
                                 prefetch="", frames=len(seq), fps=round(len(seq) / wall, 2),
                                 step_ms=round(float(np.median(secs[1:])) * 1e3, 1)))
                print(json.dumps(rows[-1]), flush=True)
            except ImportError:
                print("KISS-ICP skipped: pip install kiss-icp", flush=True)
    return rows


def stream_frames(n: int, seed: int = 0):
    """``n`` scans: 8 simulated ones replayed back and forth (0..7..0), each moved by a
    small random rigid motion (up to ~0.3 deg of yaw, a few cm) and copied."""
    scans, _, _ = simulate_sequence(SimConfig(frames=8, seed=seed, scene="legacy-street"))
    order = list(range(8)) + list(range(6, 0, -1))
    rng = np.random.default_rng(seed)
    for i in range(n):
        base = scans[order[i % len(order)]]
        a = rng.uniform(-0.005, 0.005)
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1]],
                       dtype=np.float32)
        out = base.copy()
        out[:, :3] = base[:, :3] @ rot.T + rng.normal(0, 0.02, 3).astype(np.float32)
        yield out


def stream(args, device: str) -> list[dict]:
    odo, note = make_odometry(args.model, device, args.refine)
    print(f"stream of {args.stream} frames through Odometry.{args.via}, model {args.model} "
          f"({note} weights), device {device}", flush=True)
    marks = {m for m in (100, 200, 500) if m < args.stream} | \
        set(range(1000, args.stream + 1, 1000)) | {args.stream}
    rows = []
    t0 = time.perf_counter()
    last = [0, t0]

    def mark(i):
        now = time.perf_counter()
        rss, peak = memory_mib()
        row = dict(frames=i, rss_mib=round(rss, 1), peak_rss_mib=round(peak, 1),
                   seconds=round(now - t0, 1),
                   fps_recent=round((i - last[0]) / (now - last[1]), 2))
        last[:] = [i, now]
        if device == "cuda":
            row["cuda_peak_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)

    def marked(frames):
        """The frames, marking memory as ``run``'s reading thread takes frame i (at most
        the prefetch depth ahead of the network)."""
        for i, scan in enumerate(frames, 1):
            yield scan
            if i in marks:
                mark(i)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.via == "run":
            odo.run(marked(stream_frames(args.stream)), progress=False, prefetch=args.prefetch)
        else:
            for i, scan in enumerate(stream_frames(args.stream), 1):
                odo.step(scan)
                if i in marks:
                    mark(i)
    for a, b in ((rows[0], rows[-1]), (next((r for r in rows if r["frames"] == 1000), None),
                                       rows[-1])):
        if a is not None and a is not b:
            print(f"RSS at {a['frames']} frames {a['rss_mib']} MiB, at {b['frames']} "
                  f"{b['rss_mib']} MiB ({b['rss_mib'] - a['rss_mib']:+.1f} MiB); peak RSS "
                  f"(VmHWM) {a['peak_rss_mib']} -> {b['peak_rss_mib']} MiB")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--frames", type=int, default=60, help="throughput: frames of the drive")
    p.add_argument("--models", default="default,lite", help="throughput: comma-separated")
    p.add_argument("--refine", default=None, choices=["p2pl"], help="the hybrid mode")
    p.add_argument("--refine-config", dest="refine_text", default="", metavar="KEY=VALUE,...",
                   help="the hybrid mode's RefineConfig fields, e.g. map_every=2")
    p.add_argument("--no-kiss", dest="kiss", action="store_false", help="skip KISS-ICP")
    p.add_argument("--stream", type=int, default=None, nargs="?", const=10000,
                   help="long-stream mode over N frames (default 10000)")
    p.add_argument("--model", default="lite", choices=["default", "lite"], help="stream model")
    p.add_argument("--quick", action="store_true", help="10 frames, lite model only")
    p.add_argument("--batch-size", dest="batch_sizes", default=None,
                   help="frame pairs per network call in Odometry.run, comma-separated (a "
                        "row each; default: Odometry's, 16 on CUDA)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice)")
    p.add_argument("--runner", choices=["prefetch", "staged"], default=None,
                   help="the pipelined rows' runner (staged: the scans also prepared in the "
                        "stage thread, on CUDA on a second stream); default: Odometry.run's "
                        "own choice, staged on CUDA")
    p.add_argument("--prefetch", type=int, default=None,
                   help="Odometry.run's prefetch for the pipelined rows (default: its own, "
                        "twice the batch); every model also gets a prefetch-0 row")
    p.add_argument("--cuda-graphs", action=argparse.BooleanOptionalAction, default=None,
                   help="Odometry's cuda_graphs (default: its own choice, on CUDA)")
    p.add_argument("--repeat", type=int, default=1,
                   help="timed runs of each way (every row and its serial peer), in turns: "
                        "round r runs each once; the fastest is kept")
    p.add_argument("--via", default="step", choices=["step", "run"],
                   help="stream mode: frame by frame through step, or one pipelined run")
    p.add_argument("--switch-interval", type=float, default=None,
                   help="sys.setswitchinterval seconds for this process (diagnosis: how much "
                        "the pipeline's threads wait for the GIL; Python's default 0.005)")
    p.add_argument("--breakdown", action="store_true",
                   help="throughput: one more pipelined run timing its parts (diagnosis)")
    p.add_argument("--sim-dir", type=Path, default=None,
                   help="throughput: simulate the drive into this folder once and reuse it "
                        "in later runs with the same --frames (default: a temporary folder)")
    p.add_argument("--sim-workers", type=int, default=max(1, (os.cpu_count() or 1) - 1),
                   help="throughput: processes casting the drive's frames (default: the cores "
                        "but one; the scans are the same)")
    p.add_argument("--passes", default="1",
                   help="throughput: network passes a pair, comma-separated (a row each)")
    p.add_argument("--deskew", action="store_true",
                   help="throughput: deskew every scan (Odometry(deskew=True))")
    p.add_argument("--workers", default=None,
                   help="throughput: the staged runner's preparing threads, comma-separated "
                        "(a row each; default: the runner's own)")
    p.add_argument("--network-thread", action=argparse.BooleanOptionalAction, default=None,
                   help="throughput: the staged runner's network thread (StagedRunner("
                        "network_thread=...); default: its own choice, on in the hybrid "
                        "mode on CUDA)")
    p.add_argument("--shared-encoder", dest="shared_text", default="on", metavar="on,off",
                   help="throughput: consecutive pairs of a batch share their clouds' "
                        "encoding (on, Odometry's way) or are encoded apart (off); "
                        "'on,off' runs both")
    p.add_argument("--queue-ahead", dest="queue_text", default=None, metavar="on,off",
                   help="throughput: the staged runner queues each batch before reading the "
                        "one before back (on; its default on CUDA) or not (off); 'on,off' "
                        "runs both")
    p.add_argument("--retain-memory", dest="retain_text", default=None, metavar="on,off",
                   help="throughput: each row with freed CPU memory kept in the process "
                        "(on; Odometry's default on the CPU, retain_cpu_memory) or handed "
                        "back to the system (off); 'on,off' runs both, set before each run")
    p.add_argument("--device-timeline", action="store_true",
                   help="CUDA: one more pipelined run per model under torch.profiler: how "
                        "long the GPU was busy, per stream, and its costliest kernels")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    try:
        args.refine_config = parse_refine_config(args.refine_text)
    except ValueError as err:
        sys.exit(f"bench_odometry: --refine-config: {err}")
    if args.refine_config is not None and args.refine is None:
        sys.exit("bench_odometry: --refine-config sets the hybrid mode's refinement; "
                 "add --refine p2pl")
    for opt in ("passes", "workers", "batch_sizes"):
        text = getattr(args, opt)
        if text is None:
            setattr(args, opt, [None])
            continue
        flag = "batch-size" if opt == "batch_sizes" else opt
        refused = f"bench_odometry: --{flag} takes positive integers, got {text!r}"
        try:
            vals = [int(n) for n in text.split(",") if n.strip()]
        except ValueError:
            sys.exit(refused)
        if not vals or min(vals) < 1:
            sys.exit(refused)
        setattr(args, opt, vals)
    if args.switch_interval is not None:
        if not args.switch_interval > 0:
            sys.exit("bench_odometry: --switch-interval must be positive")
        sys.setswitchinterval(args.switch_interval)
    if args.threads is not None:
        if args.threads < 1:
            sys.exit("bench_odometry: --threads must be at least 1")
        torch.set_num_threads(args.threads)
    args.models = [m.strip() for m in args.models.split(",") if m.strip()]
    if args.quick:
        args.frames, args.models = min(args.frames, 10), ["lite"]
    if any(m not in ("default", "lite") for m in args.models):
        sys.exit(f"bench_odometry: --models takes default and lite, got {args.models}")
    args.queue = on_off(args.queue_text, "--queue-ahead") if args.queue_text else [None]
    args.shared = on_off(args.shared_text, "--shared-encoder")
    args.retain = on_off(args.retain_text, "--retain-memory") if args.retain_text else [None]
    if args.frames < 4:
        sys.exit("bench_odometry: --frames must be at least 4")
    if args.prefetch is not None and args.prefetch < 1:
        sys.exit("bench_odometry: --prefetch must be at least 1 (prefetch 0 is the peer row)")
    if args.repeat < 1:
        sys.exit("bench_odometry: --repeat must be at least 1")
    if args.device == "cuda" and not (torch.cuda.is_available() and build_info()["cuda"]):
        sys.exit("bench_odometry: --device cuda needs a GPU and a build with CUDA kernels")
    machine = torch.cuda.get_device_name() if args.device == "cuda" else cpu_model()
    head = f"{machine}, {torch.get_num_threads()} threads, torch {torch.__version__}" + (
        f", switch interval {sys.getswitchinterval() * 1e3:g} ms" if args.switch_interval else "")
    print(head, flush=True)
    if args.stream is not None:
        if args.stream < 1:
            sys.exit("bench_odometry: --stream must be at least 1")
        result = dict(machine=machine, stream=stream(args, args.device))
    else:
        rows = throughput(args, args.device)
        print(f"\n{head}\n")
        print("| method | device | weights | batch | prefetch | frames | frames/s (reading "
              "included) | vs prefetch 0 | median step ms | target |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in rows:
            target = TARGETS.get((r["device"], r["model"]))
            t = f">= {target[0]:g} on {target[1]}" if target and r["prefetch"] != 0 else ""
            if t and r["device"] == args.device:
                t += ": met" if r["fps"] >= target[0] else ": missed"
            vs = ""
            if "vs_prefetch_0" in r:
                vs = f"{r['vs_prefetch_0']:.2f}x" + ("" if r["same_as_prefetch_0"] else
                                                     f" (poses differ: {r['max_pose_diff']:.1e})")
            print(f"| {r['method']} | {r['device']} | {r['weights']} | {r['batch']} | "
                  f"{r['prefetch']} | {r['frames']} | {r['fps']} | {vs} | {r['step_ms']} | "
                  f"{t} |")
        print("\ntargets: >= 200 frames/s on one H100 with the CUDA kernels; >= 5 frames/s on a "
              "2-core CPU with the lite model")
        result = dict(machine=machine, rows=rows)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
