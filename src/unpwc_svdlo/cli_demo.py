"""``unpwc-svdlo demo``: the odometry beside the classical baselines on one simulated drive.

The drive comes from the library's simulator (:data:`DRIVE`: a suburban street with turns,
long enough for the KITTI metric's 100 m segments). The odometry runs in its default mode
(``odometry.DEFAULT_REFINE``) with the shipped weights, and frame-to-frame ICP-po2pl
(``eval.baselines.run_icp_odometry``) and KISS-ICP (``eval.baselines.run_kiss_icp``, when
the optional ``kiss-icp`` package is installed) run on the same scans. Each is scored
against the simulator's ground truth: t_rel and r_rel (``eval.kitti_metrics``), the mean
per-frame error (``eval.frame_errors``) and frames per second, printed as a table and
written to ``demo_metrics.json``; ``demo.png`` shows every trajectory from above and each
method's per-frame translation error under it.

On a CPU the demo takes the lite network (the paper-sized one costs about 7x as much there),
which keeps the whole command within 2 minutes on 2 cores (README).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import typer

from unpwc_svdlo.cli_run import summary, tracked, write_outputs

# The default drive: a suburban street seen by a 32-beam sensor at 1024 columns (about 28k
# points a scan), 120 frames at 10 Hz. Seed 231 covers 158 m at 11-15 m/s through a left
# and then a right bend (92 deg of turning in all): enough for the KITTI metric's 100 m
# segments in few frames, which keeps the demo within its time budget (README). The drive
# is drawn from the seed and the frame count together.
DRIVE = dict(scene="suburban", sensor="hdl32", azimuth_steps=1024)
FRAMES = 120
SEED = 231
# KISS-ICP as it runs on KITTI: 100 m range, no deskewing; its threads are the demo's.
KISS = {"max_range": 100.0, "deskew": False}
# CPU threads of every method (torch's intra-op pool, our kernels', KISS-ICP's). One: the
# frames/s compare like with like, KISS-ICP's figures are reproducible (with several
# threads its parallel reductions make runs differ in their last bits), and the demo's time
# does not depend on other work on the machine (threads that share a busy core spend most
# of their time waiting for each other; docs/decisions.md).
THREADS = 1


@dataclasses.dataclass
class Result:
    """One method's trajectory over the demo's frames and its per-frame seconds."""

    key: str                   # demo_KEY.txt; the name in demo_metrics.json
    label: str
    poses: object              # (K, 4, 4) lidar-frame poses, frame 0 = identity
    seconds: object            # (K,) processing seconds a frame (frame 0 counts 0)


def pick_lite(lite: bool | None, weights: Path | None, device: str) -> bool:
    """``--lite`` / ``--no-lite`` as given; unset: the lite network on a CPU where it is
    shipped (the demo's time budget), otherwise what ``Odometry.from_pretrained`` picks."""
    if lite is not None or weights is not None:
        return bool(lite)
    from unpwc_svdlo import odometry

    shipped = (Path(odometry.WEIGHTS_DIR) / "lite.pt").is_file()
    return shipped and odometry.resolve_device(device).type == "cpu"


def method_label(odo, used: str) -> str:
    model = used.removeprefix("shipped ") if used.startswith("shipped ") else "own weights"
    mode = f" + {odo.refine}" if odo.refine else " (network alone)"
    return f"UnPWC-SVDLO {model}{mode}"


def scores(gt, res: Result) -> tuple[dict, object]:
    """The table's figures of one method against the ground truth ``gt`` (K, 4, 4), and its
    (K-1,) per-frame translation errors in metres."""
    import numpy as np

    from unpwc_svdlo.eval import frame_errors, kitti_metrics

    m = kitti_metrics(gt, res.poses)
    t_err, r_err = frame_errors(gt, res.poses)
    busy = float(np.sum(res.seconds[1:]))
    return {"label": res.label, "t_rel": m["t_rel"], "r_rel": m["r_rel"], "ate": m["ate"],
            "mode": m["mode"], "frame_error_cm": float(100.0 * t_err.mean()),
            "frame_error_deg": float(r_err.mean()),
            "fps": (len(res.seconds) - 1) / busy if busy > 0 else float("inf"),
            "seconds": float(np.sum(res.seconds))}, t_err


def table(rows: dict) -> str:
    """One line a method: t_rel %, r_rel deg/100 m, mean per-frame error cm / deg, frames/s."""
    width = max(len("method"), *(len(r["label"]) for r in rows.values()))
    head = (f"{'method':<{width}}  {'t_rel %':>8}  {'r_rel deg/100m':>14}  "
            f"{'frame err cm':>12}  {'frame err deg':>13}  {'frames/s':>8}")
    lines = [head, "-" * len(head)]
    for r in rows.values():
        lines.append(f"{r['label']:<{width}}  {r['t_rel']:>8.3f}  {r['r_rel']:>14.3f}  "
                     f"{r['frame_error_cm']:>12.2f}  {r['frame_error_deg']:>13.3f}  "
                     f"{r['fps']:>8.1f}")
    return "\n".join(lines)


def baselines(scans, progress: bool, threads: int) -> tuple[list[Result], list[str]]:
    """ICP-po2pl and, when installed, KISS-ICP (on ``threads`` threads) over ``scans``; the
    notes say what was left out and why."""
    from unpwc_svdlo.eval.baselines import run_icp_odometry, run_kiss_icp

    n = len(scans)
    poses, secs = run_icp_odometry(tracked(scans, n, "ICP-po2pl", progress), "po2pl")
    out, notes = [Result("po2pl", "ICP-po2pl (frame to frame)", poses, secs)], []
    try:
        poses, secs = run_kiss_icp(tracked(scans, n, "KISS-ICP", progress), **KISS,
                                   threads=threads)
        out.append(Result("kiss_icp", "KISS-ICP", poses, secs))
    except ImportError:
        notes.append("KISS-ICP left out: the optional kiss-icp package is not installed "
                     "(pip install kiss-icp)")
    return out, notes


def turned_deg(poses) -> float:
    """Total heading change of a drive (degrees, every turn counted)."""
    import numpy as np

    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    return float(np.degrees(np.abs(np.diff(yaw)).sum()))


def run_demo(out: Path, frames: int, seed: int, lite: bool | None, weights: Path | None,
             refine: str | None, device: str, batch_size: int | None, progress: bool,
             threads: int = THREADS) -> None:
    """The ``demo`` command's work (``cli.demo`` turns its errors into one line), every
    method on ``threads`` CPU threads; torch's thread count is restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        _demo(out, frames, seed, lite, weights, refine, device, batch_size, progress, threads)
    finally:
        torch.set_num_threads(before)


def _demo(out, frames, seed, lite, weights, refine, device, batch_size, progress, threads):
    import numpy as np

    from unpwc_svdlo.cli_run import frames_record, make_odometry, odometry_config, run_odometry
    from unpwc_svdlo.data import lidar_to_cam, write_kitti_cam0_poses, write_kitti_poses
    from unpwc_svdlo.data.simulate import TR_VELO_TO_CAM, SimConfig, simulate_sequence
    from unpwc_svdlo.eval.baselines import IcpConfig
    from unpwc_svdlo.eval.plots import plot_comparison

    t_start = time.perf_counter()
    odo, used = make_odometry(weights, pick_lite(lite, weights, device), None, device, refine,
                              "demo", batch_size)
    sim = SimConfig(frames=frames, seed=seed, **DRIVE)
    typer.echo(f"simulating a {frames}-frame {sim.scene} drive ({sim.sensor} lidar, "
               f"{sim.azimuth_steps} columns, seed {seed}) ...")
    t0 = time.perf_counter()
    scans, gt, stamps = result = simulate_sequence(sim)
    t_sim = time.perf_counter() - t0
    metres = result.info["metres"]
    typer.echo(f"simulated {_metres(metres)}, turning {turned_deg(gt):.0f} deg in all, "
               f"{np.mean([len(s) for s in scans]) / 1000:.0f}k points a scan "
               f"({t_sim:.0f} s)")

    traj, wall = run_odometry(odo, scans, stamps, progress)
    ours = Result("ours", method_label(odo, used), np.asarray(traj.poses), traj.runtime)
    others, notes = baselines(scans, progress, threads)
    results = [ours, *others]
    scored = {r.key: scores(gt, r) for r in results}
    rows = {key: row for key, (row, _) in scored.items()}

    out.mkdir(parents=True, exist_ok=True)
    for r in others:
        write_kitti_cam0_poses(out / f"demo_{r.key}.txt", r.poses, TR_VELO_TO_CAM)
    write_kitti_poses(out / "demo_gt.txt", lidar_to_cam(gt, TR_VELO_TO_CAM))
    title = f"{sim.scene} drive, {_metres(metres)}, {frames} frames ({sim.sensor})"
    plot_comparison(out / "demo.png", gt, {r.label: r.poses for r in results},
                    {r.label: scored[r.key][1] for r in results}, title=title)
    config = odometry_config(odo, command="demo", weights=used, simulator=vars(sim),
                             threads=threads,
                             baselines={"po2pl": dataclasses.asdict(IcpConfig()),
                                        "kiss_icp": {**KISS, "threads": threads}})
    extra = {"fps_wall": len(traj) / wall if wall > 0 else float("inf"),
             "degenerate_frames": [int(i) for i in np.flatnonzero(traj.degenerate)],
             **frames_record(traj, len(traj)), "label": ours.label, "drive": result.info,
             "methods": rows, "notes": notes,
             "seconds": {"simulation": t_sim, "total": time.perf_counter() - t_start}}
    m = write_outputs(out, "demo", traj.poses, traj.timestamps, traj.runtime, gt,
                      TR_VELO_TO_CAM, config, extra, plot=False)

    typer.echo(table(rows))
    typer.echo(_metric_note(m, metres))
    typer.echo(f"{ours.label} on {odo.device}: {summary(m)}; "
               f"{int(np.sum(traj.degenerate))} degenerate, {len(traj.skipped_frames)} "
               f"skipped frames")
    for note in notes:
        typer.echo(f"note: {note}")
    keys = ", ".join(f"demo_{r.key}.txt" for r in others)
    typer.echo(f"wrote {out}/demo.txt (ours, KITTI, cam0), demo_tum.txt, {keys}, "
               f"demo_gt.txt (ground truth), demo.png, demo_metrics.json, demo_config.json "
               f"in {time.perf_counter() - t_start:.0f} s")
    if odo.device.type == "cpu" and used == "shipped lite" and lite is None:
        typer.echo("note: on a CPU the demo takes the lite network (about 7x faster); "
                   "--no-lite runs the paper-sized default model")


def _metres(metres: float) -> str:
    return f"{metres:.0f} m" if metres >= 10 else f"{metres:.1f} m"


def _metric_note(m: dict, metres: float) -> str:
    if m["mode"] == "kitti":
        return (f"t_rel, r_rel: the KITTI metric (segments of 100-800 m, as many as the "
                f"{_metres(metres)} drive holds); frame err: the mean error of a frame-to-frame "
                f"motion")
    return (f"t_rel, r_rel: frame to frame, the drive is under 100 m: not comparable to "
            f"KITTI figures (the default --frames {FRAMES} covers more)")


__all__ = ["DRIVE", "FRAMES", "SEED", "THREADS", "run_demo"]
