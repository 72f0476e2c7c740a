"""A lidar simulator: the library's built-in default data.

Procedural driving scenes are ray cast analytically with numpy (no mesh, no external ray
caster): the primitives a street needs have closed-form ray intersections (a ground plane
with a gentle slope, oriented boxes for facades, parked and moving cars, fences and tunnel
walls, vertical cylinders for poles and trunks, spheres for tree crowns), and a vectorised
slab test over a few dozen primitives per frame is fast on a CPU. Open3D's RaycastingScene
would also do, but it is an optional, heavy dependency and its wheel does not import on
every machine; the analytic caster keeps the default data dependency-free and exactly
reproducible.

The sensor is HDL-64E-like: 64 beams from +2 deg to -24.9 deg, `azimuth_steps` columns,
120 m range, centimetre range noise, a few percent dropout, reflectance by material. The
vehicle drives a smooth path at 5-15 m/s with turns, at 10 Hz, the sensor 1.73 m above the
ground, pitching and rolling with the terrain. Output: the KITTI odometry layout, so that
simulated and real data go through the same readers.

Frames: world = the lidar frame of frame 0. ``poses`` are lidar-frame poses (frame i ->
frame 0); the KITTI pose file holds them in the cam0 frame via ``Tr`` as KITTI does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.poses import lidar_to_cam, write_kitti_poses

# KITTI's velo -> cam0 rotation (x forward, y left, z up -> x right, y down, z forward) with a
# realistic lever arm (sequence 00's calibration rounded).
TR_VELO_TO_CAM = np.array([
    [0.000427, -0.999967, -0.008084, -0.011985],
    [-0.007211, 0.008081, -0.999941, -0.054040],
    [0.999974, 0.000486, -0.007206, -0.292197],
    [0.0, 0.0, 0.0, 1.0]])

SCENES = ("street", "tunnel")


@dataclass
class SimConfig:
    frames: int = 200
    seed: int = 0
    scene: str = "street"
    azimuth_steps: int = 2000
    max_range: float = 120.0
    range_noise: float = 0.01      # m, one sigma
    dropout: float = 0.03          # fraction of returns lost
    sensor_height: float = 1.73
    moving_vehicles: bool = True
    hz: float = 10.0


@dataclass
class Boxes:
    """Oriented boxes: centre (M, 3), half extents (M, 3), yaw (M,), reflectance (M,)."""
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    refl: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) m/s


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def beam_directions(azimuth_steps: int) -> np.ndarray:
    """(64 * azimuth_steps, 3) unit ray directions in the sensor frame, beam-major."""
    elev = np.deg2rad(np.linspace(2.0, -24.9, 64))
    azim = np.linspace(-math.pi, math.pi, azimuth_steps, endpoint=False)
    el, az = np.meshgrid(elev, azim, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                    -1).reshape(-1, 3)


def make_trajectory(cfg: SimConfig, rng: np.random.Generator, slope: np.ndarray):
    """Smooth drive: (K, 4, 4) sensor poses in the world, and the path's (K, 2) xy."""
    dt = 1.0 / cfg.hz
    k = cfg.frames
    if cfg.scene == "tunnel":
        speed = np.full(k, rng.uniform(8.0, 12.0))
        yaw_rate = np.zeros(k)
    else:
        # Speed wanders in [5, 15] m/s; turns are smooth bumps of yaw rate.
        speed = np.clip(10.0 + np.cumsum(rng.normal(0, 0.15, k)), 5.0, 15.0)
        yaw_rate = np.zeros(k)
        t = 0
        while t < k:
            t += int(rng.integers(30, 80))
            dur = int(rng.integers(15, 40))
            amp = rng.choice([-1, 1]) * rng.uniform(0.15, 0.35)   # rad/s
            idx = np.arange(t, min(k, t + dur))
            yaw_rate[idx] = amp * np.sin(np.pi * (idx - t) / dur)
            t += dur
    yaw = np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * dt)])
    xy = np.zeros((k, 2))
    for i in range(1, k):
        xy[i] = xy[i - 1] + speed[i - 1] * dt * np.array([math.cos(yaw[i - 1]),
                                                          math.sin(yaw[i - 1])])
    # Terrain: z on the sloped plane, the vehicle pitched and rolled with it.
    poses = np.tile(np.eye(4), (k, 1, 1))
    for i in range(k):
        r_yaw = _rot_z(yaw[i])
        forward, left = r_yaw[:, 0], r_yaw[:, 1]
        pitch = -math.atan(slope[0] * forward[0] + slope[1] * forward[1])
        roll = math.atan(slope[0] * left[0] + slope[1] * left[1])
        poses[i, :3, :3] = r_yaw @ _rot_y(pitch) @ _rot_x(roll)
        ground = slope[0] * xy[i, 0] + slope[1] * xy[i, 1]
        poses[i, :3, 3] = [xy[i, 0], xy[i, 1], ground + cfg.sensor_height]
    # World = the sensor frame of frame 0.
    world = np.linalg.inv(poses[0])
    return world @ poses, world, xy


def make_scene(cfg: SimConfig, rng: np.random.Generator, world: np.ndarray, xy: np.ndarray,
               slope: np.ndarray):
    """Primitives along the path, in the world (frame-0 sensor) frame."""
    boxes, cyl, sph = [], [], []   # box: cx cy cz hx hy hz yaw refl vx vy vz

    def ground_z(x, y):
        return slope[0] * x + slope[1] * y

    def add_box(x, y, z0, hx, hy, hz, yaw, refl, vel=(0.0, 0.0, 0.0)):
        boxes.append([x, y, z0 + hz, hx, hy, hz, yaw, refl, *vel])

    path_yaw = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    step = 5 if cfg.scene == "tunnel" else 6
    for i in range(0, len(xy), step):
        px, py, a = xy[i, 0], xy[i, 1], path_yaw[i]
        left = np.array([-math.sin(a), math.cos(a)])
        fwd = np.array([math.cos(a), math.sin(a)])
        if cfg.scene == "tunnel":
            for side in (-1, 1):   # smooth walls and ceiling: geometry is weak along the tube
                c = np.array([px, py]) + side * 5.5 * left
                add_box(c[0], c[1], ground_z(*c) - 0.5, 3.5, 0.3, 3.5, a, 0.3)
            add_box(px, py, ground_z(px, py) + 6.0, 3.5, 6.0, 0.3, a, 0.3)
            continue
        for side in (-1, 1):
            setback = rng.uniform(8.0, 20.0)
            c = np.array([px, py]) + side * setback * left
            add_box(c[0], c[1], ground_z(*c) - 0.5, rng.uniform(4.0, 9.0), rng.uniform(2.0, 6.0),
                    rng.uniform(4.0, 12.0), a + rng.normal(0, 0.05), rng.uniform(0.1, 0.5))
            if rng.random() < 0.5:   # parked car
                c = np.array([px, py]) + side * rng.uniform(3.5, 4.5) * left + \
                    rng.uniform(-3, 3) * fwd
                add_box(c[0], c[1], ground_z(*c), 2.2, 0.9, 0.75, a + rng.normal(0, 0.1),
                        rng.uniform(0.3, 0.9))
            if rng.random() < 0.4:   # pole
                c = np.array([px, py]) + side * rng.uniform(5.0, 7.0) * left
                cyl.append([c[0], c[1], ground_z(*c), ground_z(*c) + rng.uniform(3, 8),
                            rng.uniform(0.08, 0.2), 0.6])
            if rng.random() < 0.4:   # tree: trunk and crown
                c = np.array([px, py]) + side * rng.uniform(6.0, 8.0) * left
                h = rng.uniform(2.0, 4.0)
                cyl.append([c[0], c[1], ground_z(*c), ground_z(*c) + h, 0.25, 0.4])
                sph.append([c[0], c[1], ground_z(*c) + h + 1.5, rng.uniform(1.2, 2.5), 0.2])
            if rng.random() < 0.2:   # fence segment
                c = np.array([px, py]) + side * rng.uniform(6.5, 7.5) * left
                add_box(c[0], c[1], ground_z(*c), 3.0, 0.05, 0.6, a, 0.5)
        if cfg.moving_vehicles and rng.random() < 0.08:   # oncoming vehicle in the other lane
            c = np.array([px, py]) - 3.5 * left
            v = -rng.uniform(5, 12) * fwd
            add_box(c[0], c[1], ground_z(*c), 2.3, 0.95, 0.8, a, 0.8, (v[0], v[1], 0.0))
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 11)
    # Into the world frame (frame-0 sensor): boxes keep a vertical axis (up to the small
    # frame-0 tilt, which we fold into their position only).
    rw, tw = world[:3, :3], world[:3, 3]
    yaw0 = math.atan2(rw[1, 0], rw[0, 0])
    b[:, :3] = b[:, :3] @ rw.T + tw
    b[:, 6] += yaw0
    b[:, 8:11] = b[:, 8:11] @ rw.T
    scene = {"boxes": Boxes(b[:, :3], b[:, 3:6], b[:, 6], b[:, 7], b[:, 8:11])}
    c = np.asarray(cyl, dtype=np.float64).reshape(-1, 6)
    base = np.c_[c[:, 0], c[:, 1], c[:, 2]] @ rw.T + tw
    top = np.c_[c[:, 0], c[:, 1], c[:, 3]] @ rw.T + tw
    scene["cylinders"] = np.c_[base, top[:, 2], c[:, 4], c[:, 5]]   # x y z0 z1 r refl
    s = np.asarray(sph, dtype=np.float64).reshape(-1, 5)
    scene["spheres"] = np.c_[s[:, :3] @ rw.T + tw, s[:, 3], s[:, 4]]
    # Ground plane n . x = d in the world frame.
    n = rw @ np.array([-slope[0], -slope[1], 1.0])
    scene["ground"] = (n / np.linalg.norm(n), (n / np.linalg.norm(n)) @ tw)
    return scene


def _columns_towards(origin, centre_xy, radius, yaw, steps):
    """Indices of the azimuth columns whose rays can reach a vertical object of horizontal
    radius ``radius`` around ``centre_xy`` (None: every column). The sensor's small pitch and
    roll are covered by a 3 degree margin."""
    dx, dy = centre_xy[0] - origin[0], centre_xy[1] - origin[1]
    dist = math.hypot(dx, dy)
    if dist <= radius + 0.5:
        return None
    half = math.asin(min(1.0, radius / dist)) + math.radians(3.0)
    if half >= math.pi:
        return None
    bearing = math.atan2(dy, dx) - yaw
    width = 2.0 * math.pi / steps
    c0 = math.floor((bearing - half + math.pi) / width)
    c1 = math.ceil((bearing + half + math.pi) / width)
    return np.arange(c0, c1 + 1) % steps


class _Rays:
    """The frame's rays, beam-major (64 x steps), with their best hit so far."""

    def __init__(self, origin, dirs, steps, yaw):
        self.origin, self.dirs, self.steps, self.yaw = origin, dirs, steps, yaw
        self.best = np.full(len(dirs), np.inf)
        self.refl = np.zeros(len(dirs))
        self._beams = np.arange(len(dirs) // steps)[:, None] * steps

    def towards(self, centre_xy, radius):
        cols = _columns_towards(self.origin, centre_xy, radius, self.yaw, self.steps)
        if cols is None:
            return np.arange(len(self.dirs))
        return (self._beams + cols[None, :]).reshape(-1)

    def offer(self, idx, t, refl):
        hit = t < self.best[idx]
        self.best[idx[hit]] = t[hit]
        self.refl[idx[hit]] = refl


def _cast(rays: _Rays, scene, t_now, max_range):
    """Nearest hit distance and reflectance of every ray (inf where nothing is hit)."""
    origin, dirs = rays.origin, rays.dirs
    gn, gd = scene["ground"]
    denom = dirs @ gn
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (gd - origin @ gn) / denom
    tg = np.where((denom < -1e-6) & (tg > 0), tg, np.inf)
    rays.offer(np.arange(len(dirs)), tg, 0.15)
    bx = scene["boxes"]
    centre = bx.centre + bx.velocity * t_now
    reach = np.linalg.norm(bx.half[:, :2], axis=1)
    near = np.linalg.norm(centre[:, :2] - origin[:2], axis=1) < max_range + reach
    for c, h, yaw, r, rad in zip(centre[near], bx.half[near], bx.yaw[near], bx.refl[near],
                                 reach[near]):
        idx = rays.towards(c[:2], rad)
        ca, sa = math.cos(yaw), math.sin(yaw)
        rot = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])   # world -> box
        o = rot @ (origin - c)
        d = dirs[idx] @ rot.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-h - o) / d, (h - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        rays.offer(idx, np.where((tmin <= tmax) & (tmin > 0), tmin, np.inf), r)
    for x, y, z0, z1, rad, r in scene["cylinders"]:
        if math.hypot(x - origin[0], y - origin[1]) > max_range + rad:
            continue
        idx = rays.towards((x, y), rad)
        d = dirs[idx]
        ox, oy = origin[0] - x, origin[1] - y
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (d[:, 0] * ox + d[:, 1] * oy)
        cc = ox * ox + oy * oy - rad * rad
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            tc = (-b - np.sqrt(disc)) / (2 * a)
        z = origin[2] + tc * d[:, 2]
        rays.offer(idx, np.where((disc > 0) & (tc > 0) & (z >= z0) & (z <= z1), tc, np.inf), r)
    for x, y, z, rad, r in scene["spheres"]:
        oc = origin - np.array([x, y, z])
        if np.linalg.norm(oc) > max_range + rad:
            continue
        idx = rays.towards((x, y), rad)
        b = dirs[idx] @ oc
        disc = b * b - (oc @ oc - rad * rad)
        with np.errstate(invalid="ignore"):
            ts = -b - np.sqrt(disc)
        rays.offer(idx, np.where((disc > 0) & (ts > 0), ts, np.inf), r)
    return rays.best, rays.refl


def simulate_sequence(cfg: SimConfig):
    """Simulate a sequence in memory.

    Returns ``(scans, poses, timestamps)``: a list of (N_i, 4) float32 scans (x, y, z,
    reflectance, in each frame's lidar frame), (K, 4, 4) lidar-frame poses (frame i ->
    frame 0), and (K,) timestamps in seconds. Deterministic in ``cfg`` (seeded).
    """
    if cfg.scene not in SCENES:
        raise ValueError(f"simulate: scene must be one of {SCENES}, got {cfg.scene!r}")
    if cfg.frames < 2:
        raise ValueError(f"simulate: frames must be >= 2, got {cfg.frames}")
    rng = np.random.default_rng(cfg.seed)
    slope = rng.normal(0, 0.015, 2) if cfg.scene == "street" else np.zeros(2)
    poses, world, xy = make_trajectory(cfg, rng, slope)
    scene = make_scene(cfg, rng, world, xy, slope)
    dirs_sensor = beam_directions(cfg.azimuth_steps)
    scans, stamps = [], np.arange(cfg.frames) / cfg.hz
    for i, pose in enumerate(poses):
        dirs = dirs_sensor @ pose[:3, :3].T
        yaw = math.atan2(pose[1, 0], pose[0, 0])
        rays = _Rays(pose[:3, 3], dirs, cfg.azimuth_steps, yaw)
        dist, refl = _cast(rays, scene, stamps[i], cfg.max_range)
        keep = np.isfinite(dist) & (dist < cfg.max_range) & \
            (rng.random(len(dist)) >= cfg.dropout)
        r = dist[keep] + rng.normal(0, cfg.range_noise, int(keep.sum()))
        pts = dirs_sensor[keep] * r[:, None]
        refl_k = np.clip(refl[keep] + rng.normal(0, 0.03, int(keep.sum())), 0, 1)
        scans.append(np.c_[pts, refl_k].astype(np.float32))
    return scans, poses, stamps


def write_kitti_layout(root, seq: str, scans, poses, stamps) -> Path:
    """Write ``root/sequences/<seq>/{velodyne/*.bin, calib.txt, times.txt}`` and
    ``root/poses/<seq>.txt`` (cam0 frame, via Tr). Returns the sequence folder."""
    root = Path(root)
    folder = root / "sequences" / seq
    velo = folder / "velodyne"
    velo.mkdir(parents=True, exist_ok=True)
    for i, scan in enumerate(scans):
        tmp = velo / f"{i:06d}.bin.tmp"
        np.ascontiguousarray(scan, dtype=np.float32).tofile(tmp)
        tmp.replace(velo / f"{i:06d}.bin")
    p = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0],
                  [0.0, 0.0, 1.0, 0.0]]).reshape(-1)
    calib = "".join(f"P{j}: " + " ".join(f"{v:.12e}" for v in p) + "\n" for j in range(4))
    calib += "Tr: " + " ".join(f"{v:.12e}" for v in TR_VELO_TO_CAM[:3].reshape(-1)) + "\n"
    (folder / "calib.txt").write_text(calib)
    (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in stamps))
    write_kitti_poses(root / "poses" / f"{seq}.txt", lidar_to_cam(poses, TR_VELO_TO_CAM))
    return folder


def simulate(out, seq: str = "00", frames: int = 200, seed: int = 0, scene: str = "street",
             **options) -> Path:
    """Simulate a sequence and write it in the KITTI odometry layout under ``out``; returns
    the sequence folder. ``options`` are further :class:`SimConfig` fields."""
    cfg = SimConfig(frames=frames, seed=seed, scene=scene, **options)
    return write_kitti_layout(out, seq, *simulate_sequence(cfg))
