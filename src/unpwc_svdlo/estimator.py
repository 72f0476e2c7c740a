"""The odometry core that everything calls: prepared scans in, motions and poses out.

:class:`Estimator` does the per-frame work of :class:`~unpwc_svdlo.Odometry`, of the
training loop's validation and of the scoring scripts, with no threads, streams, timing or
progress bars (those belong to :mod:`unpwc_svdlo.runners`):

- :meth:`Estimator.prepare`: a scan's finite points, deskewed when asked, preprocessed into
  the network's clouds (a :class:`PreparedScan`), or a :class:`~unpwc_svdlo.frames.BadFrame`
  saying why the scan is not usable;
- :meth:`Estimator.estimate`: the network's motions of a batch of prepared pairs, each with
  the degeneracy score of its level-0 point-to-plane system, or the reason it is not usable;
- :meth:`Estimator.advance`: the next frame's pose from its motion, with the
  constant-velocity guess and the bad-frame policy, and the post-steps (the hybrid mode's
  refinement, :class:`PostStep`) applied to the learned pose.

Conventions (docs/odometry.md): the network's ``(R, T)`` maps points of frame k into frame
k+1 (``p_{k+1} = R p_k + T``); the sensor moved by its inverse, so the pose of frame k+1 in
the first frame's lidar frame is ``pose_k @ inv([R | T])``. Poses are float64, and every
motion and pose is projected onto SE(3) as it is made (``geometry.nearest_rigid``).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import warnings
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data.deskew import deskew as deskew_points
from unpwc_svdlo.data.preprocess import PreprocessConfig, preprocess
from unpwc_svdlo.frames import BadFrame, finite_points
from unpwc_svdlo.geometry import compose, nearest_rigid, to_matrix
from unpwc_svdlo.model.passes import check_passes, finite_or_identity, network_passes
from unpwc_svdlo.trajectory import FrameInfo

__all__ = ["BAD_FRAMES", "DEGENERACY_THRESHOLD", "Estimate", "Estimator", "PostStep",
           "PreparedScan", "degeneracy_score"]

# Frames scoring above this are flagged degenerate: the weakest direction of the level-0
# point-to-plane system carries under 10^-2.5 (0.3 %) of a unit normal's constraint per
# point. Calibrated on the simulator (docs/odometry.md).
DEGENERACY_THRESHOLD = 2.5
BAD_FRAMES = ("skip", "raise")
_MAX_SCORE = 12.0   # the score of an exactly rank-deficient system (eigenvalue 0)


def degeneracy_score(eigvals: torch.Tensor, rows: int) -> float:
    """``-log10(lambda_min / rows)`` from the ascending eigenvalues (6,) of a point-to-plane
    system ``AᵀA`` of ``rows`` rows; higher is more degenerate, at most 12."""
    lam = max(float(eigvals.reshape(-1)[0]) / rows, 10.0 ** -_MAX_SCORE)
    return -math.log10(lam)


@dataclass(eq=False)
class PreparedScan:
    """One scan made ready for the network: ``points`` and ``normals`` (C0, 3) float32 on
    the network's device, and ``raw``, the scan's finite points (N, 3), kept for the
    post-steps that need them (None where none does)."""

    points: torch.Tensor
    normals: torch.Tensor
    raw: torch.Tensor | None = None
    #: what the post-steps that begin early (``PostStep.begins_early``) made of ``raw`` at
    #: preparation, one entry a post-step (None for the others); None where none does
    states: tuple | None = None
    #: the network's encoding of this scan, kept by :meth:`Estimator.estimate` for the next
    #: pair where the forward can encode and decode apart (one pair at a time on the CPU):
    #: ``(weights key, pyramid)``; None until then
    encoding: tuple | None = None

    def without_raw(self) -> "PreparedScan":
        return dataclasses.replace(self, raw=None) if self.raw is not None else self

    def tensors(self):
        """The tensors this prepared scan holds (its states' too)."""
        yield from (t for t in (self.raw, self.points, self.normals) if t is not None)
        yield from (t for t in self.states or () if isinstance(t, torch.Tensor))


@dataclass(frozen=True)
class Estimate:
    """The network's answer for one pair: the sensor's ``motion`` (4, 4) float64 from the
    first frame of the pair to the second, the ``score`` of the level-0 system, or, where
    the network's output is not usable, ``motion`` None, ``score`` NaN and the ``reason``."""

    motion: np.ndarray | None
    score: float
    reason: str | None = None


class PostStep(Protocol):
    """A step layered on the learned pose (the hybrid mode's map refinement,
    :class:`unpwc_svdlo.localmap.MapRefinement`). Per frame: :meth:`begin` with the scan's
    raw points (every frame that prepared), :meth:`refine` of the pose where the network
    gave a motion, :meth:`commit` once the frame's pose is final; :meth:`reset` for a new
    trajectory. A post-step whose :meth:`begin` depends on the scan alone (no state of the
    trajectory) says so with ``begins_early = True``: it then runs with the scan's
    preparation, in a runner's preparing thread, and its result travels with the prepared
    scan (:attr:`PreparedScan.states`)."""

    needs_raw: bool
    begins_early: bool = False

    def begin(self, raw: torch.Tensor) -> object: ...

    def refine(self, state: object, pose: np.ndarray) -> np.ndarray: ...

    def commit(self, state: object, pose: np.ndarray) -> None: ...

    def reset(self) -> None: ...


def _early(step) -> bool:
    return bool(getattr(step, "begins_early", False))


def read_later(*tensors: torch.Tensor):
    """A function returning host copies of ``tensors`` (the first as a numpy array). On
    CUDA the copies go into pinned memory now, in the current stream's order, without
    waiting; the function waits for them. On the CPU it copies when called."""
    if not tensors[0].is_cuda:
        return lambda: (tensors[0].cpu().numpy(), *(t.cpu() for t in tensors[1:]))
    host = [torch.empty(t.shape, dtype=t.dtype, pin_memory=True) for t in tensors]
    for h, t in zip(host, tensors):
        h.copy_(t, non_blocking=True)
    done = torch.cuda.Event()
    done.record()

    def read():
        done.synchronize()
        return (host[0].numpy(), *host[1:])
    return read


class Estimator:
    """Frame-to-frame poses from a network (see the module's docstring).

    Args:
        forward: the network's call, ``forward(src_points, src_normals, tgt_points,
            tgt_normals)`` on (B, C0, 3) clouds, returning an output with ``R`` (B, 3, 3),
            ``T`` (B, 3) and, for the point-to-plane heads, ``eigvals`` (B, 6). If it has a
            ``chain(points, normals)`` (B+1 consecutive clouds -> the same output for their
            B pairs), a batch of consecutive pairs goes through that.
        preprocess_config: the scans' :class:`PreprocessConfig` (None for an estimator
            that only gets prepared scans, :class:`PreparedScan`).
        device: the network's device; scans are moved there.
        passes: network passes a pair (:func:`unpwc_svdlo.model.passes.network_passes`).
        min_points: fewest finite points a usable scan holds.
        bad_frames: ``"skip"`` (warn, constant-velocity guess, flagged ``skipped``) or
            ``"raise"`` (ValueError naming the frame).
        degeneracy_threshold: frames scoring above it are flagged ``degenerate``.
        deskew: deskew each scan with the last frame-to-frame motion before preprocessing.
        post_steps: :class:`PostStep` s applied in order to every learned pose.
    """

    def __init__(self, forward, preprocess_config: PreprocessConfig | None,
                 device: torch.device, *,
                 passes: int = 1, min_points: int = 0, bad_frames: str = "skip",
                 degeneracy_threshold: float = DEGENERACY_THRESHOLD, deskew: bool = False,
                 post_steps: Sequence[PostStep] = ()):
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"Estimator: bad_frames must be one of {BAD_FRAMES}, got "
                             f"{bad_frames!r}")
        self.forward = forward
        self.preprocess_config = preprocess_config
        self.device = device
        self.passes = check_passes(passes, "Estimator")
        self.min_points = int(min_points)
        self.bad_frames = bad_frames
        self.degeneracy_threshold = float(degeneracy_threshold)
        self.deskew = bool(deskew)
        self.post_steps = tuple(post_steps)
        # Consecutive pairs of a batch share their clouds' encoding when the forward has a
        # ``chain`` (UnPWCSVDLO.forward_chain); False runs every batch as separate pairs
        # (the benchmark's peer row).
        self.shared_encoder = True
        self._forward_lock = threading.Lock()
        self.reset()

    @property
    def needs_raw(self) -> bool:
        """Whether a post-step takes the scans' raw points after their preparation (one
        that begins early has taken them by then)."""
        return any(s.needs_raw and not _early(s) for s in self.post_steps)

    @property
    def sequential(self) -> bool:
        """Whether each frame needs the one before it done before it can be prepared
        (deskewing, which moves a scan's points by the last motion): then pairs go through
        the network one at a time. Post-steps do not make it so: they refine each pose in
        order in :meth:`advance`, after the network's motions of a batch."""
        return self.deskew

    @property
    def index(self) -> int:
        """The index the next frame gets."""
        return self._index

    @property
    def pose(self) -> np.ndarray:
        """The (4, 4) float64 pose of the newest frame in the first frame's lidar frame."""
        return self._pose.copy()

    @property
    def velocity(self) -> np.ndarray:
        """The sensor's last one-frame motion (4, 4), the constant-velocity guess."""
        return self._velocity.copy()

    def reset(self) -> None:
        """Start a new trajectory: the next frame is frame 0."""
        self._index = 0
        self._prev: PreparedScan | None = None   # the last good frame
        self._prev_index = -1
        self._pose = np.eye(4)            # pose of the newest frame
        self._prev_pose = np.eye(4)       # pose of the last good frame
        self._velocity = np.eye(4)        # the sensor's last one-frame motion
        for s in self.post_steps:
            s.reset()

    # -- preparation --------------------------------------------------------------------------
    def prepare(self, scan: torch.Tensor) -> PreparedScan:
        """Checks, deskewing (when on) and preprocessing of one scan (N, >=3) tensor; raises
        :class:`~unpwc_svdlo.frames.BadFrame` for an unusable one."""
        if self.preprocess_config is None:
            raise ValueError("Estimator.prepare: this estimator has no preprocess_config; it "
                             "takes prepared scans (PreparedScan) only")
        pts = finite_points(scan, self.device, self.min_points)
        if self.deskew and not np.array_equal(self._velocity, np.eye(4)):
            pts = deskew_points(pts, self._velocity)
        try:
            # The points are finite (finite_points): the kernels' value checks, which wait
            # for the device on CUDA, would find nothing.
            with ops.unchecked():
                points, normals = preprocess(pts.contiguous(), self.preprocess_config)
        except ValueError as err:
            raise BadFrame(str(err)) from None
        states = None
        if any(_early(s) for s in self.post_steps):
            states = tuple(s.begin(pts) if _early(s) else None for s in self.post_steps)
        return PreparedScan(points, normals, pts, states)

    def try_prepare(self, scan: torch.Tensor) -> PreparedScan | BadFrame:
        """:meth:`prepare`, returning the :class:`BadFrame` instead of raising it."""
        try:
            return self.prepare(scan)
        except BadFrame as bad:
            return bad

    # -- the network ----------------------------------------------------------------------------
    def estimate(self, prevs: Sequence[PreparedScan], curs: Sequence[PreparedScan],
                 defer: bool = False):
        """The motions of the pairs ``(prevs[j], curs[j])`` in one batch (no state used or
        changed): a list of :class:`Estimate`; with ``defer``, a function returning it,
        which waits for the device only when called (on CUDA the results are copied to
        the host in the stream's order, so further work may be queued first)."""
        chain = getattr(self.forward, "chain", None) if self.shared_encoder else None
        if chain is not None and len(prevs) > 1 and \
                all(prevs[j + 1] is curs[j] for j in range(len(prevs) - 1)):
            # Consecutive pairs (what lookahead forms): each cloud through the encoder once.
            cp = torch.stack([prevs[0].points] + [c.points for c in curs])
            cn = torch.stack([prevs[0].normals] + [c.normals for c in curs])
            sp, sn, tp, tn = cp[:-1], cn[:-1], cp[1:], cn[1:]
        else:
            chain = None
            sp = torch.stack([p.points for p in prevs])
            sn = torch.stack([p.normals for p in prevs])
            tp = torch.stack([c.points for c in curs])
            tn = torch.stack([c.normals for c in curs])
        # One forward at a time, its outputs read (or their copies to the host queued)
        # before the next (a runner's network thread and advance's own pairs; a replayed
        # CUDA graph's output is overwritten by the next replay of its shape).
        with self._forward_lock:
            if chain is not None:
                first = chain(cp, cn)
            elif len(prevs) == 1 and self.shared_encoder and hasattr(self.forward, "encode"):
                first = self._decode_kept(prevs[0], curs[0])
            else:
                first = None
            read = self._forward_pairs(sp, sn, tp, tn, first)
        rows = sp.shape[1]

        def results() -> list[Estimate]:
            mats, ok_pose, ok_eig, eig = read()
            res = []
            for j in range(len(prevs)):
                if not bool(ok_pose[j]):
                    res.append(Estimate(None, math.nan, "the network's pose is not finite"))
                elif not bool(ok_eig[j]):
                    res.append(Estimate(None, math.nan, "the network's point-to-plane "
                                        "eigenvalues are not finite"))
                else:
                    res.append(Estimate(nearest_rigid(np.linalg.inv(mats[j])),
                                        degeneracy_score(eig[j], rows)))
            return res
        return results if defer else results()

    def _decode_kept(self, prev: PreparedScan, cur: PreparedScan):
        """The network's output for one pair, the source's encoding taken from the pair
        before when it was made with the weights as they are (each frame is then encoded
        once, not twice); the target's kept for the next pair. The same values as the
        pair's forward (the encoder works on each cloud alone)."""
        fwd = self.forward
        key = fwd.weights_key()
        if prev.encoding is None or prev.encoding[0] != key:
            prev.encoding = (key, fwd.encode(prev.points[None], prev.normals[None]))
        cur.encoding = (key, fwd.encode(cur.points[None], cur.normals[None]))
        prev.encoding, src = None, prev.encoding[1]   # a frame is a pair's source once
        return fwd.decode(src, cur.encoding[1])

    def _forward_pairs(self, sp, sn, tp, tn, first=None):
        """The network on stacked pairs (``first``: its first pass's output, when made
        already), queued: a function returning host copies of the (B, 4, 4) motions, the
        finite flags of the poses and of the eigenvalues, and the eigenvalues."""
        R, T, out = network_passes(self.forward, sp, sn, tp, tn, self.passes, first)
        ok_pose = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(T).all(1)
        eig = getattr(out, "eigvals", None)
        if eig is None:   # heads without a point-to-plane system: the same geometry's
            # (rows with a non-finite pose are reported bad below; solve them at identity)
            Rs, Ts = finite_or_identity(R, T)
            moved = (sp.double() @ Rs.transpose(1, 2) + Ts[:, None]).float()
            _, nn = ops.knn(moved, tp, 1)
            pick = lambda t: torch.gather(t, 1, nn.expand(-1, -1, 3))   # noqa: E731
            _, eig = ops.p2pl_solve(moved, pick(tp), pick(tn))
        return read_later(to_matrix(R, T), ok_pose, torch.isfinite(eig).all(1), eig)

    def lookahead(self, preps: Sequence[PreparedScan | BadFrame],
                  prev: PreparedScan | None = None, defer: bool = False):
        """Motions for consecutive prepared frames in one batch, each against the good frame
        before it (the pairs :meth:`advance` forms, as long as no frame turns out bad on the
        network's side; :meth:`advance` checks that the reference matches), the first
        against ``prev`` (None: the last good frame so far; a runner that batches ahead
        passes the last prepared frame of the chunk before). Aligned with ``preps``:
        ``(reference, estimate)``, or None for a bad frame and for a first frame; with
        ``defer``, a function returning that list (see :meth:`estimate`). Changes no state
        (another thread may run it while frames advance)."""
        prev, pairs, slots = self._prev if prev is None else prev, [], []
        for j, p in enumerate(preps):
            if isinstance(p, BadFrame):
                continue
            if prev is not None:
                pairs.append((prev, p))
                slots.append(j)
            prev = p
        if not pairs:
            read = list
        elif defer:
            read = self.estimate([a for a, _ in pairs], [b for _, b in pairs], defer=True)
        else:
            got = self.estimate([a for a, _ in pairs], [b for _, b in pairs])
            read = lambda: got          # noqa: E731

        def results() -> list:
            out: list = [None] * len(preps)
            for j, (a, _), r in zip(slots, pairs, read()):
                out[j] = (a, r)
            return out
        return results if defer else results()

    # -- the trajectory -----------------------------------------------------------------------
    def advance(self, prepared: PreparedScan | BadFrame,
                ahead: tuple[PreparedScan, Estimate] | None = None) -> FrameInfo:
        """Add the next frame, prepared (or the :class:`BadFrame` its preparation gave):
        its pose (:attr:`pose`) is the last good frame's composed with the network's motion
        (``ahead``'s, from :meth:`lookahead`, where its reference is that frame) and the
        post-steps' refinement. A bad frame gets the constant-velocity guess and is flagged
        ``skipped`` (``bad_frames="skip"``, with a warning) or raises ValueError."""
        info = FrameInfo(index=self._index, runtime=0.0)
        try:
            if isinstance(prepared, BadFrame):
                raise prepared
            motion, score = None, float("nan")
            if self._prev is not None:
                if ahead is not None and ahead[0] is self._prev:
                    est = ahead[1]
                else:
                    est = self.estimate([self._prev], [prepared])[0]
                if est.reason:
                    raise BadFrame(est.reason)
                motion, score = est.motion, est.score
            pose = self._pose @ self._velocity if motion is None else self._prev_pose @ motion
            early = prepared.states or (None,) * len(self.post_steps)
            states = [s.begin(prepared.raw) if st is None else st
                      for s, st in zip(self.post_steps, early)]
            if motion is not None:
                for s, st in zip(self.post_steps, states):
                    pose = s.refine(st, pose)
            if not np.all(np.isfinite(pose)):
                raise BadFrame("the estimated pose is not finite")
            pose = nearest_rigid(pose)
        except BadFrame as bad:
            if self.bad_frames == "raise":
                raise ValueError(f"Odometry: frame {self._index}: {bad}") from None
            warnings.warn(f"Odometry: frame {self._index} skipped ({bad}); constant-velocity "
                          f"guess", stacklevel=4)
            self._pose = compose(self._pose, self._velocity)
            info.skipped, info.reason = True, str(bad)
            self._index += 1
            return info
        for s, st in zip(self.post_steps, states):
            s.commit(st, pose)
        if motion is not None and self._index - self._prev_index == 1:
            self._velocity = compose(np.linalg.inv(self._prev_pose), pose)
        self._pose, self._prev_pose = pose, pose
        self._prev, self._prev_index = prepared, self._index
        info.score, info.degenerate = score, bool(score > self.degeneracy_threshold)
        self._index += 1
        return info

    def trajectory(self, preps: Sequence[PreparedScan | BadFrame], batch_size: int = 1
                   ) -> tuple[np.ndarray, list[FrameInfo]]:
        """From a fresh start: the poses (K, 4, 4) and infos of already prepared frames, their
        pairs ``batch_size`` at a time through :meth:`lookahead` (one at a time where
        :attr:`sequential`); the poses are those of frame-by-frame :meth:`advance`."""
        self.reset()
        size = 1 if self.sequential else max(1, int(batch_size))
        poses, infos = [], []
        with torch.inference_mode():
            for a in range(0, len(preps), size):
                chunk = preps[a:a + size]
                ahead = self.lookahead(chunk) if len(chunk) > 1 else [None] * len(chunk)
                for p, h in zip(chunk, ahead):
                    infos.append(self.advance(p, h))
                    poses.append(self._pose)
        return (np.stack(poses) if poses else np.zeros((0, 4, 4))), infos
