"""What the ``unpwc-svdlo`` commands share: one-line errors, rich progress bars, opening the
input, building an :class:`~unpwc_svdlo.odometry.Odometry`, and writing results.

Outputs of a sequence ``NAME`` in ``--out DIR`` (see ``cli.py``'s docstring):
``NAME.txt`` (KITTI format, cam0 frame of frame 0 via ``Tr``; the identity ``Tr`` where the
data has no camera), ``NAME_tum.txt`` (TUM format, lidar frame of frame 0, the sequence's
timestamps), ``NAME.png`` (top view, lidar frame), ``NAME_metrics.json`` (with ground
truth) and ``NAME_config.json`` (everything the run was made with, and which frames it did
and skipped: :func:`frames_record`). A run stopped by an error or Ctrl-C writes the same
files for the frames done before it stopped (:func:`write_partial`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path

import typer

DEVICES = ("auto", "cpu", "cuda")
BAD_FRAMES = ("skip", "raise")
# Exit codes of `run` (its help and docs/odometry.md): finished with every frame estimated;
# an error (bad input, or one that stopped the run); finished, but frames were skipped;
# interrupted by Ctrl-C (128 + SIGINT, as shells report it).
EXIT_OK, EXIT_ERROR, EXIT_SKIPPED, EXIT_INTERRUPTED = 0, 1, 3, 130
ERRORS = (FileNotFoundError, FileExistsError, NotADirectoryError, ValueError, TypeError,
          RuntimeError, ImportError)


class CliError(Exception):
    """A problem with the user's input; shown as one ``error:`` line, exit code 1."""


@contextlib.contextmanager
def reported(command: str):
    """Turn the library's errors into ``error: COMMAND: message`` and exit code 1
    (``UNPWC_SVDLO_DEBUG=1`` shows the traceback instead)."""
    try:
        yield
    except (CliError, *ERRORS) as err:
        if os.environ.get("UNPWC_SVDLO_DEBUG"):
            raise
        msg = " ".join(str(err).split()) or type(err).__name__
        typer.echo(f"error: {command}: {msg}", err=True)
        raise typer.Exit(1) from None


@contextlib.contextmanager
def echoed_warnings(shown: int = 5):
    """Collect the warnings of the block and print the first ``shown`` of them as
    ``warning:`` lines on stderr (and how many more there were), also when it raises."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for w in caught[:shown]:
                typer.echo(f"warning: {w.message}", err=True)
            if len(caught) > shown:
                typer.echo(f"warning: ... and {len(caught) - shown} more", err=True)


def check_device(value: str) -> str:
    """typer callback: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``."""
    base, _, index = value.partition(":")
    if base not in DEVICES or (index and (base != "cuda" or not index.isdigit())):
        raise typer.BadParameter(f"device must be auto, cpu, cuda or cuda:N, got {value!r}")
    return value


def check_bad_frames(value: str) -> str:
    if value not in BAD_FRAMES:
        raise typer.BadParameter(f"bad-frames must be skip or raise, got {value!r}")
    return value


def check_refine(value: str | None) -> str | None:
    if value not in (None, "none", "p2pl"):
        raise typer.BadParameter(f"refine must be p2pl (or none), got {value!r}")
    return None if value in (None, "none") else value


def console():
    from rich.console import Console

    return Console(stderr=True)


def tracked(frames, total: int | None, what: str, enabled: bool = True):
    """Yield ``frames`` under a rich progress bar on stderr."""
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    columns = (TextColumn(what), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=console(), disable=not enabled) as bar:
        task = bar.add_task(what, total=total)
        for frame in frames:
            yield frame
            bar.advance(task)


# ---- input -------------------------------------------------------------------------------
INPUTS = ("--data ROOT --seq NAME (KITTI layout)", "--scans FOLDER",
          "--bag FILE_OR_FOLDER (ROS 1 .bag, ROS 2 bag folder, .mcap)",
          "--pcap FILE --meta JSON (Ouster)")


def open_input(data: Path | None, seq: str | None, scans: Path | None, poses: Path | None,
               bag: Path | None = None, topic: str | None = None, pcap: Path | None = None,
               meta: Path | None = None):
    """The sequence named by exactly one of ``--data ROOT --seq NAME``, ``--scans FOLDER``
    (with an optional ``--poses FILE`` of lidar-frame ground truth), ``--bag
    FILE_OR_FOLDER`` (with an optional ``--topic``) and ``--pcap FILE`` (with ``--meta
    JSON``, default ``FILE.json`` beside it)."""
    from unpwc_svdlo.data import open_sequence

    given = [flag for flag, value in (("--data", data), ("--scans", scans), ("--bag", bag),
                                      ("--pcap", pcap)) if value is not None]
    if len(given) != 1:
        got = f" (got {' and '.join(given)})" if given else ""
        raise CliError(f"give exactly one input: {', '.join(INPUTS[:-1])} or {INPUTS[-1]}"
                       f"{got}")
    for flag, value, owner in (("--topic", topic, "--bag"), ("--meta", meta, "--pcap")):
        if value is not None and owner not in given:
            raise CliError(f"{flag} goes with {owner}, not with {given[0]}")
    if bag is not None or pcap is not None:
        if seq is not None or poses is not None:
            raise CliError(f"{'--seq' if seq is not None else '--poses'} goes with "
                           f"{'--data' if seq is not None else '--scans'}, not with {given[0]}")
        return open_bag(bag, topic) if bag is not None else open_pcap(pcap, meta)
    if scans is not None:
        if seq is not None:
            raise CliError("--seq goes with --data, not with --scans")
        if not scans.is_dir():
            raise CliError(f"--scans {scans}: no such folder")
        if poses is not None and not poses.is_file():
            raise CliError(f"--poses {poses}: no such file")
        return open_sequence(scans, None, poses=poses)
    if poses is not None:
        raise CliError("--poses goes with --scans; a KITTI layout has ROOT/poses/NAME.txt")
    return open_kitti(data, seq)


def open_bag(bag: Path, topic: str | None):
    """``--bag``: a ROS 1 ``.bag``, a ROS 2 bag folder (or a storage file in one), a plain
    ``.mcap`` file, or a folder holding exactly one ``.mcap`` file."""
    from unpwc_svdlo.data.registry import dataset, recording_kind

    if not bag.exists():
        raise CliError(f"--bag {bag}: no such file or folder")
    kind = recording_kind(bag)
    if kind is None and bag.is_dir():
        found = sorted(bag.glob("*.mcap"))
        if len(found) != 1:
            raise CliError(f"--bag {bag}: a folder without metadata.yaml (not a ROS 2 bag) "
                           f"holding {len(found)} .mcap files; name the bag folder or one "
                           f"file")
        bag, kind = found[0], "mcap"
    if kind == "ouster":
        raise CliError(f"--bag {bag}: an Ouster pcap; pass it as --pcap FILE --meta JSON")
    if kind is None:
        raise CliError(f"--bag {bag}: not a ROS bag (.bag, a ROS 2 bag folder with "
                       f"metadata.yaml) nor an .mcap file")
    return dataset(kind, bag, topic=topic)


def open_pcap(pcap: Path, meta: Path | None):
    """``--pcap FILE [--meta JSON]``: an Ouster recording."""
    from unpwc_svdlo.data import dataset

    if not pcap.is_file():
        raise CliError(f"--pcap {pcap}: no such file")
    if meta is not None and not meta.is_file():
        raise CliError(f"--meta {meta}: no such file")
    if meta is None and not pcap.with_suffix(".json").is_file():
        raise CliError(f"--pcap {pcap} needs its sensor metadata: --meta JSON (no "
                       f"{pcap.with_suffix('.json').name} beside it)")
    return dataset("ouster", pcap, meta=meta)


def open_kitti(data: Path, seq: str | None):
    """``open_sequence(data, seq)`` with errors that name the folder or the sequence."""
    from unpwc_svdlo.data import open_sequence
    from unpwc_svdlo.data.kitti import seq_name

    if seq is None:
        raise CliError("--data needs --seq NAME")
    if not data.is_dir():
        raise CliError(f"--data {data}: no such folder")
    seqs = data / "sequences"
    if seq.isdigit() and not (seqs / seq).is_dir() and (seqs / f"{int(seq):02d}").is_dir():
        seq = f"{int(seq):02d}"                   # --seq 7 means sequence 07
    if seqs.is_dir() and not (seqs / seq_name(seq)).is_dir():
        found = sorted(p.name for p in seqs.iterdir() if p.is_dir())
        raise CliError(f"unknown sequence {seq!r} under {seqs} (found: "
                       f"{', '.join(found) or 'none'})")
    return open_sequence(data, seq)


def open_viewer(viz: bool, viz_save: Path | None, name: str, timestamps):
    """The live view of ``--viz`` (a rerun viewer) or ``--viz-save FILE.rrd`` (a recording
    file), or None: without either, or without rerun-sdk, where it says how to get it."""
    from unpwc_svdlo import viz as rerun_view

    if not viz and viz_save is None:
        return None
    if not rerun_view.available():
        typer.echo(f"note: the live view (--viz, --viz-save) needs rerun-sdk: "
                   f"{rerun_view.INSTALL}; running without it", err=True)
        return None
    if viz and rerun_view.no_display():
        typer.echo("note: --viz needs a display for the viewer's window (DISPLAY is not set); "
                   "--viz-save FILE.rrd writes the view for `rerun FILE.rrd` elsewhere",
                   err=True)
        viz = False
        if viz_save is None:
            return None
    try:
        return rerun_view.RunViewer(name, spawn=viz, save=viz_save, timestamps=timestamps)
    except Exception as err:  # noqa: BLE001 - the view is optional; the run goes on
        why = " ".join(str(err).split())
        typer.echo(f"note: could not start the live view ({type(err).__name__}: {why}); "
                   f"running without it", err=True)
        return None


def load_train_config(path: Path | None):
    """A TrainConfig JSON (``configs/*.json``, a run's ``config.json``) or None."""
    if path is None:
        return None
    from unpwc_svdlo.train.config import TrainConfig

    return TrainConfig.load(path)


def make_odometry(weights: Path | None, lite: bool, config: Path | None, device: str,
                  refine: str | None, command: str, batch_size: int | None = None,
                  bad_frames: str = "skip", passes: int = 1, deskew: bool = False,
                  refine_deskew: bool = False, precision: str = "float32"):
    """``(Odometry, what weights)`` from ``--weights`` (one's own checkpoint) or else the
    shipped weights: ``lite`` with ``--lite``, otherwise what
    :meth:`Odometry.from_pretrained` picks (``odometry.PREFERRED``). ``refine_deskew``:
    ``RefineConfig(deskew=True)`` for the hybrid mode."""
    import warnings

    from unpwc_svdlo import odometry
    from unpwc_svdlo.localmap import RefineConfig

    cfg = load_train_config(config)
    kw = dict(device=device, refine=refine, bad_frames=bad_frames, passes=passes,
              deskew=deskew, precision=precision)
    if refine_deskew:
        if refine is None:
            raise CliError("--refine-deskew deskews the hybrid mode's refinement; it needs "
                           "--refine p2pl (with --refine none use --deskew)")
        if deskew:
            raise CliError("--deskew deskews the scans already; --refine-deskew deskews the "
                           "refinement's points only: ask for one of them")
        kw["refine_config"] = RefineConfig(deskew=True)
    if batch_size is not None:
        kw["batch_size"] = batch_size
    if cfg is not None:
        kw.update(config=cfg.model, preprocess=cfg.preprocess)
    if weights is not None:
        if lite:
            raise CliError("--lite picks the shipped lite weights; it does not go with --weights")
        if not weights.is_file():
            raise CliError(f"--weights {weights}: no such checkpoint file")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return odometry.Odometry(weights=weights, **kw), str(weights)
    folder = Path(odometry.WEIGHTS_DIR)
    name = "lite" if lite else odometry.pretrained_name()
    try:
        return odometry.Odometry.from_pretrained(name=name, **kw), f"shipped {name}"
    except FileNotFoundError:
        what = f"{folder / 'lite.pt'} is missing" if lite else \
            f"neither {folder / 'default.pt'} nor lite.pt is there"
        raise CliError(f"the shipped weights are not installed ({what}); train a model "
                       f"(unpwc-svdlo train, docs/training.md) and pass it with "
                       f"`unpwc-svdlo {command} --weights CHECKPOINT`") from None


def odometry_config(odo, **extra) -> dict:
    """What a run was made with, for ``NAME_config.json``."""
    import torch

    import unpwc_svdlo

    d = {"version": unpwc_svdlo.__version__, "torch": torch.__version__,
         "cuda_kernels": bool(unpwc_svdlo.build_info()["cuda"]), "device": str(odo.device),
         "model": odo.config.to_dict(),
         "preprocess": dataclasses.asdict(odo.preprocess_config), "refine": odo.refine,
         "bad_frames": odo.bad_frames, "degeneracy_threshold": odo.degeneracy_threshold,
         "batch_size": getattr(odo, "batch_size", 1), "passes": getattr(odo, "passes", 1),
         "deskew": getattr(odo, "deskew", False),
         "precision": getattr(odo, "precision", "float32")}
    if odo.local_map is not None:
        d["refine_config"] = dataclasses.asdict(odo.local_map.cfg)
    d.update({k: str(v) if isinstance(v, Path) else v for k, v in extra.items()})
    return d


def run_odometry(odo, frames, timestamps, progress: bool, viewer=None):
    """``(Trajectory, wall seconds)`` over ``frames`` under a progress bar; the wall time
    includes reading the scans. A sequence's unreadable scan files are bad frames
    (``Sequence.scans(unreadable="mark")``). The warnings (skipped frames) are shown, also
    when the run stops early (``odo.partial_trajectory`` then holds the frames done).
    ``viewer``: a :class:`unpwc_svdlo.viz.RunViewer` that gets each frame as it is done."""
    from unpwc_svdlo.data import Sequence

    total = len(frames) if hasattr(frames, "__len__") else None
    scans = frames.scans(unreadable="mark") if isinstance(frames, Sequence) else frames
    on_frame = None
    if viewer is not None:
        scans = viewer.frames(scans)
        on_frame = lambda index, pose, info: viewer.frame_done(index, pose)  # noqa: E731
    t0 = time.perf_counter()
    with echoed_warnings():
        traj = odo.run(tracked(scans, total, "odometry", progress), progress=False,
                       timestamps=timestamps, on_frame=on_frame)
    return traj, time.perf_counter() - t0


def adapt_command(out: Path, data: Path | None, seq: str | None, scans: Path | None,
                  weights: Path | None, lite: bool, steps: int | None,
                  time_budget: float | None, lr: float | None, device: str, progress: bool,
                  check: str | None = None):
    """``unpwc-svdlo adapt``: fine-tune the chosen weights on the sequence without ground
    truth (:meth:`Odometry.adapt`), then write ``OUT/adapted.pt`` (:meth:`Odometry.save`)
    and ``OUT/adapt_log.json`` (the summary, the input, the weights adapted, the settings).
    Returns ``(AdaptSummary, path of adapted.pt)``."""
    from unpwc_svdlo.adapt import refuse_shipped

    target = out / "adapted.pt"
    refuse_shipped(target, "--out")              # before any work
    sequence = open_input(data, seq, scans, None)
    odo, used = make_odometry(weights, lite, None, device, None, "adapt")
    with echoed_warnings():
        summary = odo.adapt(sequence, steps=steps, time_budget=time_budget, lr=lr,
                            progress=progress, check=check)
    odo.save(target)
    log = {"command": "adapt", "input": str(getattr(sequence, "path", scans or data)),
           "weights": used, "adapted": str(target), "summary": summary.to_dict(),
           "odometry": odometry_config(odo)}
    (out / "adapt_log.json").write_text(json.dumps(log, indent=1) + "\n")
    return summary, target


def frames_record(traj, total: int | None) -> dict:
    """What ``NAME_config.json`` and ``NAME_metrics.json`` say about a run's frames:
    ``partial`` (it stopped early), ``frames_done`` of ``frames_total`` (None: unknown),
    and ``skipped_frames``: ``[{"frame": index, "reason": why}]``."""
    return {"partial": bool(traj.partial), "frames_done": len(traj), "frames_total": total,
            "skipped_frames": [{"frame": i, "reason": traj.reasons.get(i, "")}
                               for i in traj.skipped_frames]}


def write_partial(out: Path, seq, odo, config: dict, stopped_by: str) -> str:
    """After a run stopped early: write the files of the frames it did
    (``odo.partial_trajectory``) as a finished run's, with ``"partial": true`` and
    ``stopped_by`` in ``NAME_config.json`` and ``NAME_metrics.json`` (metrics against the
    ground truth of those frames, from 2 frames on). Returns what to tell the user; never
    raises, so that the error that stopped the run is the one reported."""
    traj = odo.partial_trajectory
    total = len(seq) if hasattr(seq, "__len__") else None
    if traj is None:
        return "no frame was done, no poses written"
    n = len(traj)
    record = {**frames_record(traj, total), "stopped_by": stopped_by}
    gt = getattr(seq, "poses", None)
    try:
        write_outputs(out, seq.name, traj.poses, traj.timestamps, traj.runtime,
                      gt[:n] if gt is not None and n >= 2 else None, getattr(seq, "Tr", None),
                      {**config, **record}, record)
    except Exception as err:   # noqa: BLE001 - reported as a note, the run's error goes on
        return f"could not write all the files of the {n} frames done ({err})"
    of = f" of {total}" if total is not None else ""
    return (f"wrote the poses of the {n}{of} frames done to {out / (seq.name + '.txt')}, "
            f"marked partial in {seq.name}_config.json")


# ---- output ------------------------------------------------------------------------------
def _plot(path: Path, gt, est, title: str) -> None:
    from unpwc_svdlo.eval import plot_trajectory

    plot_trajectory(path, gt, est, title=title)


def write_outputs(out: Path, name: str, poses_lidar, timestamps, seconds, gt_lidar, tr,
                  config: dict | None = None, extra: dict | None = None,
                  plot: bool = True) -> dict | None:
    """Write the files of the module docstring; returns the metrics (None without ground
    truth). ``seconds`` (K,) are the per-frame processing times (frame 0 counts 0)."""
    import numpy as np

    from unpwc_svdlo.data import write_kitti_cam0_poses, write_tum_poses
    from unpwc_svdlo.eval import kitti_metrics

    poses_lidar = np.asarray(poses_lidar, dtype=np.float64)
    out.mkdir(parents=True, exist_ok=True)
    write_kitti_cam0_poses(out / f"{name}.txt", poses_lidar, np.eye(4) if tr is None else tr)
    if timestamps is None:
        timestamps = 0.1 * np.arange(len(poses_lidar))
    write_tum_poses(out / f"{name}_tum.txt", timestamps, poses_lidar)
    if config is not None:
        (out / f"{name}_config.json").write_text(json.dumps(config, indent=1) + "\n")
    if gt_lidar is not None and len(gt_lidar) != len(poses_lidar):
        raise CliError(f"{len(gt_lidar)} ground-truth poses for {len(poses_lidar)} frames")
    if plot:
        _plot(out / f"{name}.png", gt_lidar, poses_lidar, name)
    if gt_lidar is None:
        return None
    m = kitti_metrics(gt_lidar, poses_lidar)
    busy = float(np.sum(seconds[1:])) if len(seconds) > 1 else 0.0
    m["fps"] = (len(seconds) - 1) / busy if busy > 0 else float("inf")
    m.update(extra or {})
    (out / f"{name}_metrics.json").write_text(json.dumps(m, indent=1) + "\n")
    return m


def summary(m: dict | None) -> str:
    """``t_rel ... %, r_rel ... deg/100 m (mode), ATE ... m`` or '' without metrics."""
    if m is None:
        return ""
    note = "" if m["mode"] == "kitti" else ", under 100 m: not comparable to KITTI figures"
    return (f"t_rel {m['t_rel']:.3f} %, r_rel {m['r_rel']:.3f} deg/100 m ({m['mode']}{note}), "
            f"ATE {m['ate']:.3f} m")


# ---- eval --------------------------------------------------------------------------------
def read_pair(gt: Path, est: Path, fmt: str, max_dt: float):
    """``(gt poses, est poses, note)`` of two pose files; TUM files are matched by timestamp
    (nearest within ``max_dt`` seconds), KITTI files line by line."""
    import numpy as np

    from unpwc_svdlo.data import read_kitti_poses, read_tum_poses

    for flag, path in (("--gt", gt), ("--est", est)):
        if not path.is_file():
            raise CliError(f"{flag} {path}: no such pose file")
    if fmt == "kitti":
        a, b = read_kitti_poses(gt), read_kitti_poses(est)
        if len(a) != len(b):
            raise CliError(f"{gt} holds {len(a)} poses but {est} holds {len(b)}; KITTI files "
                           f"are matched line by line (use --format tum to match timestamps)")
        return a, b, f"{len(a)} poses"
    (ta, a), (tb, b) = read_tum_poses(gt), read_tum_poses(est)
    order = np.argsort(ta, kind="stable")
    ta, a = ta[order], a[order]
    j = np.clip(np.searchsorted(ta, tb), 1, len(ta) - 1) if len(ta) > 1 else np.zeros(
        len(tb), dtype=np.int64)
    if len(ta) > 1:
        j = np.where(np.abs(ta[j - 1] - tb) <= np.abs(ta[j] - tb), j - 1, j)
    ok = np.abs(ta[j] - tb) <= max_dt
    if ok.sum() < 2:
        raise CliError(f"only {int(ok.sum())} of {len(tb)} timestamps of {est} lie within "
                       f"{max_dt} s of one in {gt}; need at least 2 (see --max-dt)")
    # Both in the frame of the first matched pose, as KITTI files are.
    a, b = a[j[ok]], b[ok]
    a, b = np.linalg.inv(a[0]) @ a, np.linalg.inv(b[0]) @ b
    return a, b, f"{int(ok.sum())} of {len(tb)} poses matched by timestamp"
