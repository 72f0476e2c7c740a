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

    def pairs(self, xy, radius, z0, z1):
        """The (ray, object) pairs worth testing for M objects of horizontal radius
        ``radius`` (M,) around ``xy`` (M, 2), spanning heights ``z0..z1`` (M,): the rays of
        the columns and beams that can see each object and that have not hit anything
        nearer than it can be. Returns flat ray indices (P,) and object indices (P,)."""
        dx, dy = xy[:, 0] - self.centre[0], xy[:, 1] - self.centre[1]
        dist = np.hypot(dx, dy)
        reach = radius + self.pad_dist + 0.3
        width = 2.0 * math.pi / self.columns
        around = dist <= reach
        with np.errstate(invalid="ignore", divide="ignore"):
            half = np.arcsin(np.minimum(1.0, reach / np.maximum(dist, 1e-9))) + self.pad_angle
        bearing = np.arctan2(dy, dx) - self.yaw
        c_mid = (math.pi - bearing) / width - 0.5          # column c looks at pi - (c+.5) w
        c0 = np.floor(c_mid - half / width).astype(np.int64)
        ncols = np.ceil(c_mid + half / width).astype(np.int64) - c0 + 1
        around |= ncols >= self.columns
        c0 = np.where(around, 0, c0)
        ncols = np.where(around, self.columns, ncols)
        near = np.where(around, 0.05, dist - reach)
        far = dist + reach
        dz0, dz1 = z0 - self.centre[2], z1 - self.centre[2]
        lo = np.minimum(np.arctan2(dz0, near), np.arctan2(dz0, far)) - self.pad_angle
        hi = np.maximum(np.arctan2(dz1, near), np.arctan2(dz1, far)) + self.pad_angle
        a = np.searchsorted(self._el_sorted, -hi, "left")
        nrows = np.searchsorted(self._el_sorted, -lo, "right") - a
        n = np.where(dist - reach <= self.max_range, nrows * ncols, 0)
        obj = np.repeat(np.arange(len(xy)), n)
        local = np.arange(len(obj)) - np.repeat(np.cumsum(n) - n, n)
        nc = ncols[obj]
        row = self._order[a[obj] + local // nc]
        ray = row * self.columns + (c0[obj] + local % nc) % self.columns
        keep = self.best[ray] > near[obj] - 0.05           # occluded by what was hit so far
        return ray[keep], obj[keep]

    def near_first(self, xy, chunk: int = 48):
        """Objects at ``xy`` (M, >=2) in chunks by horizontal distance from the sweep's
        centre: casting the near ones first lets them occlude the far ones."""
        order = np.argsort(np.hypot(xy[:, 0] - self.centre[0], xy[:, 1] - self.centre[1]),
                           kind="stable")
        return [order[i:i + chunk] for i in range(0, len(order), chunk)]

    def offer_nearest(self, ray, t, cos, refl):
        """Offer hits of which several may fall on one ray: the nearest of each ray."""
        if not len(ray):
            return
        order = np.lexsort((t, ray))
        ray, t, cos, refl = ray[order], t[order], cos[order], refl[order]
        first = np.r_[True, ray[1:] != ray[:-1]]
        self.offer(ray[first], t[first], cos[first], refl[first])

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


def _to_local(vec, yaw):
    """World vectors (P, 3) into the frames of objects turned by ``yaw`` (P,) about z."""
    ca, sa = np.cos(yaw), np.sin(yaw)
    return np.stack([ca * vec[:, 0] + sa * vec[:, 1], -sa * vec[:, 0] + ca * vec[:, 1],
                     vec[:, 2]], -1)


def cast_boxes(sweep: Sweep, boxes: Boxes, rng: np.random.Generator):
    speed = np.linalg.norm(boxes.velocity, axis=1)
    radius = np.hypot(boxes.half[:, 0], boxes.half[:, 1]) + 0.06 * speed
    for ks in sweep.near_first(boxes.centre):
        c, h = boxes.centre[ks], boxes.half[ks]
        ray, k = sweep.pairs(c[:, :2], radius[ks], c[:, 2] - h[:, 2], c[:, 2] + h[:, 2])
        if not len(ray):
            continue
        col = ray % sweep.columns
        org = sweep.origin[col] - c[k] - sweep.time[col][:, None] * boxes.velocity[ks][k]
        yaw = boxes.yaw[ks][k]
        o = _to_local(org, yaw)
        d = _to_local(sweep.flat[ray], yaw)
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)     # no 0/0: rays parallel to a face
        inv = 1.0 / d
        hk = h[k]
        t1, t2 = (-hk - o) * inv, (hk - o) * inv
        near = np.minimum(t1, t2)
        tmin = near.max(1)
        hit = (tmin <= np.maximum(t1, t2).min(1)) & (tmin > 0) & (tmin < sweep.best[ray])
        if not hit.any():
            continue
        ray, k, tmin, d, o, near, hk = ray[hit], k[hit], tmin[hit], d[hit], o[hit], \
            near[hit], hk[hit]
        axis = near.argmax(1)
        cos = np.abs(d[np.arange(len(ray)), axis])
        refl = boxes.refl[ks][k]
        fac = boxes.facade[ks][k]
        tmin, refl = _windows(rng, fac, o, d, tmin, cos, refl, axis, hk)
        sweep.offer_nearest(ray, tmin, cos, refl)


def _windows(rng, fac, o, d, t, cos, refl, axis, h):
    """Hits (P,) on facades (``fac[:, 0] > 0``) whose side face is hit inside a window:
    some rays see into the room (a return a few metres deeper), some are lost (glass
    reflecting away), the rest return from the glass or frame set back in its reveal.
    Returns the new ``(t, refl)``."""
    floor_h, ww, wh, pitch, sill, mix = (fac[:, j] for j in range(6))
    fac_hit = (floor_h > 0) & (axis < 2)
    if not fac_hit.any():
        return t, refl
    floor_h = np.where(fac_hit, floor_h, 1.0)
    pitch = np.where(fac_hit, pitch, 1.0)
    p = o + t[:, None] * d
    u = np.where(axis == 0, p[:, 1], p[:, 0])        # along the face
    zf = p[:, 2] + h[:, 2]                            # height above the box's bottom
    in_floor = np.mod(zf, floor_h)
    cell = np.mod(u + 0.5 * pitch, pitch) - 0.5 * pitch
    win = fac_hit & (zf > floor_h * 0.6) & (in_floor > sill) & (in_floor < sill + wh) & \
        (np.abs(cell) < ww / 2)
    if not win.any():
        return t, refl
    draw = np.full(len(t), 2.0)
    draw[win] = rng.random(int(win.sum()))
    into = win & (draw < 0.45 * mix)
    lost = win & (draw >= 0.45 * mix) & (draw < 0.8 * mix)
    glass = win & ~into & ~lost
    t = t.copy()
    t[into] += rng.uniform(0.5, 6.0, int(into.sum()))
    t[glass] += 0.15 / np.maximum(cos[glass], 0.2)
    t[lost] = np.inf
    return t, np.where(into, 0.25, np.where(glass, 0.08, refl))


def cast_cylinders(sweep: Sweep, cyl: np.ndarray):
    """Vertical cylinders: rows of ``x y z0 z1 radius reflectance``."""
    for ks in sweep.near_first(cyl):
        cy = cyl[ks]
        ray, k = sweep.pairs(cy[:, :2], cy[:, 4], cy[:, 2], cy[:, 3])
        if not len(ray):
            continue
        x, y, z0, z1, rad, r = (cy[k, j] for j in range(6))
        d = sweep.flat[ray]
        org = sweep.origin[ray % sweep.columns]
        ox, oy = org[:, 0] - x, org[:, 1] - y
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (d[:, 0] * ox + d[:, 1] * oy)
        cc = ox * ox + oy * oy - rad * rad
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            tc = (-b - np.sqrt(disc)) / (2 * a)
        z = org[:, 2] + tc * d[:, 2]
        ok = (disc > 0) & (tc > 0) & (z >= z0) & (z <= z1) & (tc < sweep.best[ray])
        if not ok.any():
            continue
        ray, tc, d, ox, oy, rad, r = ray[ok], tc[ok], d[ok], ox[ok], oy[ok], rad[ok], r[ok]
        nx, ny = (ox + tc * d[:, 0]) / rad, (oy + tc * d[:, 1]) / rad
        sweep.offer_nearest(ray, tc, np.abs(nx * d[:, 0] + ny * d[:, 1]), r)


def cast_volumes(sweep: Sweep, vol: np.ndarray, rng: np.random.Generator):
    """Foliage: rows of ``cx cy cz rx ry rz yaw reflectance free_path``."""
    for ks in sweep.near_first(vol):
        v = vol[ks]
        ray, k = sweep.pairs(v[:, :2], np.maximum(v[:, 3], v[:, 4]), v[:, 2] - v[:, 5],
                             v[:, 2] + v[:, 5])
        if not len(ray):
            continue
        v = v[k]
        scale = v[:, 3:6]
        org = sweep.origin[ray % sweep.columns] - v[:, :3]
        o = _to_local(org, v[:, 6]) / scale
        d = _to_local(sweep.flat[ray], v[:, 6]) / scale
        a = np.sum(d * d, 1)
        b = np.sum(o * d, 1)
        disc = b * b - a * (np.sum(o * o, 1) - 1.0)
        ok = disc > 0
        if not ok.any():
            continue
        ray, v, a, b, disc = ray[ok], v[ok], a[ok], b[ok], disc[ok]
        sq = np.sqrt(disc)
        t_in = np.maximum((-b - sq) / a, 0.0)
        t_out = (-b + sq) / a
        t = t_in + rng.exponential(1.0, len(ray)) * v[:, 8]
        ok = (t < t_out) & (t_out > 0) & (t < sweep.best[ray])
        if ok.any():
            n = int(ok.sum())
            sweep.offer_nearest(ray[ok], t[ok], rng.uniform(0.2, 1.0, n),
                                v[ok, 7] * rng.uniform(0.7, 1.2, n))
