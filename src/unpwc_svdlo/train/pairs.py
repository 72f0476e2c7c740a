"""Consecutive frame pairs (k, k+1) of preprocessed frames, cached in memory.

Every frame is preprocessed once (:class:`PreprocessedSequence`): the network's cloud and
normals (C0, 3) by :func:`unpwc_svdlo.data.preprocess`, and, for training, the loss cloud
(M, 3) by :func:`unpwc_svdlo.data.prepare_for_loss` with its normals (min(k, M) neighbours).
Preprocessing runs on ``device`` (a GPU is much faster) and the results are kept on
``cache_device`` (CPU memory by default). :class:`FramePairs` is the torch Dataset over the
pairs of several sequences; :func:`collate_pairs` stacks the network clouds and pads the loss
clouds with masks.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from unpwc_svdlo._device import to_device
from unpwc_svdlo.data import open_sequence, prepare_for_loss, preprocess
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.geometry import euler_to_matrix
from unpwc_svdlo.train.augment import Augmentation, check_frame_gaps
from unpwc_svdlo.train.checkpoint import atomic_save
from unpwc_svdlo.train.loss import loss_normals, pad_clouds

__all__ = ["FramePairs", "PreprocessedSequence", "collate_pairs", "loss_cloud",
           "open_sequences", "preprocessed_sequence"]


def open_sequences(root: str | Path, names: list[str], what: str = "training",
                   need_poses: bool = False) -> list:
    """Open ``names`` under ``root``, with errors naming the sequence: missing, fewer than 2
    frames, or (``need_poses``) without ground-truth poses."""
    out = []
    for name in names:
        try:
            seq = open_sequence(root, name)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{what} sequence {name!r} not found under {root}: "
                                    f"{err}") from None
        if len(seq) < 2:
            raise ValueError(f"{what} sequence {name!r} under {root} has {len(seq)} frame(s); "
                             f"frame pairs need at least 2")
        if need_poses and seq.poses is None:
            raise ValueError(f"{what} sequence {name!r} under {root} has no ground-truth "
                             f"poses; validation needs them")
        out.append((str(name), seq))
    return out


def loss_cloud(scan, cfg: PreprocessConfig, loss_normal_k: int = 16
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss's cloud of one raw scan and its normals, (M, 3) each, on the scan's device
    (:func:`unpwc_svdlo.data.prepare_for_loss`, then :func:`~unpwc_svdlo.train.loss.
    loss_normals` on min(``loss_normal_k``, M) neighbours); ValueError when fewer than 3
    points are left."""
    q = prepare_for_loss(scan, cfg)
    if q.shape[0] < 3:
        raise ValueError(f"only {q.shape[0]} loss points after ground removal")
    return q, loss_normals(q, loss_normal_k)


class PreprocessedSequence:
    """One sequence's frames, preprocessed once.

    Attributes:
        name: the sequence name.
        points, normals: (K, C0, 3) float32 network clouds and normals.
        loss_points, loss_normals: K tensors (M_k, 3) (empty lists when ``with_loss`` is off).
        poses: (K, 4, 4) float64 ground truth or None (never used by the training loss).
    """

    def __init__(self, name: str, seq, cfg: PreprocessConfig, loss_normal_k: int = 16,
                 with_loss: bool = True, device: str | torch.device = "cpu",
                 cache_device: str | torch.device = "cpu",
                 progress: Callable[[int], None] | None = None):
        self.name = name
        k = len(seq)
        if k < 2:
            raise ValueError(f"sequence {name!r} has {k} frame(s); frame pairs need at least 2")
        self.poses = None if seq.poses is None else np.asarray(seq.poses, dtype=np.float64)
        pts, nrm, self.loss_points, self.loss_normals = [], [], [], []
        for i in range(k):
            scan = torch.from_numpy(np.ascontiguousarray(seq[i])).to(device)
            try:
                p, n = preprocess(scan, cfg)
                pts.append(p.to(cache_device))
                nrm.append(n.to(cache_device))
                if with_loss:
                    q, qn = loss_cloud(scan, cfg, loss_normal_k)
                    self.loss_points.append(q.to(cache_device))
                    self.loss_normals.append(qn.to(cache_device))
            except ValueError as err:
                raise ValueError(f"sequence {name!r}, frame {i}: {err}") from None
            if progress is not None:
                progress(1)
        self.points = torch.stack(pts)
        self.normals = torch.stack(nrm)

    def __len__(self) -> int:
        return self.points.shape[0]

    def state(self) -> dict:
        """The preprocessed tensors (on the CPU), for :func:`preprocessed_sequence`'s cache."""
        return {"points": self.points.cpu(), "normals": self.normals.cpu(),
                "loss_points": [t.cpu() for t in self.loss_points],
                "loss_normals": [t.cpu() for t in self.loss_normals]}

    @classmethod
    def from_state(cls, name: str, state: dict, poses, cache_device="cpu"
                   ) -> "PreprocessedSequence":
        """The inverse of :meth:`state`; ``poses`` come from the sequence, not the state."""
        self = cls.__new__(cls)
        self.name = name
        self.poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self.points = state["points"].to(cache_device)
        self.normals = state["normals"].to(cache_device)
        self.loss_points = [t.to(cache_device) for t in state["loss_points"]]
        self.loss_normals = [t.to(cache_device) for t in state["loss_normals"]]
        return self


# What a cached preprocessing depends on besides its inputs: the code that computes it
# (the readers and preprocessing in data/, the op wrappers in ops/, this file and the loss
# normals, and the compiled kernels).
_CACHE_FORMAT = 1


@functools.lru_cache(maxsize=1)
def _code_key() -> tuple:
    root = Path(__file__).resolve().parents[1]
    files = sorted([*root.glob("data/*.py"), *root.glob("ops/*.py"),
                    root / "train" / "loss.py", root / "train" / "pairs.py"])
    key = [[f.relative_to(root).as_posix(), hashlib.sha256(f.read_bytes()).hexdigest()]
           for f in files]
    from unpwc_svdlo._ext import extension_path
    st = os.stat(extension_path())
    return tuple(map(tuple, key)) + (("_C", st.st_size, st.st_mtime_ns),)


def _cache_file(cache_dir: Path, name: str, seq, cfg: PreprocessConfig, loss_normal_k: int,
                with_loss: bool, device) -> Path | None:
    files = getattr(seq, "files", None)
    if not files or len(files) != len(seq):
        return None    # a sequence that is not a list of scan files: nothing to key on
    src = []
    for f in files:
        st = os.stat(f)
        src.append([str(Path(f).resolve()), st.st_size, st.st_mtime_ns])
    key = json.dumps({"format": _CACHE_FORMAT, "code": _code_key(), "files": src,
                      "preprocess": dataclasses.asdict(cfg), "loss_normal_k": loss_normal_k,
                      "with_loss": with_loss, "device": torch.device(device).type},
                     sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:24]
    return Path(cache_dir) / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}-{digest}.pt"


def preprocessed_sequence(name: str, seq, cfg: PreprocessConfig, loss_normal_k: int = 16,
                          with_loss: bool = True, device: str | torch.device = "cpu",
                          cache_device: str | torch.device = "cpu",
                          progress: Callable[[int], None] | None = None,
                          cache_dir: str | Path | None = None) -> PreprocessedSequence:
    """:class:`PreprocessedSequence` (same arguments), read from ``cache_dir`` when an
    earlier run on this machine wrote it there, else computed and written there.

    The file's name holds a hash of everything the result depends on: the scan files
    (path, size, modification time), the preprocessing config, ``loss_normal_k``,
    ``with_loss``, the device type it runs on, and the code (the sources of ``data/``,
    ``ops/``, the loss and this module, and the compiled kernels), so a changed input makes a new file rather than
    reusing a stale one. Files are written atomically; one that cannot be read is computed
    again (with a warning) and replaced. ``cache_dir=None``: no cache.
    """
    path = None if cache_dir is None else _cache_file(
        Path(cache_dir), name, seq, cfg, loss_normal_k, with_loss, device)
    if path is not None and path.is_file():
        try:
            out = PreprocessedSequence.from_state(
                name, torch.load(path, map_location="cpu", weights_only=True), seq.poses,
                cache_device)
            if len(out) != len(seq):
                raise ValueError(f"{len(out)} frames, the sequence has {len(seq)}")
        except Exception as err:    # unreadable or wrong: compute it again
            warnings.warn(f"preprocessing cache {path} could not be used ({err}); "
                          f"preprocessing {name!r} again", stacklevel=2)
        else:
            if progress is not None:
                progress(len(out))
            return out
    out = PreprocessedSequence(name, seq, cfg, loss_normal_k, with_loss=with_loss,
                               device=device, cache_device=cache_device, progress=progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_save(out.state(), path)
    return out


class FramePairs(Dataset):
    """The pairs (k, k+g) of every sequence for every frame gap g in ``gaps``, in order:
    sequence by sequence, then gap by gap, k ascending. ``gaps=(1,)`` (the default, the
    paper's consecutive frames) gives the pairs (k, k+1).

    Optional label-free augmentation (``augmentation``, an
    :class:`~unpwc_svdlo.train.augment.Augmentation`), off by default: with
    probability ``reverse_prob`` a pair is given backwards (source frame k+g, target frame
    k, so the motion is the inverse), and ``yaw_max_deg`` > 0 turns both clouds of a pair
    (points and normals, network and loss clouds) by one yaw angle drawn uniformly from
    [-yaw_max_deg, yaw_max_deg] about the sensor's z axis, and ``scale_max`` > 1 scales
    both clouds' points (network and loss clouds; normals keep their directions) by one
    factor drawn log-uniformly from [1/scale_max, scale_max], which scales the pair's
    translation by it and leaves its rotation as it was: the same street driven faster or
    slower, without a label; and ``turn_max_deg`` > 0 turns the source's
    clouds by +d/2 and the target's by -d/2 about the sensor's z axis, d drawn uniformly
    from [-turn_max_deg, turn_max_deg]: the motion (R, t) becomes
    (Rz(-d/2) R Rz(-d/2), Rz(-d/2) t), the same drive with its yaw changed by -d and the
    chord turned by half of it, as on an arc, so a car that drove straight now drives a
    bend; and ``tilt_max_deg`` > 0 does the same about the sensor's y axis
    (source +d/2, target -d/2 of pitch, d drawn uniformly from [-tilt_max_deg,
    tilt_max_deg]): the motion becomes (Ry(-d/2) R Ry(-d/2), Ry(-d/2) t), the same drive
    over a crest or a dip whose pitch changes by -d a frame, the chord following by half
    of it. The sensor-side parts come first, in this order, and change only the network
    clouds (``src_points``, ``src_normals``, ``tgt_points``, ``tgt_normals``; the loss
    clouds stay clean): ``drop_lowest_extra_max`` > 0 drops the lowest fraction q of each
    network cloud's points by height, q drawn uniformly from [0, drop_lowest_extra_max]
    once a pair; ``dropout_max`` > 0 then drops each remaining point with probability f,
    drawn uniformly from [0, dropout_max] for each of the two clouds; the points left (at
    least 3, in their order) are repeated cyclically up to the cloud's size with their
    normals, as :func:`unpwc_svdlo.data.preprocess` fills a sparse scan's cloud;
    ``range_noise_m`` > 0 then moves every network point along its ray by Gaussian noise of
    standard deviation ``range_noise_m * r / 20`` (r its range in metres; normals kept).
    ``height_max_m`` > 0 then adds one offset h, drawn uniformly from [-height_max_m,
    height_max_m], to the z of every cloud of the pair (network and loss): the motion
    (R, t) becomes (R, t + c - R c) with c = (0, 0, h), another mounting height. Then come
    the yaw, the turn, the tilt and the scale. The draws are a function of
    (``seed``, the epoch set by :meth:`set_epoch`, the item index) only, so an epoch
    replays exactly on resume and in every DataLoader worker.

    Item ``i`` is a dict: ``src_points``, ``src_normals``, ``tgt_points``, ``tgt_normals``
    (C0, 3) network clouds; ``src_loss`` (M, 3), ``tgt_loss`` (M', 3), ``tgt_loss_normals``
    (M', 3); ``seq`` (int index into ``sequences``), ``frame`` (the source's index),
    ``gap`` (target index minus source index: g, or -g for a reversed pair), ``yaw``
    (radians, 0.0 without augmentation), ``scale`` (1.0 without it), ``turn`` and ``tilt``
    (d, radians, 0.0 without them), ``height`` (h, metres, 0.0 without it).
    """

    def __init__(self, sequences: list[PreprocessedSequence], gaps: tuple[int, ...] = (1,),
                 augmentation: Augmentation | None = None, seed: int = 0):
        if not sequences:
            raise ValueError("FramePairs: no sequences")
        gaps = check_frame_gaps(gaps, "FramePairs: gaps")
        augmentation = Augmentation() if augmentation is None else augmentation
        if not isinstance(augmentation, Augmentation):
            raise TypeError(f"FramePairs: augmentation must be an Augmentation or None, got "
                            f"{type(augmentation).__name__}")
        self.augmentation = augmentation.checked("FramePairs")
        for s in sequences:
            if not s.loss_points:
                raise ValueError(f"FramePairs: sequence {s.name!r} was preprocessed without "
                                 f"loss clouds")
        self.sequences, self.gaps = sequences, gaps
        self.seed, self.epoch = int(seed), 0
        self.index = [(j, k, g) for j, s in enumerate(sequences) for g in gaps
                      for k in range(len(s) - g)]
        if not self.index:
            raise ValueError(f"FramePairs: no sequence is longer than the smallest frame gap "
                             f"{min(gaps)}, so there are no pairs")

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose augmentation draws :meth:`__getitem__` makes."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        j, k, g = self.index[i]
        s = self.sequences[j]
        a, b, yaw, scale, turn, tilt, height = k, k + g, 0.0, 1.0, 0.0, 0.0, 0.0
        aug = self.augmentation
        if aug.active:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            # Drawn in this order always, so adding the scale, the turn and the tilt left
            # older runs' draws as they were.
            reverse, u = rng.random() < aug.reverse_prob, rng.uniform(-1.0, 1.0)
            v, w = rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)
            x = rng.uniform(-1.0, 1.0)
            if reverse:
                a, b, g = b, a, -g
            yaw = math.radians(aug.yaw_max_deg) * u if aug.yaw_max_deg > 0 else 0.0
            scale = aug.scale_max ** v if aug.scale_max > 1 else 1.0
            turn = math.radians(aug.turn_max_deg) * w if aug.turn_max_deg > 0 else 0.0
            tilt = math.radians(aug.tilt_max_deg) * x if aug.tilt_max_deg > 0 else 0.0
            # The sensor-side draws, after the older ones so that those stay as they were.
            h, q = rng.uniform(-1.0, 1.0), rng.uniform(0.0, 1.0)
            drop_src, drop_tgt = rng.uniform(0.0, 1.0, size=2)
            noise_seed = int(rng.integers(2 ** 62))
            height = aug.height_max_m * h
        item = {"src_points": s.points[a], "src_normals": s.normals[a],
                "tgt_points": s.points[b], "tgt_normals": s.normals[b],
                "src_loss": s.loss_points[a], "tgt_loss": s.loss_points[b],
                "tgt_loss_normals": s.loss_normals[b], "seq": j, "frame": a, "gap": g,
                "yaw": yaw, "scale": scale, "turn": turn, "tilt": tilt, "height": height}
        if aug.thins:
            gen = torch.Generator().manual_seed(noise_seed)
            for side, f in (("src", drop_src), ("tgt", drop_tgt)):
                item[f"{side}_points"], item[f"{side}_normals"] = _thinned(
                    item[f"{side}_points"], item[f"{side}_normals"],
                    aug.drop_lowest_extra_max * q, aug.dropout_max * f, aug.range_noise_m, gen)
        if height != 0.0:   # another mounting height: every cloud's z
            for key in _POINT_KEYS:
                shift = torch.tensor([0.0, 0.0, height], dtype=item[key].dtype)
                item[key] = item[key] + to_device(shift, item[key].device)
        if yaw != 0.0:   # one turn about z for every cloud of the pair
            _turn(item, _CLOUD_KEYS, yaw)
        if turn != 0.0:  # the pair's yaw changes by -turn
            _split(item, turn, axis=2)
        if tilt != 0.0:  # the same about y: the pair's pitch changes by -tilt
            _split(item, tilt, axis=1)
        if scale != 1.0:  # points only: a uniform scaling keeps every normal's direction
            for key in _POINT_KEYS:
                item[key] = item[key] * scale
        return item


_SRC_KEYS = ("src_points", "src_normals", "src_loss")
_TGT_KEYS = ("tgt_points", "tgt_normals", "tgt_loss", "tgt_loss_normals")
_CLOUD_KEYS = _SRC_KEYS + _TGT_KEYS
_POINT_KEYS = ("src_points", "tgt_points", "src_loss", "tgt_loss")


def _thinned(points: torch.Tensor, normals: torch.Tensor, lowest: float, dropout: float,
             noise: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """One network cloud (C0, 3) and its normals as a sparser, noisier sensor would give
    them: the lowest ``lowest`` fraction of points dropped by height, each other point
    dropped with probability ``dropout`` (at least 3 kept), the rest repeated cyclically to
    C0 rows, and every point moved along its ray by N(0, (noise * r / 20)^2). The random
    numbers come from ``gen`` (a CPU generator), the same on every device."""
    n, dev = points.shape[0], points.device
    keep = torch.arange(n, device=dev)
    if lowest > 0:
        cut = min(int(n * lowest), n - 3)
        keep = torch.sort(torch.argsort(points[:, 2], stable=True)[cut:]).values
    if dropout > 0:   # the kept positions found on the host: no wait for the device
        kept = torch.nonzero(torch.rand(keep.shape[0], generator=gen) >= dropout).view(-1)
        keep = keep[to_device(kept, dev)] if kept.shape[0] >= 3 else keep[:3]
    if keep.shape[0] < n:
        idx = keep[torch.arange(n, device=dev) % keep.shape[0]]
        points, normals = points[idx], normals[idx]
    if noise > 0:
        step = to_device(torch.randn(n, 1, generator=gen).to(points.dtype), dev) * (noise / 20.0)
        points = points + points * step      # r * step along the unit ray p / r
    return points, normals


def _turn(item: dict, keys: tuple[str, ...], angle: float, axis: int = 2) -> None:
    """Turns the clouds ``item[key]`` (points or normals, (N, 3) rows) by ``angle`` radians
    about the sensor's z axis (``axis`` 2; 1: its y axis), in place in the dict."""
    euler = [0.0, 0.0, 0.0]
    euler[axis] = angle
    r_t = euler_to_matrix(torch.tensor(euler, dtype=torch.float64)).T
    on = {}       # one copy per dtype and device (to a GPU without waiting for it)
    for key in keys:
        t = item[key]
        if (t.dtype, t.device) not in on:
            on[t.dtype, t.device] = to_device(r_t.to(t.dtype), t.device)
        item[key] = t @ on[t.dtype, t.device]


def _split(item: dict, angle: float, axis: int) -> None:
    """Half of ``angle`` each way about ``axis``: the source's clouds by +angle/2, the
    target's by -angle/2, so the pair's motion turns by -angle as on an arc."""
    _turn(item, _SRC_KEYS, angle / 2, axis)
    _turn(item, _TGT_KEYS, -angle / 2, axis)


def collate_pairs(items: list[dict]) -> dict:
    """Batch of B items: network clouds stacked (B, C0, 3); loss clouds padded by
    :func:`unpwc_svdlo.train.loss.pad_clouds` to ``src_loss`` (B, M, 3) with ``src_mask``
    (B, M) and ``tgt_loss``, ``tgt_loss_normals`` (B, N, 3) with ``tgt_mask`` (B, N);
    ``seq``, ``frame`` and ``gap`` as (B,) int64, ``yaw``, ``scale``, ``turn``, ``tilt`` and
    ``height`` (B,) float64."""
    out = {key: torch.stack([it[key] for it in items])
           for key in ("src_points", "src_normals", "tgt_points", "tgt_normals")}
    out["src_loss"], out["src_mask"] = pad_clouds([it["src_loss"] for it in items])
    out["tgt_loss"], out["tgt_loss_normals"], out["tgt_mask"] = pad_clouds(
        [it["tgt_loss"] for it in items], [it["tgt_loss_normals"] for it in items])
    out["seq"] = torch.tensor([it["seq"] for it in items])
    out["frame"] = torch.tensor([it["frame"] for it in items])
    out["gap"] = torch.tensor([it["gap"] for it in items])
    out["yaw"] = torch.tensor([float(it.get("yaw", 0.0)) for it in items], dtype=torch.float64)
    out["scale"] = torch.tensor([float(it.get("scale", 1.0)) for it in items],
                                dtype=torch.float64)
    out["turn"] = torch.tensor([float(it.get("turn", 0.0)) for it in items],
                               dtype=torch.float64)
    out["tilt"] = torch.tensor([float(it.get("tilt", 0.0)) for it in items],
                               dtype=torch.float64)
    out["height"] = torch.tensor([float(it.get("height", 0.0)) for it in items],
                                 dtype=torch.float64)
    return out
