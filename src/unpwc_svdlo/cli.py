"""The ``unpwc-svdlo`` command.

Conventions shared by every command: ``--data ROOT --seq NAME`` names a sequence in the
KITTI layout (``--scans FOLDER`` a folder of scans; ``run`` also takes ``--bag
FILE_OR_FOLDER [--topic T]``, a ROS bag or MCAP file, and ``--pcap FILE --meta JSON``, an
Ouster recording); ``--out DIR`` receives ``DIR/NAME.txt``
(estimated poses, KITTI format, in the cam0 frame of frame 0 via the sequence's ``Tr``, one
line a frame), ``DIR/NAME_tum.txt`` (TUM format, the lidar frame of frame 0, the sequence's
timestamps), ``DIR/NAME.png`` (top view), ``DIR/NAME_config.json`` (what the run was made
with) and, when ground truth exists, ``DIR/NAME_metrics.json`` (t_rel, r_rel, ATE, frames,
frames per second). ``--device`` is ``auto`` (CUDA when usable), ``cpu`` or ``cuda``. Bad
input ends in one ``error:`` line and exit code 1; ``run`` also exits with 3 when it
finished but skipped frames, and 130 when interrupted (:data:`RUN_EXIT_CODES`). Heavy
imports stay inside the commands so that ``--help`` and ``--version`` are quick; the work
is in :mod:`unpwc_svdlo.cli_run`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Optional

import typer

from unpwc_svdlo.cli_run import (EXIT_ERROR, EXIT_INTERRUPTED, EXIT_SKIPPED, CliError,
                                 check_bad_frames, check_device, check_refine, open_kitti,
                                 reported, summary, tracked, write_outputs)
from unpwc_svdlo.cli_demo import FRAMES as DEMO_FRAMES, SEED as DEMO_SEED, \
    THREADS as DEMO_THREADS
from unpwc_svdlo.odometry import DEFAULT_REFINE

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Deep unsupervised lidar odometry (UnPWC-SVDLO) and its tools.")

DEVICE = typer.Option("auto", callback=check_device, help="auto, cpu, cuda (or cuda:N).")
REFINE = typer.Option("none" if DEFAULT_REFINE is None else DEFAULT_REFINE,
                      callback=check_refine,
                      help="p2pl: the hybrid mode, each learned pose refined by point-to-plane "
                      "ICP against a local map; none: the learned network alone (the paper's "
                      "method).")
PROGRESS = typer.Option(True, help="Show progress bars (on stderr).")
BATCH = typer.Option(None, min=1, help="Frame pairs per network call (default: 16 on CUDA; "
                     "on the CPU 8 for lite, 1 for the default model).")
PASSES = typer.Option(1, min=1, help="Network passes a frame pair: pass n runs on frame k "
                      "moved by the motion of the passes before (1: the paper's single pass).")
DESKEW = typer.Option(False, help="Deskew each raw scan (points fired across the sweep) with "
                      "the last frame-to-frame motion before preprocessing.")
REFINE_DESKEW = typer.Option(False, help="In the hybrid mode, deskew the refinement's "
                             "downsampled scan only (registered twice, the second time with "
                             "the refined motion); the network keeps raw scans and its "
                             "batches. For raw scans; not with --deskew.")
BENCHES = ("kernels", "model", "odometry")
RUN_EXIT_CODES = (f"Exit codes: 0 every frame estimated; {EXIT_SKIPPED} finished, but frames "
                  f"were skipped (each got the constant-velocity guess; NAME_config.json and "
                  f"NAME_metrics.json list them with their reasons); {EXIT_ERROR} an error "
                  f"(bad input, or one that stopped the run); {EXIT_INTERRUPTED} interrupted "
                  f"(Ctrl-C). A run stopped by an error or Ctrl-C still writes the poses of "
                  f"the frames done, marked \"partial\": true in NAME_config.json.")


def _version(value: bool):
    if value:
        import unpwc_svdlo

        info = unpwc_svdlo.build_info()
        cuda = f"CUDA kernels built (CUDA {info['cuda_version']}, archs {info['cuda_archs']})" \
            if info["cuda"] else "CPU kernels only (no CUDA kernels built)"
        typer.echo(f"unpwc-svdlo {unpwc_svdlo.__version__}, torch {info['torch_version']}, "
                   f"{cuda}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Show the version and whether CUDA kernels are built.")):
    """unpwc-svdlo: see the sub-commands."""


@app.command()
def simulate(out: Optional[Path] = typer.Option(None, help="Root of the KITTI layout to "
                                                "write."),
             seq: str = typer.Option("00", help="Sequence name."),
             frames: int = typer.Option(200, min=2, help="Number of frames."),
             seed: int = typer.Option(0, help="Random seed (the output is deterministic)."),
             scene: str = typer.Option("urban", help="Scene family (--list shows them)."),
             sensor: str = typer.Option("hdl64", help="Sensor model (--list shows them)."),
             azimuth_steps: Optional[int] = typer.Option(
                 None, help="Columns a sweep (default: the sensor's)."),
             traffic: Optional[float] = typer.Option(
                 None, help="Traffic and pedestrian density, 0-5 (default: drawn, 0.3-1.5)."),
             weather: Optional[float] = typer.Option(
                 None, help="Share of returns lost to rain or fog, 0-0.9 (default: drawn)."),
             mount_height: Optional[float] = typer.Option(
                 None, help="Sensor height above the ground in m (default: drawn, 1.4-2.2)."),
             mount_pitch: Optional[float] = typer.Option(
                 None, help="Sensor pitch on the vehicle in degrees (default: drawn)."),
             motion_compensated: bool = typer.Option(
                 False, help="Write scans in the frame's sensor pose, as KITTI odometry does "
                 "(default: raw, each point in the pose of its own firing time)."),
             workers: int = typer.Option(
                 1, min=1, help="Processes casting the frames (the scans are the same)."),
             list_: bool = typer.Option(False, "--list", help="List scenes and sensors.")):
    """Simulate a lidar sequence and write it in the KITTI odometry layout."""
    from unpwc_svdlo.data.simulate import SimConfig, choices, simulate_sequence, \
        write_kitti_layout

    if list_:
        for what, table in choices().items():
            typer.echo(f"{what}:")
            for name, line in table.items():
                typer.echo(f"  {name:15s} {line}")
        return
    with reported("simulate"):
        if out is None:
            raise CliError("--out is required (the root of the KITTI layout to write)")
        cfg = SimConfig(frames=frames, seed=seed, scene=scene, sensor=sensor,
                        azimuth_steps=azimuth_steps, traffic=traffic, weather=weather,
                        mount_height=mount_height, mount_pitch_deg=mount_pitch,
                        motion_compensated=motion_compensated)
        try:
            cfg.check()
        except ValueError as err:   # the library's "simulate: ..." without the repeat
            raise CliError(str(err).removeprefix("simulate: ")) from None
        result = simulate_sequence(cfg, workers)
        folder = write_kitti_layout(out, seq, *result)
        (folder / "simulation.json").write_text(json.dumps(
            {"config": vars(cfg), "drawn": result.info}, indent=1))
    typer.echo(f"wrote {frames} frames ({result.info['metres']:.0f} m) to {folder}")


def write_results(out: Path, name: str, poses_lidar, seconds, seq, config=None) -> dict | None:
    """Poses (KITTI: cam0 frame of frame 0; TUM: lidar frame), a plot and, with ground
    truth, metrics for the frames of ``seq``."""
    return write_outputs(out, name, poses_lidar, getattr(seq, "timestamps", None), seconds,
                         getattr(seq, "poses", None), getattr(seq, "Tr", None), config)


@app.command()
def demo(out: Path = typer.Option(Path("demo_out"), help="Where poses, plot, metrics go."),
         frames: int = typer.Option(DEMO_FRAMES, min=2, help="Frames to simulate (the "
                                    "default drive covers 158 m, with turns; another count "
                                    "draws another drive)."),
         seed: int = typer.Option(DEMO_SEED, help="Simulator seed (the data is "
                                  "deterministic)."),
         lite: Optional[bool] = typer.Option(
             None, "--lite/--no-lite", show_default=False,
             help="The shipped 'lite' network, or the paper-sized default one (default: "
             "lite on a CPU, where the demo must stay quick; else the default model)."),
         weights: Optional[Path] = typer.Option(None, help="Your own checkpoint instead."),
         refine: Optional[str] = REFINE, device: str = DEVICE,
         batch_size: Optional[int] = BATCH,
         threads: int = typer.Option(DEMO_THREADS, min=1, help="CPU threads of every method "
                                     "(1: the frames/s compare like with like, and the time "
                                     "does not depend on other work on the machine)."),
         progress: bool = PROGRESS):
    """The main job on the built-in data: simulate a drive with turns, run the odometry and
    ICP-po2pl (and KISS-ICP when installed) on it, score every one against the simulator's
    ground truth (a table, demo.png, demo_metrics.json)."""
    from unpwc_svdlo.cli_demo import run_demo

    with reported("demo"):
        run_demo(out, frames, seed, lite, weights, refine, device, batch_size, progress,
                 threads)


def _frame_stats(traj, wall: float, total: int | None = None) -> dict:
    import numpy as np

    from unpwc_svdlo.cli_run import frames_record

    return {"fps_wall": len(traj) / wall if wall > 0 else float("inf"),
            "degenerate_frames": [int(i) for i in np.flatnonzero(traj.degenerate)],
            **frames_record(traj, len(traj) if total is None else total)}


@app.command(epilog=RUN_EXIT_CODES)
def run(out: Path = typer.Option(..., help="Where poses, plot, metrics go."),
        data: Optional[Path] = typer.Option(None, help="Root of a KITTI layout."),
        seq: Optional[str] = typer.Option(None, help="Sequence name under --data."),
        scans: Optional[Path] = typer.Option(None, help="A folder of scans instead."),
        poses: Optional[Path] = typer.Option(None, help="Ground truth for --scans (KITTI "
                                             "format, lidar frame)."),
        bag: Optional[Path] = typer.Option(None, help="A ROS 1 .bag, a ROS 2 bag folder or "
                                           "an .mcap file instead (its PointCloud2 messages; "
                                           "extras ros, mcap)."),
        topic: Optional[str] = typer.Option(None, help="The point-cloud topic of --bag "
                                            "(default: its only one)."),
        pcap: Optional[Path] = typer.Option(None, help="An Ouster .pcap instead (extra "
                                            "ouster)."),
        meta: Optional[Path] = typer.Option(None, help="The sensor metadata JSON of --pcap "
                                            "(default: FILE.json beside it)."),
        weights: Optional[Path] = typer.Option(None, help="Your checkpoint (default: the "
                                               "shipped weights)."),
        lite: bool = typer.Option(False, help="The shipped 'lite' weights."),
        config: Optional[Path] = typer.Option(None, help="Training config JSON whose model "
                                              "and preprocess sections to use."),
        refine: Optional[str] = REFINE, device: str = DEVICE,
        batch_size: Optional[int] = BATCH, passes: int = PASSES, deskew: bool = DESKEW,
        refine_deskew: bool = REFINE_DESKEW,
        precision: str = typer.Option(
            "float32", help="The network's forward: float32, or bfloat16 on a CPU with "
            "native bfloat16 (faster; the network alone less accurate, the hybrid mode "
            "about as accurate: docs/odometry.md, 'Precision')."),
        bad_frames: str = typer.Option(
            "skip", callback=check_bad_frames,
            help=f"skip: a scan that cannot be read or used gets the constant-velocity guess, "
            f"a warning and a line in NAME_config.json, and the run goes on (exit code "
            f"{EXIT_SKIPPED}); raise: stop at it (exit code {EXIT_ERROR})."),
        viz: bool = typer.Option(False, help="Show each scan and the trajectory live in "
                                 "the rerun viewer (extra viz: rerun-sdk)."),
        viz_save: Optional[Path] = typer.Option(None, help="Write that live view to this "
                                                ".rrd file (`rerun FILE.rrd` shows it)."),
        progress: bool = PROGRESS):
    """Lidar odometry on a KITTI sequence, a folder of scans, a ROS bag or MCAP file, or an
    Ouster pcap."""
    from unpwc_svdlo.cli_run import (make_odometry, odometry_config, open_input, open_viewer,
                                     run_odometry, write_partial)

    try:
        with reported("run"):
            sequence = open_input(data, seq, scans, poses, bag, topic, pcap, meta)
            odo, used = make_odometry(weights, lite, config, device, refine, "run",
                                      batch_size, bad_frames, passes, deskew, refine_deskew,
                                      precision)
            name = sequence.name
            cfg = odometry_config(odo, command="run", weights=used,
                                  input=str(getattr(sequence, "path", scans or data)),
                                  **({"topic": sequence.topic} if hasattr(sequence, "topic")
                                     else {}))
            viewer = open_viewer(viz, viz_save, name, sequence.timestamps)
            try:
                traj, wall = run_odometry(odo, sequence, sequence.timestamps, progress, viewer)
            except KeyboardInterrupt:
                typer.echo(f"interrupted: {write_partial(out, sequence, odo, cfg, 'Ctrl-C')}",
                           err=True)
                raise
            except BaseException as err:
                why = " ".join(str(err).split()) or type(err).__name__
                said = write_partial(out, sequence, odo, cfg, f"{type(err).__name__}: {why}")
                typer.echo(f"note: the run stopped; {said}", err=True)
                raise
            finally:
                if viewer is not None:
                    viewer.close()
            stats = _frame_stats(traj, wall, len(sequence))
            m = write_outputs(out, name, traj.poses, traj.timestamps, traj.runtime,
                              sequence.poses, sequence.Tr, {**cfg, **_frames_only(stats)},
                              stats)
    except KeyboardInterrupt:
        raise typer.Exit(EXIT_INTERRUPTED) from None
    fps = (len(traj) - 1) / max(float(traj.runtime[1:].sum()), 1e-12) if len(traj) > 1 else 0
    msg = f"{len(traj)} frames -> {out / (name + '.txt')}; {fps:.1f} frames/s on {odo.device}" \
          f" ({stats['fps_wall']:.1f} with reading)"
    typer.echo(msg + (f"; {summary(m)}" if m else " (no ground truth: no metrics)"))
    skipped = [s["frame"] for s in stats["skipped_frames"]]
    if skipped:
        shown = ", ".join(map(str, skipped[:10])) + (", ..." if len(skipped) > 10 else "")
        typer.echo(f"warning: {len(skipped)} of {len(traj)} frames skipped ({shown}): they "
                   f"got the constant-velocity guess; {name}_config.json lists them with "
                   f"their reasons", err=True)
        raise typer.Exit(EXIT_SKIPPED)


def _frames_only(stats: dict) -> dict:
    """The part of :func:`_frame_stats` that ``NAME_config.json`` records too."""
    return {k: stats[k] for k in ("partial", "frames_done", "frames_total", "skipped_frames")}


@app.command()
def adapt(out: Path = typer.Option(..., help="Where adapted.pt and adapt_log.json go."),
          data: Optional[Path] = typer.Option(None, help="Root of a KITTI layout."),
          seq: Optional[str] = typer.Option(None, help="Sequence name under --data."),
          scans: Optional[Path] = typer.Option(None, help="A folder of scans instead."),
          weights: Optional[Path] = typer.Option(None, help="The checkpoint to adapt "
                                                 "(default: the shipped weights)."),
          lite: bool = typer.Option(False, help="Adapt the shipped 'lite' weights."),
          steps: Optional[int] = typer.Option(None, min=1, help="Optimiser steps (default: "
                                              "5 epochs over the pairs trained on)."),
          time_budget: Optional[float] = typer.Option(
              None, min=0, help="Seconds for the whole command, preprocessing included; "
              "then training stops."),
          lr: Optional[float] = typer.Option(None, min=0, help="Learning rate (default: the "
                                             "recipe's the weights were trained with)."),
          check: str = typer.Option("none", help="hybrid: keep the adapted weights only "
                                    "if the network alone gets closer (t_rel) to the hybrid "
                                    "mode's trajectory over the same scans; none: no check."),
          device: str = DEVICE, progress: bool = PROGRESS):
    """Fine-tune the network on your own unlabeled scans with the paper's unsupervised loss
    (no ground truth), then run with --weights OUT/adapted.pt."""
    from unpwc_svdlo.cli_run import adapt_command

    if check not in ("none", "hybrid"):
        raise typer.BadParameter(f"check must be none or hybrid, got {check!r}",
                                 param_hint="--check")
    with reported("adapt"):
        summary, path = adapt_command(out, data, seq, scans, weights, lite, steps,
                                      time_budget, lr, device, progress,
                                      None if check == "none" else check)
    typer.echo(f"{summary.message}; wrote {path} and {out / 'adapt_log.json'} "
               f"(run it with: unpwc-svdlo run --weights {path} ...)")


@app.command("eval")
def eval_(gt: Path = typer.Option(..., help="Ground-truth pose file."),
          est: Path = typer.Option(..., help="Estimated pose file."),
          format: str = typer.Option("kitti", "--format", help="kitti or tum."),
          max_dt: float = typer.Option(0.01, help="tum: largest timestamp difference (s)."),
          json_out: Optional[Path] = typer.Option(None, "--json", help="Write the metrics.")):
    """KITTI metrics (t_rel, r_rel) and ATE between two pose files."""
    from unpwc_svdlo.cli_run import read_pair
    from unpwc_svdlo.eval import kitti_metrics

    if format not in ("kitti", "tum"):
        raise typer.BadParameter("format must be kitti or tum", param_hint="--format")
    with reported("eval"):
        a, b, note = read_pair(gt, est, format, max_dt)
        m = kitti_metrics(a, b)
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(m, indent=1) + "\n")
    typer.echo(f"{note}, {m['length']:.1f} m: {summary(m)}")


def _override(text: str) -> tuple[str, object]:
    """One ``--set KEY=VALUE``: the value parsed as JSON, else kept as a bare string."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise typer.BadParameter(f"--set expects KEY=VALUE, got {text!r}", param_hint="--set")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


@app.command()
def train(data: Path = typer.Option(..., help="Dataset root (KITTI layout)."),
          train_seqs: str = typer.Option(..., help="Comma-separated, e.g. 00,01,02."),
          out: Path = typer.Option(..., help="Run folder (config.json, log.jsonl, *.pt)."),
          val_seqs: str = typer.Option("", help="Comma-separated, with ground truth."),
          config: Optional[Path] = typer.Option(None, help="TrainConfig JSON (configs/*.json; "
                                                "default: the paper's settings)."),
          resume: bool = typer.Option(False, help="Continue from OUT/last.pt."),
          device: str = DEVICE,
          epochs: Optional[int] = typer.Option(None, min=1, help="Override config epochs."),
          time_budget: Optional[float] = typer.Option(None, help="Seconds; then save last.pt "
                                                      "and stop (resume later)."),
          set_: list[str] = typer.Option([], "--set", help="KEY=VALUE config override, e.g. "
                                         "--set model.width=0.5 (JSON values)."),
          init: Optional[Path] = typer.Option(None, help="Start a new run from these weights "
                                              "(checkpoint or weights/*.pt), fresh optimiser."),
          preprocess_cache: Optional[Path] = typer.Option(
              None, help="Keep the preprocessed frames in this folder; a later run or chunk "
              "on the same data and settings reads them instead of preprocessing again.")):
    """Train UnPWC-SVDLO without ground truth (multi-GPU: torchrun -m unpwc_svdlo.train, the
    same command)."""
    overrides = dict(_override(s) for s in set_)
    with reported("train"):
        if not data.is_dir():
            raise CliError(f"--data {data}: no such folder")
        if config is not None and not config.is_file():
            raise CliError(f"--config {config}: no such file")
        if init is not None and not init.is_file():
            raise CliError(f"--init {init}: no such weights file")
        from unpwc_svdlo.train import train_main
        folder = train_main(config, data, train_seqs, val_seqs, out, resume=resume,
                            device=device, epochs=epochs, time_budget=time_budget,
                            overrides=overrides, init=init,
                            preprocess_cache=preprocess_cache)
    if os.environ.get("RANK", "0") != "0":
        return                      # under torchrun the first process speaks for all
    val = _last_val(Path(folder) / "log.jsonl")
    typer.echo(f"run folder {folder} (config.json, log.jsonl, last.pt, best.pt)" +
               (f"; last validation: t_rel {val['t_rel']:.3f} %" if val else ""))


def _last_val(log: Path) -> dict | None:
    if not log.is_file():
        return None
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    vals = [r for r in rows if r.get("event") == "val" and "t_rel" in r]
    return vals[-1] if vals else None


@app.command()
def baseline(method: str = typer.Option("po2pl", help="po2po, po2pl, gicp or kiss_icp."),
             data: Path = typer.Option(..., help="Root of the KITTI layout."),
             seq: str = typer.Option(..., help="Sequence name."),
             out: Path = typer.Option(..., help="Where poses and metrics go."),
             progress: bool = PROGRESS):
    """Model-based odometry on a sequence: frame-to-frame ICP (po2po, po2pl), GICP
    (small_gicp) or KISS-ICP (kiss-icp), the latter two optional extras."""
    import dataclasses

    from unpwc_svdlo.eval.baselines import ALL_METHODS, IcpConfig, run_icp_odometry

    if method not in ALL_METHODS:
        raise typer.BadParameter(f"method must be one of {', '.join(ALL_METHODS)}",
                                 param_hint="--method")
    with reported("baseline"):
        sequence = open_kitti(data, seq)
        frames = tracked(sequence, len(sequence), method, progress)
        if method == "kiss_icp":
            from unpwc_svdlo.eval.baselines import run_kiss_icp
            try:
                poses, seconds = run_kiss_icp(frames)
            except ImportError:
                raise CliError("--method kiss_icp needs the optional kiss-icp package: "
                               "pip install kiss-icp") from None
            settings = {"max_range": 100.0, "deskew": False}
        else:
            poses, seconds = run_icp_odometry(frames, method)
            settings = dataclasses.asdict(IcpConfig())
        name = sequence.name
        m = write_results(out, name, poses, seconds, sequence,
                          {"command": "baseline", "method": method, "settings": settings})
    msg = f"{len(poses)} frames -> {out / (name + '.txt')}"
    typer.echo(msg + (f"; {summary(m)}" if m else ""))


def _bench_dir() -> Path | None:
    """``benchmarks/`` of the source checkout: the one this package is imported from (an
    editable install), else the current directory's (a regular install run from the
    checkout); None when neither is one."""
    import unpwc_svdlo

    for root in (Path(unpwc_svdlo.__file__).resolve().parents[2], Path.cwd()):
        folder = root / "benchmarks"
        if (root / "pyproject.toml").is_file() and (folder / "bench_kernels.py").is_file():
            return folder
    return None


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def bench(ctx: typer.Context,
          which: str = typer.Option("all", help="kernels, model, odometry or all."),
          device: str = DEVICE,
          quick: bool = typer.Option(False, help="Smaller, faster settings.")):
    """Run the benchmarks of a source checkout (further arguments go to the scripts)."""
    names = BENCHES if which == "all" else (which,)
    if which != "all" and which not in BENCHES:
        raise typer.BadParameter(f"which must be all or one of {', '.join(BENCHES)}",
                                 param_hint="--which")
    with reported("bench"):
        folder = _bench_dir()
        if folder is None:
            raise CliError("the benchmarks ship with the source checkout, not the installed "
                           "package; clone the repository and install it with pip install -e")
        if device == "auto":
            from unpwc_svdlo.odometry import resolve_device
            device = resolve_device("auto").type
        for name in names:
            script = folder / f"bench_{name}.py"
            if not script.is_file():
                raise CliError(f"{script}: no such benchmark")
            cmd = [sys.executable, str(script), "--device", device.split(":")[0]]
            cmd += (["--quick"] if quick else []) + list(ctx.args)
            typer.echo(f"$ {' '.join(cmd)}", err=True)
            rc = subprocess.run(cmd).returncode
            if rc != 0:
                raise CliError(f"{script.name} exited with code {rc}")


if __name__ == "__main__":
    app()
