"""The hybrid mode's local map: point-to-plane ICP of each scan against its recent past.

``Odometry(refine="p2pl")`` refines every learned pose by a few point-to-plane ICP
iterations against a small map of the last ``max_frames`` frames, initialised with the
learned pose. Each frame is kept voxel-downsampled together with its pose (the clouds in
one tensor, in the coordinates of an anchor frame near the drive's recent past); on every
query the map is moved into the newest frame's coordinates (so float32 stays precise
however far the drive goes), averaged again on the voxel grid, capped to the
``max_points`` cells nearest the sensor, and given normals by plane fitting. Memory is
bounded by ``max_frames`` clouds of at most ``max_points`` points each.

The ICP loop is :func:`unpwc_svdlo.registration.icp` (the ICP-po2pl baseline's, on our
kernels ``radius_nearest`` and ``p2pl_solve``, its correspondences from a
:class:`~unpwc_svdlo.registration.RadiusIndex`). The map and the ICP stay on the device of
the scans (the network's: on CUDA the refinement runs there). Unlike the network's input, the scan keeps
its ground points, which pin down height, roll and pitch.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data.deskew import deskew
from unpwc_svdlo._device import to_device
from unpwc_svdlo.registration import IcpConfig, RadiusIndex, icp

__all__ = ["LocalMap", "MapRefinement", "RefineConfig", "parse_refine_config"]


@dataclass
class RefineConfig:
    """Settings of the hybrid mode's refinement (``Odometry(refine="p2pl")``)."""

    voxel_size: float = 0.5          # m, the scan's and the map's voxel grid
    max_range: float = 80.0          # m, scan points farther from the sensor are not used
    max_frames: int = 30             # recent frames held in the map
    max_points: int = 40000          # map cells kept (those nearest the sensor)
    iterations: int = 15             # point-to-plane ICP iterations per frame (at most)
    max_correspondence: float = 1.0  # m, nearest neighbours farther away are ignored
    normal_k: int = 10               # neighbours of the map's plane fits
    kernel: float | None = None      # m, Geman-McClure scale of the ICP's residuals (None: off)
    deskew: bool = False             # deskew the refinement's points (see MapRefinement)
    map_every: int = 1               # frames a built map serves (1: rebuilt for every frame)

    def __post_init__(self):
        for name in ("voxel_size", "max_range", "max_correspondence"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RefineConfig: {name} must be positive, got "
                                 f"{getattr(self, name)}")
        if not isinstance(self.deskew, bool):
            raise ValueError(f"RefineConfig: deskew must be True or False, got {self.deskew!r}")
        if self.kernel is not None and not self.kernel > 0:
            raise ValueError(f"RefineConfig: kernel must be positive or None, got {self.kernel}")
        for name, low in (("max_frames", 1), ("max_points", 3), ("iterations", 1),
                          ("normal_k", 3), ("map_every", 1)):
            if int(getattr(self, name)) < low:
                raise ValueError(f"RefineConfig: {name} must be >= {low}, got "
                                 f"{getattr(self, name)}")


def parse_refine_config(text: str) -> RefineConfig | None:
    """``"key=value,..."`` (fields of :class:`RefineConfig`: numbers, ``none`` for an
    optional one, ``true``/``false`` for a flag) -> that config; None for an empty text.
    ``ValueError`` naming a key that is not a field, a bad value or a setting out of
    range."""
    if not text:
        return None
    fields = {f.name: f for f in dataclasses.fields(RefineConfig)}
    kw = {}
    for item in text.split(","):
        key, eq, value = item.partition("=")
        if not eq or key not in fields:
            raise ValueError(f"refine config takes key=value of {', '.join(fields)}; "
                             f"got {item!r}")
        kind = fields[key].type
        try:
            if kind == "bool":
                if value not in ("true", "false"):
                    raise ValueError
                kw[key] = value == "true"
            else:
                kw[key] = None if value == "none" else (int(value) if kind == "int"
                                                         else float(value))
        except ValueError:
            raise ValueError(f"refine config {key}: not a "
                             f"{'true or false' if kind == 'bool' else 'number'}: "
                             f"{value!r}") from None
    return RefineConfig(**kw)


class LocalMap:
    """A bounded map of the last ``cfg.max_frames`` frames for scan-to-map refinement.

    Poses are (4, 4) float64 numpy arrays of each frame in a common frame (the first
    frame's lidar frame in :class:`~unpwc_svdlo.odometry.Odometry`). The frames' clouds are
    held as one tensor in the coordinates of an anchor frame (each frame's cloud moved there
    once, when it is added; the oldest dropped from the front), so that assembling the map
    in the newest frame's coordinates is one transform of one tensor. The anchor follows
    the drive: once the newest frame is more than :attr:`REANCHOR` metres from it, the held
    clouds move to the newest frame's coordinates, which keeps float32 as precise as in
    the newest frame's own.

    A built map (its points, normals and correspondence index, in the coordinates of the
    newest frame it was built at) serves ``cfg.map_every`` frames: 1 (the default) builds
    it again for every frame from all frames held; N > 1 registers the next N frames
    against it, the frames added meanwhile joining the next one built (a cheaper
    refinement, the map up to N - 1 frames older).
    """

    REANCHOR = 100.0     # m from the anchor at which the held clouds move to a new one

    def __init__(self, cfg: RefineConfig | None = None):
        self.cfg = cfg or RefineConfig()
        self._icp = IcpConfig(voxel_size=self.cfg.voxel_size,
                              max_correspondence=self.cfg.max_correspondence,
                              max_iterations=self.cfg.iterations, normal_k=self.cfg.normal_k,
                              kernel=self.cfg.kernel)
        self.clear()

    def __len__(self) -> int:
        return len(self._frames)

    def clear(self) -> None:
        self._frames: deque[tuple[np.ndarray, int]] = deque()   # (pose, points held)
        self._anchor = np.eye(4)
        self._cloud: torch.Tensor | None = None    # (P, 3) float32, in the anchor's frame
        # The map last built: (points, normals, RadiusIndex, the pose it is in), and the
        # frames added since.
        self._built: tuple | None = None
        self._since = 0

    def downsample(self, points: torch.Tensor) -> torch.Tensor:
        """A scan's finite points (N, >=3) -> voxel means (V, 3) float32 on the scan's device
        within ``max_range``, at most ``max_points`` (the nearest)."""
        pts = points[:, :3].detach().to(torch.float32)
        pts = pts[torch.isfinite(pts).all(1)]
        pts = pts[pts.norm(dim=1) <= self.cfg.max_range].contiguous()
        if pts.shape[0] == 0:
            return pts
        centres, _, _ = ops.voxel_mean(pts, self.cfg.voxel_size)
        return self._nearest(centres)

    def _nearest(self, pts: torch.Tensor) -> torch.Tensor:
        if pts.shape[0] <= self.cfg.max_points:
            return pts.contiguous()
        keep = torch.topk(pts.norm(dim=1), self.cfg.max_points, largest=False).indices
        return pts[torch.sort(keep).values].contiguous()

    @staticmethod
    def _moved(pts: torch.Tensor, rel: np.ndarray) -> torch.Tensor:
        """``pts`` (P, 3) float32 moved by the (4, 4) float64 ``rel`` (cast to float32)."""
        m = to_device(torch.from_numpy(rel).float(), pts.device)
        return torch.addmm(m[:3, 3], pts, m[:3, :3].T)

    def add(self, points: torch.Tensor, pose: np.ndarray) -> None:
        """Keep a downsampled cloud (V, 3) (from :meth:`downsample`) with its (4, 4) pose;
        the oldest frame goes once ``max_frames`` are held."""
        if points.shape[0] == 0:
            return
        pose = np.asarray(pose, dtype=np.float64).copy()
        if self._cloud is None:
            self._anchor, self._cloud = pose, points.to(torch.float32).contiguous()
            self._frames.append((pose, points.shape[0]))
            return
        if np.linalg.norm(pose[:3, 3] - self._anchor[:3, 3]) > self.REANCHOR:
            self._cloud = self._moved(self._cloud, np.linalg.inv(pose) @ self._anchor)
            self._anchor = pose
        kept = self._cloud
        if len(self._frames) == self.cfg.max_frames:
            kept = kept[self._frames.popleft()[1]:]
        new = self._moved(points.to(torch.float32), np.linalg.inv(self._anchor) @ pose)
        self._cloud = torch.cat([kept, new])
        self._frames.append((pose, points.shape[0]))
        self._since += 1

    def newest_pose(self) -> np.ndarray | None:
        """The (4, 4) pose of the newest frame held (None while the map is empty)."""
        return self._frames[-1][0] if self._frames else None

    def cloud(self) -> torch.Tensor | None:
        """The held frames' points (P, 3) float32 in the newest frame's coordinates, oldest
        frame first (None while the map is empty)."""
        if not self._frames:
            return None
        rel = np.linalg.inv(self._frames[-1][0]) @ self._anchor
        return self._moved(self._cloud, rel).contiguous()

    def build(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The map in the newest frame's coordinates: (points (M, 3), normals (M, 3))
        float32, or None while it holds too few points for plane fits."""
        if not self._frames:
            return None
        centres, _, _ = ops.voxel_mean(self.cloud(), self.cfg.voxel_size)
        centres = self._nearest(centres)
        if centres.shape[0] < max(self.cfg.normal_k, 6):
            return None
        normals = ops.estimate_normals(centres[None], self.cfg.normal_k)[0]
        return centres, normals

    def register(self, points: torch.Tensor, guess: np.ndarray) -> np.ndarray:
        """Refine the (4, 4) pose ``guess`` of a downsampled scan (V, 3) against the map.

        Returns the refined (4, 4) float64 pose in the common frame; the guess itself when
        the map is empty, too few points correspond, or the solve is not finite. Along
        directions the map does not constrain (a tunnel's axis) the pseudo-inverse of the
        point-to-plane solve keeps the guess.
        """
        guess = np.asarray(guess, dtype=np.float64)
        built = self._current()
        if built is None or points.shape[0] < 6:
            return guess
        centres, normals, index, ref = built
        init = np.linalg.inv(ref) @ guess          # the scan's pose in the map's frame
        rel = icp(points, centres, init, "po2pl", self._icp, tgt_normals=normals,
                  index=index)
        if not np.all(np.isfinite(rel)):
            return guess
        return ref @ rel

    def _current(self) -> tuple | None:
        """The map to register against: the one last built while it has served fewer than
        ``map_every`` frames, else one built now (None while too few points are held)."""
        if self._built is None or self._since >= self.cfg.map_every:
            built = self.build()
            if built is None:
                self._built = None
                return None
            index = RadiusIndex(built[0], self.cfg.max_correspondence)
            self._built, self._since = (*built, index, self._frames[-1][0]), 0
        return self._built


class MapRefinement:
    """The hybrid mode as a post-step of :class:`~unpwc_svdlo.estimator.Estimator`: each
    frame's scan downsampled (:meth:`LocalMap.downsample`, with the scan's preparation: in
    ``Odometry.run``'s preparing threads where there are some), its learned pose refined against
    the map (:meth:`LocalMap.register`), and the frame added to the map once its pose is
    final. The scans come checked (finite points), so the kernels run without their data
    checks (``ops.unchecked``: no wait for the GPU a call); a refined pose that is not
    finite is replaced by the guess in :meth:`LocalMap.register`.

    With ``RefineConfig(deskew=True)`` the downsampled scan is deskewed
    (:func:`unpwc_svdlo.data.deskew.deskew`, each voxel mean's firing time from its
    azimuth) with the motion from the map's newest frame to the learned pose and
    registered, then deskewed with the motion to that refined pose and registered again
    (two registrations a frame), and deskewed with the final motion when it joins the map;
    the network
    still gets the raw scan, so ``Odometry.run`` keeps batching its pairs (unlike
    ``Odometry(deskew=True)``, which deskews every scan before the network and makes the
    frames sequential). After a skipped frame that motion spans the gap, so the scan
    following it is deskewed by more than one frame's motion."""

    needs_raw = True
    begins_early = True     # the downsampling needs the scan alone: done with its preparation

    def __init__(self, cfg: RefineConfig | None = None):
        self.map = LocalMap(cfg)

    def begin(self, raw: torch.Tensor) -> torch.Tensor:
        with ops.unchecked():
            return self.map.downsample(raw)

    def refine(self, state: torch.Tensor, pose: np.ndarray) -> np.ndarray:
        with ops.unchecked():
            refined = self.map.register(self._deskewed(state, pose), pose)
            if self.map.cfg.deskew and self.map.newest_pose() is not None:
                # The learned motion deskews poorly at speed; the refined one, better.
                refined = self.map.register(self._deskewed(state, refined), refined)
            return refined

    def commit(self, state: torch.Tensor, pose: np.ndarray) -> None:
        self.map.add(self._deskewed(state, pose), pose)

    def _deskewed(self, state: torch.Tensor, pose: np.ndarray) -> torch.Tensor:
        """``state`` deskewed with the motion from the map's newest frame to ``pose`` (as it
        is without ``RefineConfig(deskew=True)`` or while the map is empty)."""
        newest = self.map.newest_pose()
        if not self.map.cfg.deskew or newest is None or state.shape[0] == 0:
            return state
        return deskew(state, np.linalg.inv(newest) @ np.asarray(pose, dtype=np.float64))

    def reset(self) -> None:
        self.map.clear()
