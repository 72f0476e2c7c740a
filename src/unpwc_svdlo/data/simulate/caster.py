"""Analytic ray casting of one sweep against a scene's primitives.

Primitives (world frame, z up): oriented boxes (yaw about z; facades among them carry a
window grid), vertical cylinders, and ellipsoid volumes of foliage that a ray enters and is
returned from after an exponentially distributed free path (a noisy volume, as leaves are,
not a hard shell). Moving boxes carry a velocity and are moved to each ray's firing time.
Every ray has its own origin (the sensor moves during the sweep). Each primitive is tested
only against the columns and beams that can see it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Boxes:
    """Oriented boxes: centre (M, 3), half extents (M, 3), yaw (M,), reflectance (M,),
    velocity (M, 3) m/s, and facade parameters (M, 6): floor height, window width, window
    height, window pitch, sill height, window behaviour draw (0: no windows)."""
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    refl: np.ndarray
    velocity: np.ndarray
    facade: np.ndarray

    @staticmethod
    def empty() -> "Boxes":
        z = np.zeros((0, 3))
        return Boxes(z, z, np.zeros(0), np.zeros(0), z, np.zeros((0, 6)))

    @staticmethod
    def concat(parts) -> "Boxes":
        parts = [p for p in parts if len(p.yaw)]
        if not parts:
            return Boxes.empty()
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                       ("centre", "half", "yaw", "refl", "velocity", "facade")))


@dataclass
class Sweep:
    """The rays of one sweep: per column origin (C, 3), firing time (C,) in seconds from the
    frame's time, directions (B, C, 3) in the world; beam elevations (B,) in the sensor."""
    origin: np.ndarray
    time: np.ndarray
    dirs: np.ndarray
    elevation: np.ndarray
    centre: np.ndarray        # mid-sweep origin (3,)
    yaw: float                # mid-sweep heading
    pad_angle: float          # rad of slack for tilt, turning and calibration
    pad_dist: float           # m the origin moves within the sweep (half of it)
    max_range: float

    def __post_init__(self):
        b, c = self.dirs.shape[:2]
        self.beams, self.columns = b, c
        self.flat = self.dirs.reshape(-1, 3)
        self.best = np.full(b * c, np.inf)
        self.cos = np.zeros(b * c)
        self.refl = np.zeros(b * c)
        self._order = np.argsort(-self.elevation, kind="stable")
        self._el_sorted = -self.elevation[self._order]

    def rays_towards(self, xy, radius, z0, z1):
        """Flat indices of the rays that can reach an object of horizontal radius ``radius``
        around ``xy`` spanning heights ``z0..z1`` (None: too far)."""
        dx, dy = xy[0] - self.centre[0], xy[1] - self.centre[1]
        dist = math.hypot(dx, dy)
        reach = radius + self.pad_dist + 0.3
        if dist - reach > self.max_range:
            return None
        if dist <= reach:
            cols = np.arange(self.columns)
            near = 0.05
        else:
            half = math.asin(min(1.0, reach / dist)) + self.pad_angle
            bearing = math.atan2(dy, dx) - self.yaw
            width = 2.0 * math.pi / self.columns
            # column c looks at azimuth pi - (c + 0.5) width
            c_mid = (math.pi - bearing) / width - 0.5
            span = half / width
            cols = np.arange(math.floor(c_mid - span), math.ceil(c_mid + span) + 1) % self.columns
            near = dist - reach
        far = dist + reach
        dz0, dz1 = z0 - self.centre[2], z1 - self.centre[2]
        lo = min(math.atan2(dz0, near), math.atan2(dz0, far)) - self.pad_angle
        hi = max(math.atan2(dz1, near), math.atan2(dz1, far)) + self.pad_angle
        a = np.searchsorted(self._el_sorted, -hi, "left")
        b = np.searchsorted(self._el_sorted, -lo, "right")
        rows = self._order[a:b]
        if len(rows) == 0 or len(cols) == 0:
            return None
        return (rows[:, None] * self.columns + cols[None, :]).reshape(-1)

    def offer(self, idx, t, cos, refl):
        hit = t < self.best[idx]
        j = idx[hit]
        self.best[j] = t[hit]
        self.cos[j] = np.asarray(cos)[hit] if np.ndim(cos) else cos
        self.refl[j] = np.asarray(refl)[hit] if np.ndim(refl) else refl

    def ray_origin(self, idx):
        return self.origin[idx % self.columns]

    def ray_time(self, idx):
        return self.time[idx % self.columns]


def cast_boxes(sweep: Sweep, boxes: Boxes, rng: np.random.Generator):
    for k in range(len(boxes.yaw)):
        c, h, yaw = boxes.centre[k], boxes.half[k], boxes.yaw[k]
        v = boxes.velocity[k]
        rad = math.hypot(h[0], h[1]) + 0.06 * float(np.linalg.norm(v))
        idx = sweep.rays_towards(c, rad, c[2] - h[2], c[2] + h[2])
        if idx is None:
            continue
        ca, sa = math.cos(yaw), math.sin(yaw)
        rot = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])   # world -> box
        org = sweep.ray_origin(idx) - c
        if v.any():
            org = org - sweep.ray_time(idx)[:, None] * v
        o = org @ rot.T
        d = sweep.flat[idx] @ rot.T
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)     # no 0/0: rays parallel to a face
        inv = 1.0 / d
        t1, t2 = (-h - o) * inv, (h - o) * inv
        near = np.minimum(t1, t2)
        tmin = near.max(1)
        tmax = np.maximum(t1, t2).min(1)
        hit = (tmin <= tmax) & (tmin > 0) & (tmin < sweep.best[idx])
        if not hit.any():
            continue
        idx, tmin, d, o, near = idx[hit], tmin[hit], d[hit], o[hit], near[hit]
        axis = near.argmax(1)
        cos = np.abs(d[np.arange(len(idx)), axis])
        refl = np.full(len(idx), boxes.refl[k])
        fac = boxes.facade[k]
        if fac[0] > 0:
            tmin, cos, refl = _windows(rng, fac, o, d, tmin, cos, refl, axis, h)
        sweep.offer(idx, tmin, cos, refl)


def _windows(rng, fac, o, d, t, cos, refl, axis, h):
    """Rays that hit a facade's side inside a window: some see into the room (a return a
    few metres deeper), some are lost (glass reflecting away), the rest return from the
    glass or frame set back in its reveal."""
    floor_h, ww, wh, pitch, sill, mix = fac
    p = o + t[:, None] * d
    side = axis < 2
    u = np.where(axis == 0, p[:, 1], p[:, 0])        # along the face
    zf = p[:, 2] + h[2]                               # height above the box's bottom
    in_floor = np.mod(zf, floor_h)
    cell = np.mod(u + 0.5 * pitch, pitch) - 0.5 * pitch
    win = side & (zf > floor_h * 0.6) & (in_floor > sill) & (in_floor < sill + wh) & \
        (np.abs(cell) < ww / 2)
    if not win.any():
        return t, cos, refl
    draw = rng.random(len(t))
    into = win & (draw < 0.45 * mix)
    lost = win & (draw >= 0.45 * mix) & (draw < 0.8 * mix)
    glass = win & ~into & ~lost
    t = t.copy()
    t[into] += rng.uniform(0.5, 6.0, int(into.sum()))
    t[glass] += 0.15 / np.maximum(cos[glass], 0.2)
    t[lost] = np.inf
    refl = np.where(into, 0.25, np.where(glass, 0.08, refl))
    return t, cos, refl


def cast_cylinders(sweep: Sweep, cyl: np.ndarray):
    """Vertical cylinders: rows of ``x y z0 z1 radius reflectance``."""
    for x, y, z0, z1, rad, r in cyl:
        idx = sweep.rays_towards((x, y), rad, z0, z1)
        if idx is None:
            continue
        d = sweep.flat[idx]
        org = sweep.ray_origin(idx)
        ox, oy = org[:, 0] - x, org[:, 1] - y
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (d[:, 0] * ox + d[:, 1] * oy)
        cc = ox * ox + oy * oy - rad * rad
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            tc = (-b - np.sqrt(disc)) / (2 * a)
        z = org[:, 2] + tc * d[:, 2]
        ok = (disc > 0) & (tc > 0) & (z >= z0) & (z <= z1)
        if not ok.any():
            continue
        idx, tc, d, ox, oy = idx[ok], tc[ok], d[ok], ox[ok], oy[ok]
        nx, ny = (ox + tc * d[:, 0]) / rad, (oy + tc * d[:, 1]) / rad
        sweep.offer(idx, tc, np.abs(nx * d[:, 0] + ny * d[:, 1]), r)


def cast_volumes(sweep: Sweep, vol: np.ndarray, rng: np.random.Generator):
    """Foliage: rows of ``cx cy cz rx ry rz yaw reflectance free_path``."""
    for cx, cy, cz, rx, ry, rz, yaw, r, mfp in vol:
        idx = sweep.rays_towards((cx, cy), max(rx, ry), cz - rz, cz + rz)
        if idx is None:
            continue
        ca, sa = math.cos(yaw), math.sin(yaw)
        scale = np.array([rx, ry, rz])
        org = sweep.ray_origin(idx) - np.array([cx, cy, cz])
        rot = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])
        o = (org @ rot.T) / scale
        d = (sweep.flat[idx] @ rot.T) / scale
        a = np.sum(d * d, 1)
        b = np.sum(o * d, 1)
        disc = b * b - a * (np.sum(o * o, 1) - 1.0)
        ok = disc > 0
        if not ok.any():
            continue
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t_in = np.maximum((-b - sq) / a, 0.0)
        t_out = (-b + sq) / a
        t = t_in + rng.exponential(mfp, len(idx))
        ok &= (t < t_out) & (t_out > 0)
        if ok.any():
            sweep.offer(idx[ok], t[ok], rng.uniform(0.2, 1.0, int(ok.sum())),
                        r * rng.uniform(0.7, 1.2, int(ok.sum())))
