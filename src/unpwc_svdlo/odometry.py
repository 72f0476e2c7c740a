"""The user-facing API: ``Odometry`` turns a stream of lidar scans into poses.

Conventions (docs/odometry.md): the network's ``(R, T)`` maps points of frame k into frame
k+1 (``p_{k+1} = R p_k + T``); the sensor moved by its inverse, so the pose of frame k+1
in the first frame's lidar frame is ``pose_k @ inv([R | T])``. Poses are float64.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data.preprocess import PreprocessConfig, preprocess
from unpwc_svdlo.geometry import to_matrix
from unpwc_svdlo.loading import load_weights, resolve_device
from unpwc_svdlo.localmap import LocalMap, RefineConfig
from unpwc_svdlo.model.config import ModelConfig
from unpwc_svdlo.trajectory import FrameInfo, Trajectory

__all__ = ["DEGENERACY_THRESHOLD", "FrameInfo", "Odometry", "Trajectory", "WEIGHTS_DIR",
           "degeneracy_score", "load_weights", "resolve_device"]

# Frames scoring above this are flagged degenerate: the weakest direction of the level-0
# point-to-plane system carries under 10^-2.5 (0.3 %) of a unit normal's constraint per
# point. Calibrated on the simulator (docs/odometry.md).
DEGENERACY_THRESHOLD = 2.5
WEIGHTS_DIR = Path(__file__).parent / "weights"
BAD_FRAMES = ("skip", "raise")
REFINE = (None, "p2pl")
_MAX_SCORE = 12.0   # the score of an exactly rank-deficient system (eigenvalue 0)


def degeneracy_score(eigvals: torch.Tensor, rows: int) -> float:
    """``-log10(lambda_min / rows)`` from the ascending eigenvalues (6,) of a point-to-plane
    system ``AᵀA`` of ``rows`` rows; higher is more degenerate, at most 12."""
    lam = max(float(eigvals.reshape(-1)[0]) / rows, 10.0 ** -_MAX_SCORE)
    return -math.log10(lam)


class _BadFrame(Exception):
    pass


def _as_tensor(scan) -> tuple[torch.Tensor, object]:
    """A scan -> ((N, C) tensor, how to return poses: "numpy" or a torch.device). Wrong
    types, dtypes and shapes raise whatever the bad-frame policy."""
    if isinstance(scan, np.ndarray):
        if not np.issubdtype(scan.dtype, np.floating):
            raise TypeError(f"Odometry: a scan must hold floating-point numbers, got {scan.dtype}")
        kind, scan = "numpy", torch.from_numpy(np.ascontiguousarray(scan))
    elif isinstance(scan, torch.Tensor):
        if not scan.is_floating_point():
            raise TypeError(f"Odometry: a scan must hold floating-point numbers, got {scan.dtype}")
        kind = scan.device
    else:
        raise TypeError(f"Odometry: a scan must be a numpy array or a torch tensor, got "
                        f"{type(scan).__name__}")
    if scan.dim() != 2 or scan.shape[1] < 3:
        raise ValueError(f"Odometry: a scan must have shape (N, 3) or (N, 4), got "
                         f"{tuple(scan.shape)}")
    return scan, kind


# The order in which from_pretrained() without a name tries the shipped weights: the better
# by validation t_rel first, ties to the smaller. On the validation sequence lite gets
# 1.86 % and default 4.06 %; lite is also the more accurate on the test sequences and the
# faster everywhere (docs/results.md), so lite leads until a default model beats it.
PREFERRED = ("lite", "default")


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
        refine: None (the network alone) or ``"p2pl"``: the hybrid mode, point-to-plane ICP
            of each scan against a local map of recent frames, from the learned pose.
        preprocess: the network side's :class:`PreprocessConfig` (default: the paper's, with
            ``num_points`` = ``config.num_points[0]``).
        bad_frames: ``"skip"`` (warn, constant-velocity guess, flagged ``skipped``) or
            ``"raise"`` (ValueError) for empty, non-finite or too sparse scans and
            non-finite network outputs. Wrong types and shapes always raise.
        degeneracy_threshold: frames scoring above it are flagged ``degenerate``.
        min_points: fewest finite points a usable scan holds (default ``num_points[0] // 4``).
        refine_config: the hybrid mode's :class:`RefineConfig`.
        model: a ready module with UnPWCSVDLO's call signature instead of building one
            (a custom or stand-in network); ``weights``, when given, are loaded into it.
        batch_size: frame pairs ``run`` sends through the network at once (default 16 on
            CUDA, 1 on the CPU); the poses are the same as frame-by-frame ``step``. The
            hybrid mode always goes frame by frame.
    """

    def __init__(self, config: ModelConfig | None = None, weights=None, *, device="auto",
                 refine: str | None = None, preprocess: PreprocessConfig | None = None,
                 bad_frames: str = "skip", degeneracy_threshold: float = DEGENERACY_THRESHOLD,
                 min_points: int | None = None, refine_config: RefineConfig | None = None,
                 model: torch.nn.Module | None = None, batch_size: int | None = None):
        if refine not in REFINE:
            raise ValueError(f"Odometry: refine must be one of {REFINE}, got {refine!r}")
        if bad_frames not in BAD_FRAMES:
            raise ValueError(f"Odometry: bad_frames must be one of {BAD_FRAMES}, got "
                             f"{bad_frames!r}")
        if config is not None and not isinstance(config, ModelConfig):
            raise TypeError(f"Odometry: config must be a ModelConfig, got {type(config).__name__}")
        state = None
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
            model.load_state_dict(state)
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
        self.reset()

    @classmethod
    def from_pretrained(cls, device="auto", *, name: str | None = None, **kwargs
                        ) -> "Odometry":
        """The shipped weights ``weights/<name>.pt`` on ``device``, with the constructor's
        keyword options. ``name``: "default" (PointPWC sizes) or "lite" (the CPU
        configuration); None takes the first shipped of :data:`PREFERRED` (now lite, the
        more accurate of the two shipped models; docs/decisions.md)."""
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
        if self.local_map is not None:
            self.local_map.clear()

    def step(self, scan):
        """Add the next scan (N, 3) or (N, 4) and return the (4, 4) float64 pose of its frame
        in the first frame's lidar frame: numpy for a numpy scan, a torch tensor on the scan's
        device for a torch scan. Frame 0 gives the identity. ``self.info`` tells the rest."""
        return self._step_timed(scan)

    def _step_timed(self, scan, prepared=None, ahead=None, shared: float = 0.0):
        t0 = time.perf_counter()
        tensor, kind = _as_tensor(scan)
        with torch.inference_mode():
            info = self._step(tensor, prepared, ahead)
        info.runtime = time.perf_counter() - t0 + shared
        self.info = info
        pose = self._pose.copy()
        return pose if kind == "numpy" else torch.from_numpy(pose).to(kind)

    def _step(self, scan: torch.Tensor, prepared=None, ahead: dict | None = None) -> FrameInfo:
        info = FrameInfo(index=self._index, runtime=0.0)
        try:
            if isinstance(prepared, _BadFrame):
                raise prepared
            raw, cur = self._prepare(scan) if prepared is None else prepared
            score, motion, down = float("nan"), None, None
            hit = (ahead or {}).get(id(cur[0]))
            if self._prev is not None and hit is not None and hit[0] is self._prev[0]:
                motion, score, bad = hit[1]
                if bad:
                    raise _BadFrame(bad)
            elif self._prev is not None:
                motion, score = self._motion(self._prev, cur)
            pose = self._pose @ self._velocity if motion is None else self._prev_pose @ motion
            if self.local_map is not None:
                down = self.local_map.downsample(raw)
                if motion is not None:
                    pose = self.local_map.register(down, pose)
            if not np.all(np.isfinite(pose)):
                raise _BadFrame("the estimated pose is not finite")
        except _BadFrame as bad:
            if self.bad_frames == "raise":
                raise ValueError(f"Odometry: frame {self._index}: {bad}") from None
            warnings.warn(f"Odometry: frame {self._index} skipped ({bad}); constant-velocity "
                          f"guess", stacklevel=3)
            self._pose = self._pose @ self._velocity
            info.skipped, info.reason = True, str(bad)
            self._index += 1
            return info
        if down is not None:
            self.local_map.add(down, pose)
        if motion is not None and self._index - self._prev_index == 1:
            self._velocity = np.linalg.inv(self._prev_pose) @ pose
        self._pose, self._prev_pose = pose, pose
        self._prev, self._prev_index = cur, self._index
        info.score, info.degenerate = score, bool(score > self.degeneracy_threshold)
        self._index += 1
        return info

    def _prepare(self, scan: torch.Tensor):
        """Checks and preprocessing of one scan -> (its finite points (N, 3), (points,
        normals) (C0, 3) each), on the model's device."""
        if scan.shape[0] == 0:
            raise _BadFrame("empty scan (0 points)")
        pts = scan[:, :3].to(self.device, torch.float32)
        pts = pts[torch.isfinite(pts).all(1)]
        if pts.shape[0] == 0:
            raise _BadFrame(f"no finite points among {scan.shape[0]} (all NaN or inf)")
        if pts.shape[0] < self.min_points:
            raise _BadFrame(f"{pts.shape[0]} finite points, fewer than min_points="
                            f"{self.min_points} for the network")
        try:
            cur = preprocess(pts.contiguous(), self.preprocess_config)
        except ValueError as err:
            raise _BadFrame(str(err)) from None
        return pts, cur

    def _motion(self, prev, cur) -> tuple[np.ndarray, float]:
        """The sensor's motion from the last good frame to this one (4, 4) float64, and the
        degeneracy score of the level-0 system."""
        motion, score, bad = self._motions([prev], [cur])[0]
        if bad:
            raise _BadFrame(bad)
        return motion, score

    def _motions(self, prevs, curs) -> list[tuple[np.ndarray | None, float, str | None]]:
        """Motions of several pairs in one batch: ``(motion, score, None)`` each, or
        ``(None, nan, reason)`` where the network's output is not finite."""
        sp, sn = torch.stack([p[0] for p in prevs]), torch.stack([p[1] for p in prevs])
        tp, tn = torch.stack([c[0] for c in curs]), torch.stack([c[1] for c in curs])
        out = self.model(sp, sn, tp, tn)
        R, T = out.R.double(), out.T.double()
        ok_pose = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(T).all(1)
        eig = getattr(out, "eigvals", None)
        if eig is None:   # heads without a point-to-plane system: the same geometry's
            # (rows with a non-finite pose are reported bad below; solve them at identity)
            Rs = torch.where(ok_pose[:, None, None], R, torch.eye(3, dtype=R.dtype,
                                                                  device=R.device))
            Ts = torch.where(ok_pose[:, None], T, torch.zeros_like(T))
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
                res.append((np.linalg.inv(mats[j]), degeneracy_score(eig[j], sp.shape[1]),
                            None))
        return res

    def _lookahead(self, preps) -> dict:
        """Network motions for a chunk of prepared frames in one batch, each against the
        good frame before it (the same pairs ``step`` would form, as long as no frame turns
        out bad on the network's side; ``_step`` checks that the reference matches)."""
        prev, pairs = self._prev, []
        for p in preps:
            if isinstance(p, _BadFrame):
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
        except _BadFrame as bad:
            return bad

    def _chunks(self, it):
        size = 1 if self.local_map is not None else self.batch_size
        chunk = []
        for scan in it:
            chunk.append(scan)
            if len(chunk) == size:
                yield chunk
                chunk = []
        if chunk:
            yield chunk

    def run(self, frames, progress: bool = True, timestamps=None) -> Trajectory:
        """Odometry over an iterable of scans (numpy or torch, (N, 3) or (N, 4); a
        :class:`~unpwc_svdlo.data.Sequence` too), from a fresh start.

        ``timestamps`` (K,) default to ``frames.timestamps`` where there, else the frame
        indices. Returns a :class:`Trajectory`; poses are numpy if the first scan was.
        """
        self.reset()
        it = frames
        if progress:
            try:
                from tqdm import tqdm
                total = len(frames) if hasattr(frames, "__len__") else None
                it = tqdm(frames, total=total, unit="frame", desc="odometry")
            except ImportError:
                pass
        poses, infos, kind = [], [], None
        for chunk in self._chunks(it):
            t0 = time.perf_counter()
            preps, ahead = [None] * len(chunk), None
            if len(chunk) > 1:
                with torch.inference_mode():
                    preps = [self._try_prepare(_as_tensor(s)[0]) for s in chunk]
                    ahead = self._lookahead(preps)
            shared = (time.perf_counter() - t0) / len(chunk)
            for scan, prep in zip(chunk, preps):
                pose = self._step_timed(scan, prep, ahead, shared)
                kind = kind or ("numpy" if isinstance(pose, np.ndarray) else pose.device)
                poses.append(pose if isinstance(pose, np.ndarray) else pose.cpu().numpy())
                infos.append(self.info)
        if not poses:
            raise ValueError("Odometry.run: no frames")
        if timestamps is None:
            timestamps = getattr(frames, "timestamps", None)
        stamps = np.arange(len(poses), dtype=np.float64) if timestamps is None else \
            np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(stamps) != len(poses):
            raise ValueError(f"Odometry.run: {len(stamps)} timestamps for {len(poses)} frames")
        out = np.stack(poses)
        return Trajectory(
            poses=out if kind == "numpy" else torch.from_numpy(out).to(kind), timestamps=stamps,
            runtime=np.array([i.runtime for i in infos]),
            score=np.array([i.score for i in infos]),
            degenerate=np.array([i.degenerate for i in infos]),
            skipped=np.array([i.skipped for i in infos]),
            reasons={i.index: i.reason for i in infos if i.skipped})
