"""A lidar simulator: the library's built-in data, for training, tests and benchmarks.

Scenes are built procedurally and ray cast analytically with numpy (no mesh, no external
ray caster), so the data needs no extra dependency and is exactly reproducible from its
seed. Six scene families (:data:`SCENES`) and five sensor models (:data:`SENSORS`) are
randomised per sequence: road shape, cross-section and materials, buildings, vegetation,
parked and moving traffic, pedestrians, the drive (stops, starts, lane changes, tight turns,
bumps), the sensor's mounting height and pitch and its per-beam calibration errors, traffic
density and weather-like dropout. See ``docs/datasets.md`` ("The simulator").

What a scan holds: each column of a sweep is fired at its own time while the vehicle moves
(``motion_compensated=False``, the default, is what a real sensor reports: every point in
the sensor frame of its own firing time); ``motion_compensated=True`` expresses every point
in the sensor frame at the frame's timestamp, as KITTI odometry's scans roughly are. Poses
are the sensor's at the frame's timestamp, the middle of the sweep (facing forward).

Frames: world = the lidar frame of frame 0; ``poses`` are lidar-frame poses (frame i ->
frame 0); the KITTI pose file holds them in the cam0 frame via ``Tr`` as KITTI does.

The two ``legacy-*`` scenes are the original simulator (flat ground, an ideal HDL-64E-like
sensor without sweep distortion, boxes, poles and spheres along a street), kept bit for bit
because the shipped weights were trained on it and the in-domain test streets come from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.poses import lidar_to_cam, write_kitti_poses
from unpwc_svdlo.data.simulate import legacy
from unpwc_svdlo.data.simulate.caster import Sweep, cast_boxes, cast_cylinders, cast_volumes
from unpwc_svdlo.data.simulate.legacy import TR_VELO_TO_CAM
from unpwc_svdlo.data.simulate.objects import SceneBuilder
from unpwc_svdlo.data.simulate.road import MARGIN, Ground, centreline, elevation_profile
from unpwc_svdlo.data.simulate.scenes import FAMILIES
from unpwc_svdlo.data.simulate.sensors import SENSORS, measure, mount
from unpwc_svdlo.data.simulate.trajectory import drive

__all__ = ["FAMILY_NAMES", "LEGACY_SCENES", "SCENES", "SENSORS", "SimConfig", "SimResult",
           "TR_VELO_TO_CAM", "choices", "drive_metres", "simulate", "simulate_sequence",
           "write_kitti_layout"]

LEGACY_SCENES = ("legacy-street", "legacy-tunnel")
FAMILY_NAMES = tuple(FAMILIES)
SCENES = FAMILY_NAMES + LEGACY_SCENES


@dataclass
class SimConfig:
    """One simulated sequence. Fields left None are drawn from the seed.

    ``scene``: one of :data:`SCENES`; ``sensor``: one of :data:`SENSORS` (ignored by the
    legacy scenes, which use their own 64-beam sensor); ``azimuth_steps``: columns a sweep
    (None: the sensor's; fewer make small, fast test data); ``traffic``: density of parked
    and moving traffic and pedestrians (1 typical); ``weather``: the share of returns lost
    to rain or fog (0-0.9); ``mount_height`` (m) and ``mount_pitch_deg``: the sensor on the
    vehicle; ``calibrated``: no per-beam calibration error; ``motion_compensated``: see the
    module's docstring. ``max_range``, ``range_noise``, ``dropout``, ``sensor_height`` and
    ``moving_vehicles`` are the legacy scenes' settings.
    """
    frames: int = 200
    seed: int = 0
    scene: str = "urban"
    sensor: str = "hdl64"
    azimuth_steps: int | None = None
    hz: float = 10.0
    traffic: float | None = None
    weather: float | None = None
    mount_height: float | None = None
    mount_pitch_deg: float | None = None
    calibrated: bool = False
    motion_compensated: bool = False
    max_range: float = 120.0
    range_noise: float = 0.01
    dropout: float = 0.03
    sensor_height: float = 1.73
    moving_vehicles: bool = True

    def check(self) -> None:
        """Raise ValueError with one line naming the first bad field."""
        def bad(msg):
            raise ValueError(f"simulate: {msg}")
        if self.scene not in SCENES:
            bad(f"scene must be one of {', '.join(SCENES)}; got {self.scene!r}")
        if self.sensor not in SENSORS:
            bad(f"sensor must be one of {', '.join(SENSORS)}; got {self.sensor!r}")
        if not isinstance(self.frames, (int, np.integer)) or self.frames < 2:
            bad(f"frames must be an integer >= 2, got {self.frames!r}")
        if not (isinstance(self.hz, (int, float)) and 1.0 <= self.hz <= 50.0):
            bad(f"hz must be within 1-50, got {self.hz!r}")
        if self.azimuth_steps is not None and not (16 <= int(self.azimuth_steps) <= 8192):
            bad(f"azimuth_steps must be within 16-8192, got {self.azimuth_steps!r}")
        if self.traffic is not None and not (0.0 <= self.traffic <= 5.0):
            bad(f"traffic must be within 0-5, got {self.traffic!r}")
        if self.weather is not None and not (0.0 <= self.weather <= 0.9):
            bad(f"weather must be within 0-0.9, got {self.weather!r}")
        if self.mount_height is not None and not (0.3 <= self.mount_height <= 5.0):
            bad(f"mount_height must be within 0.3-5 m, got {self.mount_height!r}")
        if self.mount_pitch_deg is not None and not (-15.0 <= self.mount_pitch_deg <= 15.0):
            bad(f"mount_pitch_deg must be within -15..15, got {self.mount_pitch_deg!r}")


class SimResult(tuple):
    """``(scans, poses, timestamps)``, unpackable as a tuple, with ``info``: what was drawn
    for the sequence (scene, sensor, mounting, traffic, weather, distance driven...)."""

    def __new__(cls, scans, poses, stamps, info):
        self = super().__new__(cls, (scans, poses, stamps))
        self.info = info
        return self


def choices() -> dict:
    """Scene families and sensor models with a line on each (for ``simulate --list``)."""
    scenes = {name: fam(np.random.default_rng(0)).description for name, fam in FAMILIES.items()}
    scenes["legacy-street"] = ("the original simulator's street: flat ground, an ideal sensor "
                               "without sweep distortion (the shipped weights' training data)")
    scenes["legacy-tunnel"] = "the original simulator's tunnel"
    return {"scenes": scenes, "sensors": {k: v.description for k, v in SENSORS.items()}}


def simulate_sequence(cfg: SimConfig, workers: int = 1) -> SimResult:
    """Simulate a sequence in memory: a list of (N_i, 4) float32 scans (x, y, z,
    reflectance in the lidar frame), (K, 4, 4) lidar-frame poses (frame i -> frame 0) and
    (K,) timestamps in seconds, with ``.info``. Deterministic in ``cfg``: ``workers`` > 1
    casts the frames in that many processes, with the same result bit for bit (the legacy
    scenes ignore it). The processes are spawned and import the calling script: call it
    under ``if __name__ == "__main__":`` there."""
    cfg.check()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"simulate: workers must be an int >= 1, got {workers!r}")
    if cfg.scene in LEGACY_SCENES:
        old = legacy.SimConfig(frames=cfg.frames, seed=cfg.seed,
                               scene=cfg.scene.split("-", 1)[1],
                               azimuth_steps=int(cfg.azimuth_steps or 2000),
                               max_range=cfg.max_range, range_noise=cfg.range_noise,
                               dropout=cfg.dropout, sensor_height=cfg.sensor_height,
                               moving_vehicles=cfg.moving_vehicles, hz=cfg.hz)
        scans, poses, stamps = legacy.simulate_sequence(old)
        dist = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
        return SimResult(scans, poses, stamps, {"scene": cfg.scene, "sensor": "legacy-hdl64",
                                                "metres": dist})
    return _simulate(cfg, workers)


def _drive(cfg: SimConfig):
    """What a sequence draws before any ray is cast: ``(rng, sensor, traffic, weather,
    layout, road, ground, path)``, in the order the seed's stream is consumed."""
    rng = np.random.default_rng(cfg.seed)
    sensor = mount(SENSORS[cfg.sensor], rng, columns=cfg.azimuth_steps,
                   height=cfg.mount_height, pitch_deg=cfg.mount_pitch_deg,
                   calibrated=cfg.calibrated)
    traffic = float(rng.uniform(0.3, 1.5)) if cfg.traffic is None else float(cfg.traffic)
    draw_w = float(rng.uniform(0.02, 0.25)) if rng.random() < 0.3 else 0.0
    weather = draw_w if cfg.weather is None else float(cfg.weather)
    layout = FAMILIES[cfg.scene](rng)
    duration = (cfg.frames - 1) / cfg.hz + 1.0 / cfg.hz
    reach = layout.style.cruise[1] * 1.15 * duration
    road = centreline(rng, 2 * MARGIN + reach + 50.0, layout.segments)
    elev = elevation_profile(rng, road.s, layout.max_grade, layout.hilliness)
    ground = Ground(road, elev, layout.lateral, rng, (MARGIN, MARGIN + reach), layout.terrain,
                    0.25)
    path = drive(rng, road, ground, layout.style, duration, layout.lane0)
    return rng, sensor, traffic, weather, layout, road, ground, path


def drive_metres(cfg: SimConfig) -> float:
    """The metres the sensor of ``cfg``'s sequence travels over its frames, without casting a
    ray (about a second): to choose a frame count for a distance. The legacy scenes are
    simulated in full."""
    cfg.check()
    if cfg.scene in LEGACY_SCENES:
        return simulate_sequence(cfg).info["metres"]
    _, sensor, *_, path = _drive(cfg)
    pos = path.poses(np.arange(cfg.frames) / cfg.hz, sensor.height, sensor.pitch)[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))


def _world(cfg: SimConfig) -> tuple:
    """``(sensor, traffic, weather, ground, path, scene)`` of ``cfg``'s sequence: everything
    drawn before a ray is cast, the same on every call for one ``cfg``."""
    rng, sensor, traffic, weather, layout, road, ground, path = _drive(cfg)
    builder = SceneBuilder(rng, road, ground, MARGIN - 125.0,
                           float(path.s.max()) + 125.0, layout.clearance, path, traffic)
    layout.furnish(builder, traffic)
    return sensor, traffic, weather, ground, path, builder.build()


def _cast(cfg: SimConfig, world: tuple, frames) -> list[np.ndarray]:
    """The scans of the frames ``frames`` (indices) of ``cfg``'s sequence in ``world``: each
    frame's draws come from a generator of its own (seeded by the sequence's seed and the
    frame's index), so any subset of frames casts as it does in the whole sequence."""
    sensor, _, weather, ground, path, scene = world
    model = sensor.model
    col_dt = sensor.column_time() / cfg.hz
    true_dirs = sensor.directions(true=True)
    nominal = sensor.directions(true=False)
    el_max = float(np.max(np.abs(sensor.elevation_true)))
    scans = []
    for i in frames:
        t = i / cfg.hz
        cols = path.poses(t + col_dt, sensor.height, sensor.pitch)
        mid = path.poses(np.array([t]), sensor.height, sensor.pitch)[0]
        rot, org = cols[:, :3, :3], cols[:, :3, 3]
        dirs = np.matmul(true_dirs.transpose(1, 0, 2), rot.transpose(0, 2, 1)).transpose(1, 0, 2)
        tilt = math.acos(min(1.0, float(np.min(rot[:, 2, 2])))) + abs(sensor.pitch)
        yaw_c = np.unwrap(np.arctan2(rot[:, 1, 0], rot[:, 0, 0]))
        sweep = Sweep(org, col_dt, dirs, sensor.elevation_true, mid[:3, 3],
                      math.atan2(mid[1, 0], mid[0, 0]),
                      tilt * math.tan(el_max) + 0.5 * float(np.ptp(yaw_c)) + 0.01,
                      float(np.max(np.linalg.norm(org - mid[:3, 3], axis=1))),
                      model.max_range)
        frng = np.random.default_rng([cfg.seed, 1, int(i)])
        down = np.flatnonzero(sweep.flat[:, 2] < 0.1)
        tg, cg, rg = ground.cast(sweep.ray_origin(down), sweep.flat[down], model.max_range)
        sweep.offer(down, tg, cg, rg)
        cast_boxes(sweep, scene.boxes_at(t), frng)
        cast_cylinders(sweep, scene.cylinders)
        cast_volumes(sweep, scene.volumes, frng)
        shape = (sensor.beams, sensor.columns)
        rng_m, inten = measure(sensor, frng, sweep.best.reshape(shape),
                               sweep.cos.reshape(shape), sweep.refl.reshape(shape), weather)
        keep = np.isfinite(rng_m)
        pts = nominal[keep] * rng_m[keep][:, None]
        if cfg.motion_compensated:
            c = np.nonzero(keep)[1]
            world_pts = np.einsum("nij,nj->ni", rot[c], pts) + org[c]
            pts = (world_pts - mid[:3, 3]) @ mid[:3, :3]
        scans.append(np.c_[pts, inten[keep]].astype(np.float32))
    return scans


def _cast_part(cfg: SimConfig, frames: list[int]) -> list[np.ndarray]:
    """A worker's share: the world drawn again from ``cfg`` (the same as the caller's), then
    its frames cast."""
    return _cast(cfg, _world(cfg), frames)


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _cast_parallel(cfg: SimConfig, workers: int) -> list[np.ndarray]:
    """Every frame's scan, the frames split into ``workers`` runs of consecutive frames, each
    cast in a process of its own. The processes start fresh (spawn: forking a process whose
    BLAS or OpenMP threads run can hang the child) with one BLAS thread each unless the
    environment sets its own count, so that the workers share the cores."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    from concurrent.futures.process import BrokenProcessPool

    parts = [p.tolist() for p in np.array_split(np.arange(cfg.frames), workers)]
    unset = [v for v in _THREAD_VARS if v not in os.environ]
    os.environ.update({v: "1" for v in unset})     # read by the workers as they start
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            return [s for part in ex.map(_cast_part, [cfg] * workers, parts) for s in part]
    except BrokenProcessPool:
        raise RuntimeError(
            "simulate: a worker process ended before casting its frames; with workers > 1 "
            "the workers are spawned and import the calling script, so call it under `if "
            "__name__ == '__main__':` (or pass workers=1)") from None
    finally:
        for v in unset:
            os.environ.pop(v, None)


def _simulate(cfg: SimConfig, workers: int = 1) -> SimResult:
    world = _world(cfg)
    sensor, traffic, weather, _, path, scene = world
    workers = min(workers, cfg.frames)
    scans = _cast_parallel(cfg, workers) if workers > 1 else \
        _cast(cfg, world, range(cfg.frames))
    stamps = np.arange(cfg.frames) / cfg.hz
    poses = path.poses(stamps, sensor.height, sensor.pitch)
    poses = np.linalg.inv(poses[0]) @ poses
    dist = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * cfg.hz
    info = {"scene": cfg.scene, "sensor": cfg.sensor, "beams": sensor.beams,
            "columns": sensor.columns, "mount_height": round(sensor.height, 3),
            "mount_pitch_deg": round(math.degrees(sensor.pitch), 3),
            "traffic": round(traffic, 3), "weather": round(weather, 3),
            "motion_compensated": bool(cfg.motion_compensated), "metres": round(dist, 1),
            "max_speed": round(float(speed.max()), 2), "min_speed": round(float(speed.min()), 2),
            "objects": {"boxes": len(scene.static.yaw), "cylinders": len(scene.cylinders),
                        "volumes": len(scene.volumes), "movers": len(scene.movers)}}
    return SimResult(scans, poses, stamps, info)


def write_kitti_layout(root, seq: str, scans, poses, stamps) -> Path:
    """Write ``root/sequences/<seq>/{velodyne/*.bin, calib.txt, times.txt}`` and
    ``root/poses/<seq>.txt`` (cam0 frame, via Tr). Returns the sequence folder."""
    return legacy.write_kitti_layout(root, seq, scans, poses, stamps)


def simulate(out, seq: str = "00", frames: int = 200, seed: int = 0, scene: str = "urban",
             workers: int = 1, **options) -> Path:
    """Simulate a sequence and write it in the KITTI odometry layout under ``out``; returns
    the sequence folder. ``options`` are further :class:`SimConfig` fields; ``workers``:
    processes casting the frames (:func:`simulate_sequence`)."""
    cfg = SimConfig(frames=frames, seed=seed, scene=scene, **options)
    return write_kitti_layout(out, seq, *simulate_sequence(cfg, workers))
