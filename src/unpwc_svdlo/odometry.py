"""The user-facing API: ``Odometry`` turns a stream of lidar scans into poses.

Conventions (docs/odometry.md): the network's ``(R, T)`` maps points of frame k into frame
k+1 (``p_{k+1} = R p_k + T``); the sensor moved by its inverse, so the pose of frame k+1
in the first frame's lidar frame is ``pose_k @ inv([R | T])``. Poses are float64, and every
motion and pose is projected onto SE(3) as it is made (``geometry.nearest_rigid``), so its
rotation is orthonormal to float64 precision however many frames it accumulates.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo._prefetch import Prefetcher
from unpwc_svdlo.data.base import Sequence, UnreadableScan
from unpwc_svdlo.data.deskew import deskew as deskew_points
from unpwc_svdlo.data.preprocess import PreprocessConfig, preprocess
from unpwc_svdlo.frames import BadFrame, as_tensor, finite_points
from unpwc_svdlo.geometry import compose, nearest_rigid, to_matrix
from unpwc_svdlo.loading import WEIGHTS_DIR, load_state, load_weights, resolve_device
from unpwc_svdlo.localmap import LocalMap, RefineConfig
from unpwc_svdlo.model.config import ModelConfig
from unpwc_svdlo.model.graphed import graphed_or_eager
from unpwc_svdlo.model.passes import check_passes, finite_or_identity, network_passes
from unpwc_svdlo.trajectory import FrameInfo, Trajectory

__all__ = ["DEFAULT_REFINE", "DEGENERACY_THRESHOLD", "FrameInfo", "Odometry", "Trajectory",
           "WEIGHTS_DIR", "degeneracy_score", "load_weights", "resolve_device"]

# Frames scoring above this are flagged degenerate: the weakest direction of the level-0
# point-to-plane system carries under 10^-2.5 (0.3 %) of a unit normal's constraint per
# point. Calibrated on the simulator (docs/odometry.md).
DEGENERACY_THRESHOLD = 2.5
BAD_FRAMES = ("skip", "raise")
REFINE = (None, "p2pl")
# The mode of Odometry(...), from_pretrained() and the `run` and `demo` commands when none is
# asked for: the hybrid mode, because on data unlike the shipped weights' training scans the
# network alone is far from frame-to-frame ICP-po2pl and the hybrid mode is not
# (docs/decisions.md). None (the network alone, the paper's method) stays refine=None /
# --refine none, and becomes the default only where it meets ICP-po2pl across domains.
DEFAULT_REFINE: str | None = "p2pl"
_MAX_SCORE = 12.0   # the score of an exactly rank-deficient system (eigenvalue 0)
# The pipelined run's side stream preprocesses at a higher priority than the network's
# stream: its host syncs wait for its own small kernels, which then need not queue behind
# a batch of the network's.
_PREP_STREAM_PRIORITY = -1


def degeneracy_score(eigvals: torch.Tensor, rows: int) -> float:
    """``-log10(lambda_min / rows)`` from the ascending eigenvalues (6,) of a point-to-plane
    system ``AᵀA`` of ``rows`` rows; higher is more degenerate, at most 12."""
    lam = max(float(eigvals.reshape(-1)[0]) / rows, 10.0 ** -_MAX_SCORE)
    return -math.log10(lam)


class _Frame:
    """One scan on its way through ``run``: how to return its pose (``kind``: "numpy" or a
    torch.device) and either its ``tensor`` (prepared by ``run`` itself) or, from the
    pipeline's stage thread, its preprocessing ``prep`` (``(raw points or None, (points,
    normals))`` or the :class:`BadFrame`), the CUDA event after which ``prep`` is ready
    (None on the CPU) and the ``seconds`` the preparation took; or the ``error`` that
    ``as_tensor`` raised for it (wrong type or shape), raised again at its frame."""

    __slots__ = ("kind", "tensor", "prep", "event", "seconds", "error")

    def __init__(self, kind=None, tensor=None, prep=None, event=None, seconds=0.0,
                 error=None):
        self.kind, self.tensor, self.prep, self.event, self.seconds, self.error = \
            kind, tensor, prep, event, seconds, error


# The order in which from_pretrained() without a name tries the shipped weights: the better
# by validation t_rel first, ties to the smaller (docs/results.md has the figures); lite is
# the faster on every device (--lite, name="lite").
PREFERRED = ("default", "lite")


def pretrained_name() -> str:
    """The shipped weights :meth:`Odometry.from_pretrained` takes without a name: the first
    of :data:`PREFERRED` that is shipped."""
    return next((n for n in PREFERRED if (Path(WEIGHTS_DIR) / f"{n}.pt").is_file()),
                PREFERRED[0])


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
        batch_size: frame pairs ``run`` sends through the network at once (default 16 on
            CUDA, 1 on the CPU); the poses are the same as frame-by-frame ``step``. The
            hybrid mode always goes frame by frame.
        cuda_graphs: replay the network's forward from CUDA graphs, one captured per batch
            size on its second use (:class:`unpwc_svdlo.model.graphed.GraphedForward`): the
            same kernels and poses, launched at once instead of one by one. None (the
            default): for one-pair forwards only (``step``, the hybrid mode), not for
            ``run``'s batches, where graphs make the pipeline slower (docs/odometry.md);
            True: for every batch size; False: never.
        passes: network passes a pair (default 1, the paper's single pass). Pass n runs the
            network on frame k moved by the motion of passes 1..n-1 and composes its answer
            onto it (:mod:`unpwc_svdlo.model.passes`): each pass costs one more forward.
        deskew: move each scan's points into the sensor frame at mid-sweep before
            preprocessing, assuming the sensor kept the last frame-to-frame motion over the
            sweep (:func:`unpwc_svdlo.data.deskew.deskew`; the network and the hybrid
            mode's map both get the deskewed points). For raw scans, whose columns fire
            across the sweep; off by default. Frames then go through the network one pair
            at a time, since each scan waits for the motion before it.
    """

    def __init__(self, config: ModelConfig | None = None, weights=None, *, device="auto",
                 refine: str | None = DEFAULT_REFINE,
                 preprocess: PreprocessConfig | None = None,
                 bad_frames: str = "skip", degeneracy_threshold: float = DEGENERACY_THRESHOLD,
                 min_points: int | None = None, refine_config: RefineConfig | None = None,
                 model: torch.nn.Module | None = None, batch_size: int | None = None,
                 cuda_graphs: bool | None = None, passes: int = 1, deskew: bool = False):
        if refine not in REFINE:
            raise ValueError(f"Odometry: refine must be one of {REFINE}, got {refine!r}")
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"Odometry: bad_frames must be one of {BAD_FRAMES}, got "
                             f"{bad_frames!r}")
        if config is not None and not isinstance(config, ModelConfig):
            raise TypeError(f"Odometry: config must be a ModelConfig, got {type(config).__name__}")
        self.passes = check_passes(passes, "Odometry")
        if not isinstance(deskew, bool):
            raise ValueError(f"Odometry: deskew must be True or False, got {deskew!r}")
        self.deskew = deskew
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
        self.preprocess_config = preprocess or PreprocessConfig(num_points=c0)
        if self.preprocess_config.num_points != c0:
            raise ValueError(f"Odometry: preprocess.num_points "
                             f"({self.preprocess_config.num_points}) must equal the "
                             f"network's num_points[0] ({c0})")
        self.min_points = c0 // 4 if min_points is None else int(min_points)
        self.refine = refine
        self.bad_frames = bad_frames
        self.degeneracy_threshold = float(degeneracy_threshold)
        self.local_map = LocalMap(refine_config) if refine else None
        if batch_size is None:
            batch_size = 16 if self.device.type == "cuda" else 1
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"Odometry: batch_size must be a positive int, got {batch_size!r}")
        self.batch_size = batch_size
        if cuda_graphs is not None and not isinstance(cuda_graphs, bool):
            raise ValueError(f"Odometry: cuda_graphs must be None, True or False, got "
                             f"{cuda_graphs!r}")
        # The network's forward: its kernels unchecked (the clouds come from our
        # preprocessing, and every pose is checked below), from CUDA graphs when asked.
        self._forward = graphed_or_eager(self.model, self.device, cuda_graphs)
        self.adapted = None        # the AdaptSummary of the last adapt()
        self.reset()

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
        self._index = 0
        self._prev = None                 # (points, normals) of the last good frame
        self._prev_index = -1
        self._pose = np.eye(4)            # pose of the newest frame
        self._prev_pose = np.eye(4)       # pose of the last good frame
        self._velocity = np.eye(4)        # the sensor's last one-frame motion
        self.info: FrameInfo | None = None
        self.partial_trajectory: Trajectory | None = None   # see run()
        if self.local_map is not None:
            self.local_map.clear()

    def step(self, scan):
        """Add the next scan (N, 3) or (N, 4) and return the (4, 4) float64 pose of its frame
        in the first frame's lidar frame: numpy for a numpy scan, a torch tensor on the scan's
        device for a torch scan. Frame 0 gives the identity. ``self.info`` tells the rest."""
        return self._step_timed(scan)

    def _step_timed(self, scan, prepared=None, ahead=None, shared: float = 0.0, kind=None):
        # ``kind`` given: ``scan`` went through as_tensor already (or is None, when
        # ``prepared`` holds its preprocessing).
        t0 = time.perf_counter()
        if kind is None and isinstance(scan, UnreadableScan):
            frame = self._unreadable(scan)
            if frame.error is not None:
                raise frame.error
            scan, prepared, kind = None, frame.prep, frame.kind
        tensor, kind = as_tensor(scan) if kind is None else (scan, kind)
        with torch.inference_mode():
            info = self._step(tensor, prepared, ahead)
        info.runtime = time.perf_counter() - t0 + shared
        self.info = info
        pose = self._pose.copy()
        return pose if kind == "numpy" else torch.from_numpy(pose).to(kind)

    def _step(self, scan: torch.Tensor, prepared=None, ahead: dict | None = None) -> FrameInfo:
        info = FrameInfo(index=self._index, runtime=0.0)
        try:
            if isinstance(prepared, BadFrame):
                raise prepared
            raw, cur = self._prepare(scan) if prepared is None else prepared
            score, motion, down = float("nan"), None, None
            hit = (ahead or {}).get(id(cur[0]))
            if self._prev is not None and hit is not None and hit[0] is self._prev[0]:
                motion, score, bad = hit[1]
                if bad:
                    raise BadFrame(bad)
            elif self._prev is not None:
                motion, score = self._motion(self._prev, cur)
            pose = self._pose @ self._velocity if motion is None else self._prev_pose @ motion
            if self.local_map is not None:
                down = self.local_map.downsample(raw)
                if motion is not None:
                    pose = self.local_map.register(down, pose)
            if not np.all(np.isfinite(pose)):
                raise BadFrame("the estimated pose is not finite")
            pose = nearest_rigid(pose)
        except BadFrame as bad:
            if self.bad_frames == "raise":
                raise ValueError(f"Odometry: frame {self._index}: {bad}") from None
            warnings.warn(f"Odometry: frame {self._index} skipped ({bad}); constant-velocity "
                          f"guess", stacklevel=3)
            self._pose = compose(self._pose, self._velocity)
            info.skipped, info.reason = True, str(bad)
            self._index += 1
            return info
        if down is not None:
            self.local_map.add(down, pose)
        if motion is not None and self._index - self._prev_index == 1:
            self._velocity = compose(np.linalg.inv(self._prev_pose), pose)
        self._pose, self._prev_pose = pose, pose
        self._prev, self._prev_index = cur, self._index
        info.score, info.degenerate = score, bool(score > self.degeneracy_threshold)
        self._index += 1
        return info

    def _prepare(self, scan: torch.Tensor):
        """Checks, deskewing (when on) and preprocessing of one scan -> (its finite points
        (N, 3), (points, normals) (C0, 3) each), on the model's device."""
        pts = self._checked_points(scan)
        if self.deskew and not np.array_equal(self._velocity, np.eye(4)):
            pts = deskew_points(pts, self._velocity)
        try:
            cur = preprocess(pts.contiguous(), self.preprocess_config)
        except ValueError as err:
            raise BadFrame(str(err)) from None
        return pts, cur

    def _checked_points(self, scan: torch.Tensor) -> torch.Tensor:
        """The finite points (N, 3) float32 of a scan on the model's device, or a
        :class:`~unpwc_svdlo.frames.BadFrame` saying why it is not usable."""
        return finite_points(scan, self.device, self.min_points)

    def _motion(self, prev, cur) -> tuple[np.ndarray, float]:
        """The sensor's motion from the last good frame to this one (4, 4) float64, and the
        degeneracy score of the level-0 system."""
        motion, score, bad = self._motions([prev], [cur])[0]
        if bad:
            raise BadFrame(bad)
        return motion, score

    def _motions(self, prevs, curs) -> list[tuple[np.ndarray | None, float, str | None]]:
        """Motions of several pairs in one batch: ``(motion, score, None)`` each (the
        motion a rigid transform to float64 precision), or ``(None, nan, reason)`` where the
        network's output is not finite."""
        sp, sn = torch.stack([p[0] for p in prevs]), torch.stack([p[1] for p in prevs])
        tp, tn = torch.stack([c[0] for c in curs]), torch.stack([c[1] for c in curs])
        R, T, out = network_passes(self._forward, sp, sn, tp, tn, self.passes)
        ok_pose = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(T).all(1)
        eig = getattr(out, "eigvals", None)
        if eig is None:   # heads without a point-to-plane system: the same geometry's
            # (rows with a non-finite pose are reported bad below; solve them at identity)
            Rs, Ts = finite_or_identity(R, T)
            moved = (sp.double() @ Rs.transpose(1, 2) + Ts[:, None]).float()
            _, nn = ops.knn(moved, tp, 1)
            pick = lambda t: torch.gather(t, 1, nn.expand(-1, -1, 3))   # noqa: E731
            _, eig = ops.p2pl_solve(moved, pick(tp), pick(tn))
        mats = to_matrix(R, T).cpu().numpy()
        ok_pose = ok_pose.cpu()
        ok_eig = torch.isfinite(eig).all(1).cpu()
        eig = eig.cpu()
        res = []
        for j in range(len(prevs)):
            if not bool(ok_pose[j]):
                res.append((None, math.nan, "the network's pose is not finite"))
            elif not bool(ok_eig[j]):
                res.append((None, math.nan,
                            "the network's point-to-plane eigenvalues are not finite"))
            else:
                res.append((nearest_rigid(np.linalg.inv(mats[j])),
                            degeneracy_score(eig[j], sp.shape[1]), None))
        return res

    # -- adaptation and checkpoints -------------------------------------------------------------
    def adapt(self, frames, *, steps: int | None = None, time_budget: float | None = None,
              lr: float | None = None, progress: bool = True):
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
        weights were trained with (docs/odometry.md). The shipped weight files are never
        written; :meth:`save` writes the adapted network."""
        from unpwc_svdlo.adapt import adapt
        return adapt(self, frames, steps=steps, time_budget=time_budget, lr=lr,
                     progress=progress)

    def save(self, path) -> Path:
        """Write the network as a checkpoint (``config`` with the training recipe, ``model``,
        and what :meth:`adapt` did) that ``Odometry(weights=path)``, ``unpwc-svdlo run
        --weights`` and ``train --init`` load; atomically. A path inside the shipped
        weights folder is refused."""
        from unpwc_svdlo.adapt import save_checkpoint
        return save_checkpoint(self, path)

    def _lookahead(self, preps) -> dict:
        """Network motions for a chunk of prepared frames in one batch, each against the
        good frame before it (the same pairs ``step`` would form, as long as no frame turns
        out bad on the network's side; ``_step`` checks that the reference matches)."""
        prev, pairs = self._prev, []
        for p in preps:
            if isinstance(p, BadFrame):
                continue
            if prev is not None:
                pairs.append((prev, p[1]))
            prev = p[1]
        if not pairs:
            return {}
        res = self._motions([a for a, _ in pairs], [b for _, b in pairs])
        return {id(b[0]): (a[0], r) for (a, b), r in zip(pairs, res)}

    def _try_prepare(self, scan: torch.Tensor):
        try:
            return self._prepare(scan)
        except BadFrame as bad:
            return bad

    def _unreadable(self, scan: UnreadableScan) -> _Frame:
        """A scan file its reader refused: a bad frame with the reader's reason, or with
        ``bad_frames="raise"`` the reader's own error, raised at its frame."""
        if self.bad_frames == "raise":
            return _Frame(error=scan.error)
        return _Frame("numpy", prep=BadFrame(scan.reason))

    # -- run: chunks, and the pipeline that prepares them ahead -------------------------------
    # True: scans are also prepared in the pipeline's stage thread (on CUDA: pinned, copied
    # and preprocessed on a second stream while the network works). None (the default): on
    # CUDA only, with poses bit for bit those of prefetch 0 (docs/odometry.md); on the CPU
    # only reading goes ahead and the calling thread prepares (a second preprocessing thread
    # would compete with the network for the cores). False: never. The tests set True to
    # drive the stage thread on the CPU; the benchmark's --no-prepare-ahead sets False.
    _prepare_ahead: bool | None = None

    def _chunk_size(self) -> int:
        # The hybrid mode's map and deskewing both need the frame before to be done.
        return 1 if self.local_map is not None or self.deskew else self.batch_size

    def _prefetch_depth(self, prefetch) -> int:
        if prefetch is None:
            return max(2, 2 * self._chunk_size())
        if isinstance(prefetch, bool) or not isinstance(prefetch, (int, np.integer)) \
                or prefetch < 0:
            raise ValueError(f"Odometry.run: prefetch must be None or an int >= 0, got "
                             f"{prefetch!r}")
        return int(prefetch)

    def _stage(self, stream):
        """The pipeline's stage function (its own thread): a scan -> a :class:`_Frame`
        checked and preprocessed, on CUDA on the side ``stream`` (pinned host memory, a
        non_blocking copy, the preprocessing, an event the network's stream waits for)."""
        keep_raw = self.local_map is not None     # the refinement's map takes the raw points

        def load(scan) -> _Frame:
            if isinstance(scan, UnreadableScan):
                return self._unreadable(scan)
            try:
                tensor, kind = as_tensor(scan)
            except (TypeError, ValueError) as err:
                return _Frame(error=err)
            t0 = time.perf_counter()
            event = None
            with torch.inference_mode():          # thread-local: this thread's own
                if stream is None:
                    prep = self._try_prepare(tensor)
                else:
                    # A CUDA scan was made on this thread's current stream of its device.
                    made = torch.cuda.current_stream(tensor.device) if tensor.is_cuda else None
                    with torch.cuda.device(stream.device), torch.cuda.stream(stream):
                        if made is not None:
                            stream.wait_stream(made)
                            if tensor.device == stream.device:
                                tensor.record_stream(stream)
                        else:
                            tensor = tensor.pin_memory().to(stream.device, non_blocking=True)
                        prep = self._try_prepare(tensor)
                        event = torch.cuda.Event()
                        event.record(stream)
            if not keep_raw and isinstance(prep, tuple):
                prep = (None, prep[1])
            return _Frame(kind, prep=prep, event=event, seconds=time.perf_counter() - t0)

        return load

    def _adopt(self, frames) -> None:
        """Make this thread's stream wait for the stage's work on ``frames`` and mark their
        tensors as used on it, so that the caching allocator gives their memory back to the
        side stream only after the network is done with them."""
        main = None
        for f in frames:
            if f.event is None:
                continue
            if main is None:
                main = torch.cuda.current_stream(self.device)
            main.wait_event(f.event)
            if isinstance(f.prep, tuple):
                raw, cur = f.prep
                for t in (raw, *cur):
                    if t is not None:
                        t.record_stream(main)

    def _chunks(self, it):
        """``(frames, error)`` chunks of the network's batch size from ``it`` (scans, or the
        stage's :class:`_Frame` s). ``error`` is an exception of the iterable, or the wrong
        type or shape of a scan, at the frame after ``frames``: that chunk is cut there and
        is the last one."""
        size = self._chunk_size()
        chunk, error = [], None
        while error is None:
            try:
                item = next(it)
            except StopIteration:
                break
            except Exception as err:   # noqa: BLE001  (run raises it after the frames before)
                error = err
                break
            if isinstance(item, UnreadableScan):
                item = self._unreadable(item)
            elif not isinstance(item, _Frame):
                try:
                    tensor, kind = as_tensor(item)
                    item = _Frame(kind, tensor=tensor)
                except (TypeError, ValueError) as err:
                    item = _Frame(error=err)
            error = item.error
            if error is None:
                chunk.append(item)
                if len(chunk) == size:
                    yield chunk, None
                    chunk = []
        if chunk or error is not None:
            yield chunk, error

    def _run_chunk(self, frames, poses: list, infos: list) -> None:
        """Step through one chunk: its network pairs in one batch, then the frames in order.
        Each frame's runtime: its own step, plus its share of the chunk's preprocessing (done
        here) and batch, plus the seconds its preparation took in the stage thread."""
        t0 = time.perf_counter()
        preps, ahead = [f.prep for f in frames], None
        with torch.inference_mode():
            self._adopt(frames)                   # what the stage thread prepared ahead
            if len(frames) > 1:
                # Frames not prepared ahead are prepared here (an unreadable file's frame
                # comes with its bad-frame reason).
                preps = [self._try_prepare(f.tensor) if p is None else p
                         for f, p in zip(frames, preps)]
                ahead = self._lookahead(preps)
        shared = (time.perf_counter() - t0) / len(frames)
        for f, prep in zip(frames, preps):
            pose = self._step_timed(f.tensor, prep, ahead, shared + f.seconds, f.kind)
            poses.append(pose if isinstance(pose, np.ndarray) else pose.cpu().numpy())
            infos.append(self.info)

    def run(self, frames, progress: bool = True, timestamps=None,
            prefetch: int | None = None) -> Trajectory:
        """Odometry over an iterable of scans (numpy or torch, (N, 3) or (N, 4); a
        :class:`~unpwc_svdlo.data.Sequence` too), from a fresh start.

        ``timestamps`` (K,) default to ``frames.timestamps`` where there, else the frame
        indices. Returns a :class:`Trajectory`; poses are numpy if the first scan was.

        ``prefetch``: how many scans background threads take from ``frames`` ahead of the
        network (bounded: memory stays flat on any stream). None: twice the batch, at least
        2; 0: no threads, every scan is read
        and processed on the calling thread. The results are the same either way; what the
        iterable raises is raised here, at its frame, after the frames before it. Pass 0
        when the iterable must not run ahead (it depends on the poses, say).

        A :class:`~unpwc_svdlo.data.Sequence` is read with ``scans(unreadable="mark")``: a
        scan file its reader refuses is a bad frame (``bad_frames="skip"``: skipped, its
        reason ``could not read NAME: ...``; ``"raise"``: the reader's error, at its frame),
        and the frames after it go on. An iterable may also yield such
        :class:`~unpwc_svdlo.data.base.UnreadableScan` s itself.

        When an exception stops the run (Ctrl-C, an error of the iterable or the network,
        ``bad_frames="raise"``), ``self.partial_trajectory`` holds the :class:`Trajectory`
        of the frames done before it (``partial=True``; None when none was) as it leaves.
        """
        depth = self._prefetch_depth(prefetch)
        self.reset()
        if timestamps is None:
            timestamps = getattr(frames, "timestamps", None)
        total = len(frames) if progress and hasattr(frames, "__len__") else None
        source = frames.scans(unreadable="mark") if isinstance(frames, Sequence) else frames
        if depth == 0:
            feed = iter(source)
        else:
            ahead = self.device.type == "cuda" if self._prepare_ahead is None \
                else bool(self._prepare_ahead)
            ahead = ahead and not self.deskew     # a scan is deskewed by the motion before it
            stream = torch.cuda.Stream(self.device, priority=_PREP_STREAM_PRIORITY) \
                if ahead and self.device.type == "cuda" else None
            feed = Prefetcher(source, depth, stage=self._stage(stream) if ahead else None,
                              name="odometry-prefetch")
        poses, infos, kind, bar = [], [], None, None
        try:
            if progress:
                try:
                    from tqdm import tqdm
                    bar = tqdm(total=total, unit="frame", desc="odometry")
                except ImportError:
                    pass
            for chunk, error in self._chunks(feed):
                if chunk:
                    kind = chunk[0].kind if kind is None else kind
                    self._run_chunk(chunk, poses, infos)
                    if bar is not None:
                        bar.update(len(chunk))
                if error is not None:
                    raise error
        except BaseException:
            if infos:
                self.partial_trajectory = _trajectory(poses, infos, kind, timestamps, True)
            raise
        finally:
            if depth:
                feed.close()
            if bar is not None:
                bar.close()
        if not poses:
            raise ValueError("Odometry.run: no frames")
        return _trajectory(poses, infos, kind, timestamps, False)


def _trajectory(poses: list, infos: list, kind, timestamps, partial: bool) -> Trajectory:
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
    out = np.stack(poses[:n])
    return Trajectory(
        poses=out if kind == "numpy" else torch.from_numpy(out).to(kind), timestamps=stamps,
        runtime=np.array([i.runtime for i in infos]),
        score=np.array([i.score for i in infos]),
        degenerate=np.array([i.degenerate for i in infos]),
        skipped=np.array([i.skipped for i in infos]),
        reasons={i.index: i.reason for i in infos if i.skipped}, partial=partial)
