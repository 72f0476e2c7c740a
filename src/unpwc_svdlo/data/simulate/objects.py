"""Things that stand in a scene, as primitives the caster knows: cars of several shapes,
buildings with windows, poles, signs, bollards, trees and bushes as foliage volumes,
hedges, fences, rails and barriers, pedestrians and cyclists. A :class:`SceneBuilder`
collects them along the road, keeps them off the roadway, and gives the boxes of the
moving ones at any time."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from unpwc_svdlo.data.simulate.caster import Boxes
from unpwc_svdlo.data.simulate.road import Centreline, Ground

# Car bodies: (length, width, body height, cabin length share, cabin height, ground gap)
CAR_SHAPES = {
    "sedan": (4.6, 1.8, 0.75, 0.50, 0.50, 0.30),
    "hatchback": (4.0, 1.75, 0.80, 0.60, 0.55, 0.30),
    "suv": (4.8, 1.95, 0.95, 0.62, 0.60, 0.38),
    "van": (5.2, 2.0, 1.90, 0.0, 0.0, 0.35),
    "pickup": (5.4, 2.0, 0.95, 0.35, 0.65, 0.40),
    "truck": (9.0, 2.5, 3.0, 0.0, 0.0, 0.50),
    "bus": (12.0, 2.55, 2.8, 0.0, 0.0, 0.40),
}


@dataclass
class Mover:
    """Something that drives or walks along the road: arc length at t = 0, lateral offset,
    signed speed along the road (m/s), and its parts ``(dx, dz_bottom, hx, hy, hz, refl)``
    in its own frame (x forward)."""
    s0: float
    lateral: float
    speed: float
    parts: list


@dataclass
class SceneBuilder:
    rng: np.random.Generator
    road: Centreline
    ground: Ground
    s_lo: float
    s_hi: float
    clearance: float                  # m: objects stay beyond this lateral offset
    ego: object = None                # the ego's Drive: movers keep out of its way
    density: float = 1.0              # traffic density: none moves at 0
    boxes: list = field(default_factory=list)
    cylinders: list = field(default_factory=list)
    volumes: list = field(default_factory=list)
    movers: list = field(default_factory=list)

    # ---- placement ----------------------------------------------------------------------
    def at(self, s, lateral):
        """World xy, road heading and ground height at road coordinates."""
        xy, head = self.road.offset(s, lateral)
        return xy, float(head), float(self.ground.smooth(xy[None, 0], xy[None, 1])[0][0])

    def clear_of_road(self, xy, radius) -> bool:
        """Whether a footprint of ``radius`` around ``xy`` stays off the roadway (checked on
        the raster's road coordinates, so that the inner side of a tight turn is seen)."""
        _, lat = self.ground.coords(np.array([xy[0]]), np.array([xy[1]]))
        return abs(float(lat[0])) - radius >= self.clearance

    def positions(self, spacing, jitter=0.3, start=None):
        """Arc lengths from ``s_lo`` to ``s_hi`` every ``spacing`` m (+-jitter share)."""
        s = (self.s_lo if start is None else start) + self.rng.uniform(0, spacing)
        out = []
        while s < self.s_hi:
            out.append(s)
            s += spacing * (1.0 + jitter * self.rng.uniform(-1, 1))
        return out

    # ---- primitives ---------------------------------------------------------------------
    def box(self, xy, z_bottom, half, yaw, refl, facade=None, velocity=(0.0, 0.0, 0.0)):
        self.boxes.append([xy[0], xy[1], z_bottom + half[2], *half, yaw, refl, *velocity,
                           *(facade if facade is not None else (0.0,) * 6)])

    def cylinder(self, xy, z0, height, radius, refl):
        self.cylinders.append([xy[0], xy[1], z0, z0 + height, radius, refl])

    def volume(self, centre, radii, yaw, refl, free_path):
        self.volumes.append([*centre, *radii, yaw, refl, free_path])

    # ---- things -------------------------------------------------------------------------
    def car(self, s, lateral, yaw_offset=0.0, shape=None, check=True):
        shape = shape or self.rng.choice(["sedan", "sedan", "hatchback", "suv", "suv", "van",
                                          "pickup"])
        xy, head, z = self.at(s, lateral)
        parts = car_parts(self.rng, shape)
        reach = math.hypot(parts[0][2], parts[0][3])
        if check and not self.clear_of_road(xy, reach * 0.3):
            return
        yaw = head + yaw_offset
        c, sn = math.cos(yaw), math.sin(yaw)
        for dx, dz, hx, hy, hz, refl in parts:
            self.box((xy[0] + dx * c, xy[1] + dx * sn), z + dz, (hx, hy, hz), yaw, refl)

    def building(self, s, lateral, length, depth, height, side, facade=True):
        """A block with its front ``lateral`` off the centreline on ``side`` (+1 left)."""
        xy, head, z = self.at(s, lateral + side * depth / 2)
        if not self.clear_of_road(xy, max(length, depth) * 0.35 + depth * 0.15):
            return
        fac = None
        if facade:
            rng = self.rng
            floor = rng.uniform(2.8, 3.6)
            pitch = rng.uniform(2.2, 4.5)
            fac = (floor, min(pitch * rng.uniform(0.35, 0.7), pitch - 0.4),
                   rng.uniform(1.1, 1.8), pitch, rng.uniform(0.6, 1.0),
                   rng.uniform(0.3, 1.0))
        self.box(xy, z - 0.5, (length / 2, depth / 2, height / 2 + 0.25),
                 head + self.rng.normal(0, 0.03), self.rng.uniform(0.15, 0.5), fac)
        # Balconies, bays or pillars on some fronts: recesses and bumps at many scales.
        if facade and self.rng.random() < 0.4 and height > 6:
            n = int(length // 4)
            for j in range(n):
                if self.rng.random() < 0.6:
                    u = -length / 2 + (j + 0.5) * length / n
                    for fl in range(1, int(height // 3.2)):
                        pxy, phead, _ = self.at(s + u, lateral - side * 0.5)
                        self.box(pxy, z + fl * 3.2, (0.9, 0.5, 0.1), phead, 0.35)
                        self.box(pxy, z + fl * 3.2 + 0.1, (0.9, 0.03, 0.5), phead, 0.3)

    def pole(self, s, lateral, height=None, radius=None, light=True):
        xy, head, z = self.at(s, lateral)
        h = height or self.rng.uniform(4.0, 9.0)
        self.cylinder(xy, z, h, radius or self.rng.uniform(0.07, 0.15), 0.45)
        if light:
            arm = self.rng.uniform(0.8, 2.0)
            side = -1.0 if lateral > 0 else 1.0
            axy, ahead, _ = self.at(s, lateral + side * arm / 2)
            self.box(axy, z + h - 0.15, (0.15, arm / 2, 0.08), ahead, 0.5)

    def sign(self, s, lateral):
        xy, head, z = self.at(s, lateral)
        h = self.rng.uniform(1.8, 2.6)
        self.cylinder(xy, z, h, 0.04, 0.4)
        w = self.rng.uniform(0.3, 0.5)
        self.box(xy, z + h, (0.02, w, w * self.rng.uniform(0.8, 1.5)),
                 head + self.rng.normal(0, 0.1), 0.95)   # retroreflective face

    def bollards(self, s, lateral, n):
        for j in range(n):
            xy, _, z = self.at(s + 1.5 * j, lateral)
            self.cylinder(xy, z, self.rng.uniform(0.7, 1.0), 0.08, 0.5)

    def tree(self, s, lateral, scale=1.0):
        xy, _, z = self.at(s, lateral)
        rng = self.rng
        trunk = rng.uniform(1.5, 3.5) * scale
        self.cylinder(xy, z, trunk + 0.5, rng.uniform(0.1, 0.3) * scale, 0.35)
        crown = rng.uniform(1.5, 3.5) * scale
        for _ in range(rng.integers(1, 4)):
            off = rng.normal(0, 0.35 * crown, 2)
            self.volume((xy[0] + off[0], xy[1] + off[1], z + trunk + crown * rng.uniform(0.7, 1.0)),
                        (crown * rng.uniform(0.7, 1.1), crown * rng.uniform(0.7, 1.1),
                         crown * rng.uniform(0.6, 1.0)), rng.uniform(0, math.pi),
                        rng.uniform(0.3, 0.55), rng.uniform(0.3, 1.2))

    def bush(self, s, lateral, size=None):
        xy, head, z = self.at(s, lateral)
        r = size or self.rng.uniform(0.4, 1.3)
        self.volume((xy[0], xy[1], z + r * 0.6), (r * self.rng.uniform(0.8, 1.5), r,
                                                  r * self.rng.uniform(0.6, 1.0)),
                    head, self.rng.uniform(0.3, 0.5), self.rng.uniform(0.15, 0.4))

    def hedge(self, s0, s1, lateral, height=None, width=None):
        h = height or self.rng.uniform(0.8, 2.2)
        w = width or self.rng.uniform(0.6, 1.2)
        s = s0
        while s < s1:
            seg = self.rng.uniform(1.5, 3.0)
            xy, head, z = self.at(s + seg / 2, lateral)
            self.volume((xy[0], xy[1], z + h / 2), (seg * 0.75, w / 2, h / 2), head,
                        self.rng.uniform(0.3, 0.45), self.rng.uniform(0.1, 0.3))
            s += seg

    def wall(self, s0, s1, lateral, height, thick, refl, bottom=0.0, seg=4.0, posts=0.0,
             post_radius=0.06):
        """A run of boxes (fence, wall, barrier, rail) following the road; ``posts`` > 0
        adds vertical posts of ``post_radius`` that far apart."""
        s = s0
        while s < s1:
            ln = min(seg, s1 - s)
            xy, head, z = self.at(s + ln / 2, lateral)
            self.box(xy, z + bottom, (ln / 2 + 0.02, thick / 2, height / 2), head, refl)
            s += ln
        if posts > 0:
            for sp in np.arange(s0, s1, posts):
                xy, _, z = self.at(sp, lateral)
                self.cylinder(xy, z, bottom + height, post_radius, 0.4)

    def slab(self, s0, s1, l0, l1, height, refl=0.3):
        """A raised slab (sidewalk, island, walkway) between lateral offsets ``l0..l1``; its
        road-side face is the curb."""
        s = s0
        while s < s1:
            kap = abs(float(np.interp(s, self.road.s, self.road.kappa)))
            ln = float(np.clip(0.08 / max(kap, 1e-6), 1.0, 6.0))
            ln = min(ln, s1 - s)
            xy, head, z = self.at(s + ln / 2, (l0 + l1) / 2)
            self.box(xy, z - 0.3, (ln / 2 + 0.03, abs(l1 - l0) / 2, (height + 0.3) / 2), head,
                     refl * self.rng.uniform(0.9, 1.1))
            s += ln

    def mover(self, m: Mover):
        """Add a mover unless it would ever come within a few metres of the ego vehicle
        (traffic drives around us, not through us); none at zero density."""
        if self.density <= 0:
            return
        if self.ego is not None:
            t = self.ego.t[::20]
            s = m.s0 + m.speed * t
            half_l = max(abs(p[0]) + p[2] for p in m.parts)
            half_w = max(p[3] for p in m.parts)
            close = (np.abs(s - self.ego.s[::20]) < half_l + 4.0) & \
                (np.abs(m.lateral - self.ego.lateral[::20]) < half_w + 1.5)
            if close.any():
                return
        self.movers.append(m)

    def pedestrian(self, s, lateral, speed):
        rng = self.rng
        h = rng.uniform(1.5, 1.9)
        self.mover(Mover(s, lateral, speed, [(0.0, 0.0, 0.2, 0.25, h / 2, rng.uniform(0.2, 0.6))]))

    def cyclist(self, s, lateral, speed):
        self.mover(Mover(s, lateral, speed,
                         [(0.0, 0.0, 0.85, 0.25, 0.85, self.rng.uniform(0.3, 0.6))]))

    def traffic(self, s, lateral, speed, shape=None):
        shape = shape or self.rng.choice(["sedan", "sedan", "hatchback", "suv", "van",
                                          "pickup", "truck", "bus"], p=[.25, .1, .15, .2, .1,
                                                                        .08, .08, .04])
        self.mover(Mover(s, lateral, speed, car_parts(self.rng, shape)))

    # ---- the result ---------------------------------------------------------------------
    def build(self):
        b = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 17)
        static = Boxes(b[:, :3], b[:, 3:6], b[:, 6], b[:, 7], b[:, 8:11], b[:, 11:17])
        return Scene(static, np.asarray(self.cylinders, dtype=np.float64).reshape(-1, 6),
                     np.asarray(self.volumes, dtype=np.float64).reshape(-1, 9),
                     list(self.movers), self.road, self.ground)


def car_parts(rng, shape):
    """Body (and cabin) boxes of a car of ``shape``, with a little variation of size."""
    ln, w, hb, cab, hc, gap = CAR_SHAPES[shape]
    k = rng.uniform(0.92, 1.08)
    ln, w = ln * k, w * rng.uniform(0.95, 1.05)
    paint = float(rng.choice([0.05, 0.1, 0.3, 0.5, 0.8]))
    parts = [(0.0, gap, ln / 2, w / 2, hb / 2, paint)]
    if cab > 0:
        parts.append((-0.1 * ln, gap + hb, ln * cab / 2, w * 0.45, hc / 2, 0.06))   # glass
    if shape in ("truck", "bus"):
        parts.append((ln / 2 - 1.0, gap, 1.0, w / 2, 1.0, paint))
    return parts


@dataclass
class Scene:
    static: Boxes
    cylinders: np.ndarray
    volumes: np.ndarray
    movers: list
    road: Centreline
    ground: Ground

    def boxes_at(self, t: float) -> Boxes:
        """The static boxes and every mover's boxes at time ``t`` (s), with velocities."""
        rows = []
        for m in self.movers:
            s = m.s0 + m.speed * t
            if s < self.road.s[0] or s > self.road.s[-1]:
                continue
            xy, head = self.road.offset(s, m.lateral)
            xy = np.asarray(xy)
            z = float(self.ground.smooth(xy[None, 0], xy[None, 1])[0][0])
            yaw = float(head) + (math.pi if m.speed < 0 else 0.0)
            c, sn = math.cos(yaw), math.sin(yaw)
            vel = (abs(m.speed) * c, abs(m.speed) * sn, 0.0)
            for dx, dz, hx, hy, hz, refl in m.parts:
                rows.append([xy[0] + dx * c, xy[1] + dx * sn, z + dz + hz, hx, hy, hz, yaw,
                             refl, *vel, 0, 0, 0, 0, 0, 0])
        if not rows:
            return self.static
        b = np.asarray(rows)
        moving = Boxes(b[:, :3], b[:, 3:6], b[:, 6], b[:, 7], b[:, 8:11], b[:, 11:17])
        return Boxes.concat([self.static, moving])
