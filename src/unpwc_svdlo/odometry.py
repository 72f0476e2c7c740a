"""The user-facing API: ``Odometry`` turns a stream of lidar scans into poses.

``Odometry`` is composed of the odometry core (:class:`~unpwc_svdlo.estimator.Estimator`:
preparation, the network's motions, the constant-velocity guess and the bad-frame policy),
its post-steps (the hybrid mode's map refinement,
:class:`~unpwc_svdlo.localmap.MapRefinement`) and, for :meth:`Odometry.run`, a runner
(:mod:`unpwc_svdlo.runners`: serial, prefetching, or staged on a CUDA side stream). The
conventions are the estimator's (docs/odometry.md): poses are float64 (4, 4) of each frame
in the first frame's lidar frame, rigid to float64 precision.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo.cpu_memory import retain_by_default
from unpwc_svdlo.data.base import UnreadableScan
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.estimator import (BAD_FRAMES, DEGENERACY_THRESHOLD, Estimator,
                                   degeneracy_score)
from unpwc_svdlo.frames import as_tensor
from unpwc_svdlo.loading import WEIGHTS_DIR, load_state, load_weights, resolve_device
from unpwc_svdlo.localmap import MapRefinement, RefineConfig
from unpwc_svdlo.model.config import ModelConfig
from unpwc_svdlo.model.graphed import graphed_or_eager
from unpwc_svdlo.model.passes import check_passes
from unpwc_svdlo.runners import Runner, make_runner, unreadable_frame
from unpwc_svdlo.trajectory import FrameInfo, Trajectory

__all__ = ["CPU_BATCH", "DEFAULT_REFINE", "DEGENERACY_THRESHOLD", "FrameInfo", "Odometry",
           "PRECISIONS", "Trajectory", "WEIGHTS_DIR", "default_batch_size",
           "default_cuda_graphs", "degeneracy_score", "load_weights", "resolve_device"]

REFINE = (None, "p2pl")
# The mode of Odometry(...), from_pretrained() and the `run` and `demo` commands when none is
# asked for: the hybrid mode, because on data unlike the shipped weights' training scans the
# network alone is far from frame-to-frame ICP-po2pl and the hybrid mode is not
# (docs/decisions.md). None (the network alone, the paper's method) stays refine=None /
# --refine none, and becomes the default only where it meets ICP-po2pl across domains.
DEFAULT_REFINE: str | None = "p2pl"


# The order in which from_pretrained() without a name tries the shipped weights: the better
# by validation t_rel first, ties to the smaller (docs/results.md has the figures); lite is
# the faster on every device (--lite, name="lite").
PREFERRED = ("default", "lite")


def pretrained_name() -> str:
    """The shipped weights :meth:`Odometry.from_pretrained` takes without a name: the first
    of :data:`PREFERRED` that is shipped."""
    return next((n for n in PREFERRED if (Path(WEIGHTS_DIR) / f"{n}.pt").is_file()),
                PREFERRED[0])


# run's batches on the CPU: a small network's ops fill few cores better in batches; the
# default model's larger clouds outgrow the caches instead (docs/odometry.md, "Batches in
# `run`").
CPU_BATCH, CPU_BATCH_MAX_POINTS = 8, 4096


PRECISIONS = ("float32", "bfloat16")


def native_bf16() -> bool:
    """Whether this CPU runs bfloat16 matmuls natively (oneDNN's check)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def check_precision(precision, device: torch.device) -> str:
    """``precision`` if it is one of :data:`PRECISIONS` and runs on ``device``, else
    ValueError naming the problem; a warning where the CPU lacks native bfloat16."""
    if precision not in PRECISIONS:
        raise ValueError(f"Odometry: precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bfloat16":
        if torch.device(device).type != "cpu":
            raise ValueError("Odometry: precision='bfloat16' is for the CPU; on CUDA it made "
                             "the forward slower, so the network runs in float32 there")
        if not native_bf16():
            warnings.warn("Odometry: this CPU has no native bfloat16 (AVX512-BF16 or AMX); "
                          "precision='bfloat16' will be slower than float32 here",
                          stacklevel=3)
    return precision


def default_batch_size(config: ModelConfig, device: torch.device) -> int:
    """Frame pairs :meth:`Odometry.run` sends at once when ``batch_size`` is None: 16 on
    CUDA; on the CPU :data:`CPU_BATCH` for a network of at most
    :data:`CPU_BATCH_MAX_POINTS` level-0 points (lite), else 1."""
    if torch.device(device).type == "cuda":
        return 16
    return CPU_BATCH if config.num_points[0] <= CPU_BATCH_MAX_POINTS else 1


# run's batches on CUDA: a small network's eager forward costs the host more than the GPU
# (its kernels are short and launched one by one), so its batches replay from CUDA graphs;
# a larger network keeps the GPU busy enough that graphs made its pipeline slower.
GRAPH_BATCH_MAX_POINTS = 4096


def default_cuda_graphs(config: ModelConfig, device: torch.device) -> bool | None:
    """``cuda_graphs`` when None is given: on CUDA True (graphs for every batch size) for a
    network of at most :data:`GRAPH_BATCH_MAX_POINTS` level-0 points (lite), else None
    (graphs for one-pair forwards only)."""
    if torch.device(device).type == "cuda" and config.num_points[0] <= GRAPH_BATCH_MAX_POINTS:
        return True
    return None


class Odometry:
    """Lidar odometry with the UnPWC-SVDLO network.

    Args:
        config: the network's :class:`ModelConfig` (default: the checkpoint's, else the
            default configuration).
        weights: a checkpoint path or a ``(config, state_dict)`` pair; without weights (and
            without ``model``) the network is randomly initialised, with a warning.
        device: ``"auto"`` (CUDA when there), ``"cpu"``, ``"cuda"`` or a torch.device.
        refine: ``"p2pl"``: the hybrid mode, point-to-plane ICP of each scan against a
            local map of recent frames, from the learned pose; None: the network alone (the
            paper's method). Default: :data:`DEFAULT_REFINE` (the hybrid mode).
        preprocess: the network side's :class:`PreprocessConfig` (default: the paper's, with
            ``num_points`` = ``config.num_points[0]``).
        bad_frames: ``"skip"`` (warn, constant-velocity guess, flagged ``skipped``) or
            ``"raise"`` (ValueError) for empty, non-finite or too sparse scans and
            non-finite network outputs; for a scan file its reader refused
            (:class:`~unpwc_svdlo.data.base.UnreadableScan`) ``"raise"`` raises the
            reader's own error. Wrong types and shapes always raise.
        degeneracy_threshold: frames scoring above it are flagged ``degenerate``.
        min_points: fewest finite points a usable scan holds (default ``num_points[0] // 4``).
        refine_config: the hybrid mode's :class:`RefineConfig`.
        model: a ready module with UnPWCSVDLO's call signature instead of building one
            (a custom or stand-in network); ``weights``, when given, are loaded into it.
        batch_size: frame pairs ``run`` sends through the network at once (default
            :func:`default_batch_size`: 16 on CUDA; on the CPU 8 for a network of at most
            4096 level-0 points, such as lite, else 1); the poses are the same as
            frame-by-frame ``step``. The hybrid mode's refinement always goes frame by
            frame.
        cuda_graphs: replay the network's forward from CUDA graphs, one captured per batch
            size on its second use (:class:`unpwc_svdlo.model.graphed.GraphedForward`): the
            same kernels and poses, launched at once instead of one by one. None (the
            default, :func:`default_cuda_graphs`): on CUDA for every batch size with a
            network of at most 4096 level-0 points (lite, whose eager batches the host
            cannot launch as fast as the GPU runs them), else for one-pair forwards only
            (``step``, the hybrid mode), not for ``run``'s batches, where graphs make the
            default model's pipeline slower (docs/odometry.md); True: for every batch size;
            False: never.
        passes: network passes a pair (default 1, the paper's single pass). Pass n runs the
            network on frame k moved by the motion of passes 1..n-1 and composes its answer
            onto it (:mod:`unpwc_svdlo.model.passes`): each pass costs one more forward.
        deskew: move each scan's points into the sensor frame at mid-sweep before
            preprocessing, assuming the sensor kept the last frame-to-frame motion over the
            sweep (:func:`unpwc_svdlo.data.deskew.deskew`; the network and the hybrid
            mode's map both get the deskewed points). For raw scans, whose columns fire
            across the sweep; off by default. Frames then go through the network one pair
            at a time, since each scan waits for the motion before it.
        precision: the network's forward in ``"float32"`` (the default) or, on the CPU,
            under ``"bfloat16"`` autocast (its matmuls in bfloat16, the pose solves in
            float32): faster on CPUs with native bfloat16 (AVX512-BF16, AMX), slower on
            others, and the network alone less accurate (docs/odometry.md, "Precision").
            Not on CUDA, where it made the forward slower.
    """

    def __init__(self, config: ModelConfig | None = None, weights=None, *, device="auto",
                 refine: str | None = DEFAULT_REFINE,
                 preprocess: PreprocessConfig | None = None,
                 bad_frames: str = "skip", degeneracy_threshold: float = DEGENERACY_THRESHOLD,
                 min_points: int | None = None, refine_config: RefineConfig | None = None,
                 model: torch.nn.Module | None = None, batch_size: int | None = None,
                 cuda_graphs: bool | None = None, passes: int = 1, deskew: bool = False,
                 precision: str = "float32"):
        if refine not in REFINE:
            raise ValueError(f"Odometry: refine must be one of {REFINE}, got {refine!r}")
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"Odometry: bad_frames must be one of {BAD_FRAMES}, got "
                             f"{bad_frames!r}")
        if config is not None and not isinstance(config, ModelConfig):
            raise TypeError(f"Odometry: config must be a ModelConfig, got {type(config).__name__}")
        passes = check_passes(passes, "Odometry")
        if not isinstance(deskew, bool):
            raise ValueError(f"Odometry: deskew must be True or False, got {deskew!r}")
        if deskew and refine_config is not None and refine_config.deskew:
            raise ValueError("Odometry: deskew=True deskews the scans already; "
                             "RefineConfig(deskew=True) deskews the refinement's points only: "
                             "ask for one of them")
        state = None
        # Where the weights came from: adapt() reads the training recipe beside them.
        self.weights_source = Path(weights) if isinstance(weights, (str, Path)) else None
        if weights is not None:
            cfg_w, state = load_weights(weights)
            if config is not None and config != cfg_w:
                raise ValueError(f"Odometry: config {config} differs from the weights' {cfg_w}")
            config = cfg_w
        self.config = config = config or ModelConfig()
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            retain_by_default()       # the network's 32 MiB blocks reused, not faulted in anew
        if model is None:
            from unpwc_svdlo.model import UnPWCSVDLO
            model = UnPWCSVDLO(config)
            if state is None:
                warnings.warn("Odometry: no weights given; the network is randomly initialised "
                              "(Odometry.from_pretrained() loads the shipped weights)",
                              stacklevel=2)
        if state is not None:
            load_state(model, state, weights if isinstance(weights, (str, Path))
                       else "the (config, state_dict) pair")
        self.model = model.to(self.device).eval()
        c0 = config.num_points[0]
        prep = preprocess or PreprocessConfig(num_points=c0)
        if prep.num_points != c0:
            raise ValueError(f"Odometry: preprocess.num_points ({prep.num_points}) must "
                             f"equal the network's num_points[0] ({c0})")
        self.refine = refine
        self._refinement = MapRefinement(refine_config) if refine else None
        if batch_size is None:
            batch_size = default_batch_size(config, self.device)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"Odometry: batch_size must be a positive int, got {batch_size!r}")
        self.batch_size = batch_size
        if cuda_graphs is not None and not isinstance(cuda_graphs, bool):
            raise ValueError(f"Odometry: cuda_graphs must be None, True or False, got "
                             f"{cuda_graphs!r}")
        self.precision = check_precision(precision, self.device)
        if cuda_graphs is None:
            cuda_graphs = default_cuda_graphs(config, self.device)
        # The network's call: its kernels unchecked (the clouds come from our preprocessing,
        # and every pose is checked by the estimator), from CUDA graphs when asked.
        self.estimator = Estimator(
            graphed_or_eager(self.model, self.device, cuda_graphs,
                             torch.bfloat16 if self.precision == "bfloat16" else None),
            prep, self.device,
            passes=passes, min_points=c0 // 4 if min_points is None else int(min_points),
            bad_frames=bad_frames, degeneracy_threshold=degeneracy_threshold, deskew=deskew,
            post_steps=[self._refinement] if self._refinement else [])
        self.adapted = None        # the AdaptSummary of the last adapt()
        self.runner: Runner | None = None   # the runner of the last run()
        self.reset()

    # The estimator's settings, read through Odometry.
    preprocess_config = property(lambda self: self.estimator.preprocess_config)
    passes = property(lambda self: self.estimator.passes)
    deskew = property(lambda self: self.estimator.deskew)
    min_points = property(lambda self: self.estimator.min_points)
    bad_frames = property(lambda self: self.estimator.bad_frames)
    degeneracy_threshold = property(lambda self: self.estimator.degeneracy_threshold)

    @property
    def forward(self):
        """The network's call as the estimator makes it: the model itself, or its
        :class:`~unpwc_svdlo.model.graphed.GraphedForward` with CUDA graphs."""
        return self.estimator.forward

    @property
    def local_map(self):
        """The hybrid mode's :class:`~unpwc_svdlo.localmap.LocalMap` (None without it)."""
        return self._refinement.map if self._refinement is not None else None

    @classmethod
    def from_pretrained(cls, device="auto", *, name: str | None = None, **kwargs
                        ) -> "Odometry":
        """The shipped weights ``weights/<name>.pt`` on ``device``, with the constructor's
        keyword options. ``name``: "default" (PointPWC sizes) or "lite" (the CPU
        configuration); None takes the first shipped of :data:`PREFERRED` (now default, the
        more accurate of the two shipped models; docs/decisions.md). The mode is the
        constructor's: ``refine`` defaults to :data:`DEFAULT_REFINE`."""
        if "weights" in kwargs:
            raise TypeError("from_pretrained loads the shipped weights; pass your own "
                            "checkpoint as Odometry(weights=...)")
        if name is None:
            name = pretrained_name()
        path = Path(WEIGHTS_DIR) / f"{name}.pt"
        if not path.is_file():
            found = sorted(p.stem for p in Path(WEIGHTS_DIR).glob("*.pt"))
            raise FileNotFoundError(
                f"Odometry.from_pretrained: no shipped weights {name!r} ({path} is missing; "
                f"shipped: {found or 'none'}). Train a model (docs/training.md) and pass "
                f"Odometry(weights='checkpoint.pt').")
        return cls(weights=path, device=device, **kwargs)

    def reset(self) -> None:
        """Start a new trajectory: the next scan is frame 0."""
        self.estimator.reset()
        self.info: FrameInfo | None = None
        self.partial_trajectory: Trajectory | None = None   # see run()

    def step(self, scan):
        """Add the next scan (N, 3) or (N, 4) and return the (4, 4) float64 pose of its frame
        in the first frame's lidar frame: numpy for a numpy scan, a torch tensor on the scan's
        device for a torch scan. Frame 0 gives the identity. ``self.info`` tells the rest."""
        t0 = time.perf_counter()
        est = self.estimator
        if isinstance(scan, UnreadableScan):
            frame = unreadable_frame(scan, est.bad_frames)
            if frame.error is not None:
                raise frame.error
            prep, kind = frame.prep, frame.kind
        else:
            tensor, kind = as_tensor(scan)
            prep = None
        with torch.inference_mode():
            info = est.advance(est.try_prepare(tensor) if prep is None else prep)
        info.runtime = time.perf_counter() - t0
        self.info = info
        pose = est.pose
        return pose if kind == "numpy" else torch.from_numpy(pose).to(kind)

    # -- adaptation and checkpoints -------------------------------------------------------------
    def adapt(self, frames, *, steps: int | None = None, time_budget: float | None = None,
              lr: float | None = None, progress: bool = True, check: str | None = None):
        """Fine-tune the network in place on consecutive pairs of ``frames`` with the
        paper's unsupervised loss: no ground truth needed, so on the very sequence (or
        sensor) it is to run on. Returns an :class:`~unpwc_svdlo.adapt.AdaptSummary`.

        ``frames``: an iterable of scans as :meth:`run` takes (a ``Sequence`` too), at
        least :data:`unpwc_svdlo.adapt.MIN_FRAMES`; every 10th pair is held back and its
        loss, before and after each epoch, picks the weights kept (an earlier state, or the
        weights as they were, when the loss rose). ``steps``: optimiser steps (default: 5
        epochs over the pairs trained on); ``time_budget``: seconds of the whole call after
        which training stops; ``lr``: default the training recipe's. The optimiser
        settings, augmentation, weight average and loss clouds come from the recipe the
        weights were trained with (docs/odometry.md). ``check="hybrid"``: keep the adapted
        weights only if they bring the network alone closer (t_rel) to the hybrid mode's
        trajectory over the same frames than the weights as they were (three more runs over
        ``frames``, which must then be a Sequence or a list). The shipped weight files are
        never written; :meth:`save` writes the adapted network."""
        from unpwc_svdlo.adapt import adapt
        return adapt(self, frames, steps=steps, time_budget=time_budget, lr=lr,
                     progress=progress, check=check)

    def save(self, path) -> Path:
        """Write the network as a checkpoint (``config`` with the training recipe, ``model``,
        and what :meth:`adapt` did) that ``Odometry(weights=path)``, ``unpwc-svdlo run
        --weights`` and ``train --init`` load; atomically. A path inside the shipped
        weights folder is refused."""
        from unpwc_svdlo.adapt import save_checkpoint
        return save_checkpoint(self, path)

    def run(self, frames, progress: bool = True, timestamps=None,
            prefetch: int | None = None, runner: Runner | str | None = None,
            on_frame=None) -> Trajectory:
        """Odometry over an iterable of scans (numpy or torch, (N, 3) or (N, 4); a
        :class:`~unpwc_svdlo.data.Sequence` too), from a fresh start.

        ``timestamps`` (K,) default to ``frames.timestamps`` where there, else the frame
        indices. Returns a :class:`Trajectory`; poses are numpy if the first scan was.

        ``prefetch``: how many scans a background thread takes from ``frames`` ahead of the
        network (bounded: memory stays flat on any stream). None: twice the batch, at least
        2; 0: no threads, every scan is read and processed on the calling thread. ``runner``
        chooses where reading and preparation happen (:mod:`unpwc_svdlo.runners`):
        ``"serial"``, ``"prefetch"`` (reading ahead), ``"staged"`` (reading and preparing
        ahead in two preparing threads, on CUDA each on a side stream; in the hybrid mode
        on CUDA the network's batches also run ahead, in a thread of their own) or a
        :class:`~unpwc_svdlo.runners.Runner` (``StagedRunner(workers=W)``, say); None:
        serial for ``prefetch=0``, else staged on CUDA and prefetching on the CPU.
        ``self.runner`` is the last run's, with its :attr:`~unpwc_svdlo.runners.Runner.timeline`.
        The poses are the same with every runner; what the iterable raises is raised here,
        at its frame, after the frames before it. Use the serial runner when the iterable
        must not run ahead (it depends on the poses, say).

        ``on_frame(index, pose, info)``, when given, is called with every frame's pose (as
        the trajectory holds it) and :class:`FrameInfo` as soon as it is done.

        A :class:`~unpwc_svdlo.data.Sequence` is read with ``scans(unreadable="mark")``: a
        scan file its reader refuses is a bad frame (``bad_frames="skip"``: skipped, its
        reason ``could not read NAME: ...``; ``"raise"``: the reader's error, at its frame),
        and the frames after it go on. An iterable may also yield such
        :class:`~unpwc_svdlo.data.base.UnreadableScan` s itself.

        When an exception stops the run (Ctrl-C, an error of the iterable or the network,
        ``bad_frames="raise"``), ``self.partial_trajectory`` holds the :class:`Trajectory`
        of the frames done before it (``partial=True``; None when none was) as it leaves.
        """
        self.reset()
        self.runner = runner = make_runner(runner, prefetch, self.device)
        if timestamps is None:
            timestamps = getattr(frames, "timestamps", None)
        total = len(frames) if progress and hasattr(frames, "__len__") else None
        poses, infos, kind, bar = _PoseBuffer(), [], None, None
        try:
            if progress:
                try:
                    from tqdm import tqdm
                    bar = tqdm(total=total, unit="frame", desc="odometry")
                except ImportError:
                    pass
            for pose, info, k in runner.steps(self.estimator, frames, self.batch_size):
                kind = k if kind is None else kind
                self.info = info
                poses.append(pose)
                infos.append(info)
                if on_frame is not None:
                    on_frame(info.index, pose if kind == "numpy"
                             else torch.from_numpy(pose).to(kind), info)
                if bar is not None:
                    bar.update(1)
        except BaseException:
            if infos:
                self.partial_trajectory = _trajectory(poses, infos, kind, timestamps, True)
            raise
        finally:
            if bar is not None:
                bar.close()
        if not poses:
            raise ValueError("Odometry.run: no frames")
        return _trajectory(poses, infos, kind, timestamps, False)


class _PoseBuffer:
    """``run``'s poses in one (capacity, 4, 4) float64 array that doubles when full. A
    list of one small array a frame scatters long-lived 128-byte blocks over the heap
    among the network's large transient ones, which then cannot be reused whole: the
    process grew by about 27 MiB a 1000 frames so (docs/benchmarks.md)."""

    CAPACITY = 1024

    def __init__(self):
        self._data = np.empty((self.CAPACITY, 4, 4), dtype=np.float64)
        self._n = 0

    def append(self, pose: np.ndarray) -> None:
        if self._n == len(self._data):
            grown = np.empty((2 * len(self._data), 4, 4), dtype=np.float64)
            grown[:self._n] = self._data
            self._data = grown
        self._data[self._n] = pose
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def array(self, n: int) -> np.ndarray:
        """A copy of the first ``n`` poses, (n, 4, 4)."""
        return self._data[:n].copy()


def _trajectory(poses: _PoseBuffer, infos: list, kind, timestamps,
                partial: bool) -> Trajectory:
    """``run``'s result from its per-frame poses and infos; a ``partial`` one (the frames
    done before an exception) takes the first of the timestamps, or the frame indices where
    too few were given."""
    n = len(infos)                  # a pose is appended before its info
    stamps = np.arange(n, dtype=np.float64) if timestamps is None else \
        np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if partial:
        stamps = stamps[:n] if len(stamps) >= n else np.arange(n, dtype=np.float64)
    elif len(stamps) != n:
        raise ValueError(f"Odometry.run: {len(stamps)} timestamps for {n} frames")
    out = poses.array(n)
    return Trajectory(
        poses=out if kind == "numpy" else torch.from_numpy(out).to(kind), timestamps=stamps,
        runtime=np.array([i.runtime for i in infos]),
        score=np.array([i.score for i in infos]),
        degenerate=np.array([i.degenerate for i in infos]),
        skipped=np.array([i.skipped for i in infos]),
        reasons={i.index: i.reason for i in infos if i.skipped}, partial=partial)
