"""The road a sequence drives and the ground around it.

A road is a centreline (a planar curve sampled every ``DS`` m of arc length, built from
straights, arcs and clothoid transitions), an elevation profile along it (grades, crests
and dips), and a lateral profile across it (camber, gutters, ditches, embankments) with a
material for every lateral band (asphalt, paint, concrete, gravel, grass, soil). Far from
the road the terrain rolls at its own scales. Ground height, slope and material at any
point come from the point's road coordinates ``(s, l)`` (arc length, signed lateral offset,
left positive), kept on a 1 m raster, plus a world-anchored roughness texture at four
scales whose amplitude follows the material. Curbs and sidewalks are not part of the height
field: they are boxes the scene places (their faces are true steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DS = 0.5                 # m, centreline sampling
CELL = 1.0               # m, road-coordinate raster
MARGIN = 130.0           # m of road and raster beyond the drive at both ends and sides

# Materials: reflectance (mean) and roughness amplitudes (m) at wavelengths 0.3, 0.8, 2, 6 m.
MATERIALS = {
    "asphalt": (0.10, (0.003, 0.004, 0.006, 0.012)),
    "paint": (0.55, (0.003, 0.004, 0.006, 0.012)),
    "concrete": (0.30, (0.002, 0.003, 0.005, 0.008)),
    "gravel": (0.22, (0.010, 0.015, 0.020, 0.030)),
    "grass": (0.40, (0.025, 0.035, 0.045, 0.060)),
    "soil": (0.20, (0.030, 0.045, 0.070, 0.120)),
}
MATERIAL_NAMES = tuple(MATERIALS)
_WAVELENGTHS = (0.3, 0.8, 2.0, 6.0)


@dataclass
class Centreline:
    s: np.ndarray        # (S,) arc length, m
    xy: np.ndarray       # (S, 2)
    heading: np.ndarray  # (S,) rad, unwrapped
    kappa: np.ndarray    # (S,) curvature, 1/m (left turns positive)

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Points (…, 2) and headings (…) at arc lengths ``s`` (linear between samples)."""
        s = np.clip(np.asarray(s, dtype=np.float64), self.s[0], self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.stack([x, y], -1), np.interp(s, self.s, self.heading)

    def offset(self, s, lateral) -> tuple[np.ndarray, np.ndarray]:
        """World xy of road coordinates ``(s, l)`` and the road's heading there."""
        p, h = self.at(s)
        left = np.stack([-np.sin(h), np.cos(h)], -1)
        return p + np.asarray(lateral, dtype=np.float64)[..., None] * left, h


def centreline(rng: np.random.Generator, length: float, segments) -> Centreline:
    """Integrate a curvature profile over ``length`` m. ``segments(rng)`` yields ``(straight
    m, radius m or inf, turn rad)`` triples; arcs enter and leave through clothoids of
    ``min(25, radius)`` m. The heading stays within 90 degrees of the start's (a turn that
    would leave that range is taken the other way, or not at all), so that the road never
    comes back near itself: a point's road coordinates are then those of the one stretch of
    road beside it."""
    n = int(math.ceil(length / DS)) + 1
    kappa = np.zeros(n)
    i = 0
    heading = 0.0
    gen = segments(rng)
    while i < n:
        straight, radius, turn = next(gen)
        i += int(straight / DS)
        if not math.isfinite(radius) or i >= n:
            continue
        k = math.copysign(1.0 / radius, turn)
        ramp = max(2, int(min(25.0, radius) / DS))
        arc = max(0, int((abs(turn) * radius - ramp * DS) / DS))   # clothoids take ramp's share
        prof = np.r_[np.linspace(0, k, ramp, endpoint=False), np.full(arc, k),
                     np.linspace(k, 0, ramp)]
        change = float(np.sum(prof)) * DS
        if abs(heading + change) > math.pi / 2 + 1e-9:
            if abs(heading - change) > math.pi / 2 + 1e-9:
                continue
            prof, change = -prof, -change
        heading += change
        j = min(n, i + len(prof))
        kappa[i:j] = prof[:j - i]
        i = j
    heading = np.r_[0.0, np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * DS)]
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * DS
    xy = np.r_[np.zeros((1, 2)), np.cumsum(0.5 * (step[1:] + step[:-1]), 0)]
    return Centreline(np.arange(n) * DS, xy, heading, kappa)


def elevation_profile(rng: np.random.Generator, s: np.ndarray, max_grade: float,
                      hilliness: float) -> np.ndarray:
    """Road elevation (S,) along the centreline: a grade that wanders within
    ``+-max_grade`` through smooth crests and dips (vertical curves of hundreds of metres)."""
    n = len(s)
    knots = np.arange(0.0, s[-1] + 120.0, 120.0)
    g = np.clip(rng.normal(0.0, max_grade * 0.6 * hilliness, len(knots)), -max_grade, max_grade)
    grade = np.interp(s, knots, g)
    width = max(1, int(60.0 / DS))
    kernel = np.hanning(2 * width + 1)
    grade = np.convolve(np.pad(grade, width, mode="edge"), kernel / kernel.sum(), "valid")[:n]
    return np.r_[0.0, np.cumsum(0.5 * (grade[1:] + grade[:-1]) * DS)]


@dataclass
class Lateral:
    """A lateral profile: height (m, relative to the centreline's elevation) and material
    of every lateral offset, tabled every ``DL`` m over ``[-L, L]``; lane lines (offsets of
    painted lines, and whether each is dashed) are drawn on top."""
    height: np.ndarray
    material: np.ndarray     # int8 indices into MATERIAL_NAMES
    lines: tuple = ()        # ((offset, dashed), ...)
    L: float = 160.0
    DL: float = 0.02

    @staticmethod
    def build(bands, lines=(), L: float = 160.0, DL: float = 0.02) -> "Lateral":
        """``bands``: ``(l0, l1, material, h0, h1)`` pieces (heights linear from l0 to l1,
        the rest of the axis keeps the nearest band's end height); later bands win."""
        grid = np.arange(-L, L + DL / 2, DL)
        height = np.full(len(grid), np.nan)
        mat = np.full(len(grid), MATERIAL_NAMES.index("soil"), dtype=np.int8)
        for l0, l1, m, h0, h1 in bands:
            sel = (grid >= min(l0, l1)) & (grid <= max(l0, l1))
            height[sel] = h0 + (grid[sel] - l0) / (l1 - l0) * (h1 - h0)
            mat[sel] = MATERIAL_NAMES.index(m)
        ok = np.isfinite(height)
        height = np.interp(grid, grid[ok], height[ok])
        return Lateral(height, mat, tuple(lines), L, DL)

    def index(self, lateral):
        return np.clip(np.rint((lateral + self.L) / self.DL).astype(np.int64), 0,
                       len(self.height) - 1)

    def h_and_slope(self, lateral):
        f = np.clip((lateral + self.L) / self.DL, 0, len(self.height) - 1.001)
        i = f.astype(np.int64)
        w = f - i
        h0, h1 = self.height[i], self.height[i + 1]
        return h0 + w * (h1 - h0), (h1 - h0) / self.DL


class Ground:
    """Height, slope and material of the ground anywhere, from a raster of road coordinates
    and of the smooth part of the terrain (centreline elevation plus rolling terrain)."""

    def __init__(self, road: Centreline, elevation: np.ndarray, lateral: Lateral,
                 rng: np.random.Generator, s_range, terrain_amp: float, refl_jitter: float):
        from unpwc_svdlo import ops
        import torch

        self.road, self.lateral = road, lateral
        keep = (road.s >= s_range[0] - MARGIN) & (road.s <= s_range[1] + MARGIN)
        pts = road.xy[keep]
        lo = pts.min(0) - MARGIN
        hi = pts.max(0) + MARGIN
        self.origin = lo
        self.shape = (int(math.ceil((hi[1] - lo[1]) / CELL)) + 1,
                      int(math.ceil((hi[0] - lo[0]) / CELL)) + 1)
        gy, gx = np.mgrid[0:self.shape[0], 0:self.shape[1]]
        nodes = np.stack([lo[0] + gx.ravel() * CELL, lo[1] + gy.ravel() * CELL], -1)
        ref = pts - lo
        q = torch.from_numpy(np.c_[nodes - lo, np.zeros(len(nodes))].astype(np.float32))
        r = torch.from_numpy(np.c_[ref, np.zeros(len(ref))].astype(np.float32))
        _, nn = ops.knn(q[None].contiguous(), r[None].contiguous(), 1)
        k = np.flatnonzero(keep)[nn[0, :, 0].numpy()]
        rel = nodes - road.xy[k]
        h = road.heading[k]
        tang = np.stack([np.cos(h), np.sin(h)], -1)
        norm = np.stack([-np.sin(h), np.cos(h)], -1)
        s = road.s[k] + np.sum(rel * tang, 1)
        lat = np.sum(rel * norm, 1)
        self.s = s.reshape(self.shape)
        self.l = lat.reshape(self.shape)
        elev = np.interp(s, road.s, elevation)
        # Rolling terrain away from the road: smooth value noise of 60-200 m wavelengths,
        # faded in between 12 and 45 m off the centreline.
        far = np.clip((np.abs(lat) - 12.0) / 33.0, 0.0, 1.0)
        far = far * far * (3 - 2 * far)
        terr = np.zeros(len(nodes))
        for lam, amp in ((200.0, 1.0), (90.0, 0.5), (40.0, 0.25)):
            terr += amp * _value_noise(nodes / lam, rng.integers(1 << 30))
        self.base = (elev + terrain_amp * far * terr).reshape(self.shape)
        # Flat float32 tables (centimetre-exact here; gathers from them are several times
        # faster than from float64 rows).
        self._tables = {"base": self.base.ravel().astype(np.float32),
                        "l": lat.astype(np.float32), "s": s.astype(np.float32)}
        self._seeds = [int(v) for v in rng.integers(1 << 30, size=len(_WAVELENGTHS))]
        self.refl = np.array([MATERIALS[m][0] for m in MATERIAL_NAMES]) * \
            (1.0 + refl_jitter * rng.uniform(-1.0, 1.0, len(MATERIAL_NAMES)))
        self.rough = np.array([MATERIALS[m][1] for m in MATERIAL_NAMES])
        self._dash = rng.uniform(0.0, 12.0)

    # ---- the smooth surface ---------------------------------------------------------------
    def _cell(self, x, y):
        fx = np.clip((x - self.origin[0]) / CELL, 0, self.shape[1] - 1.001)
        fy = np.clip((y - self.origin[1]) / CELL, 0, self.shape[0] - 1.001)
        ix, iy = fx.astype(np.int64), fy.astype(np.int64)
        return iy * self.shape[1] + ix, fx - ix, fy - iy

    def _lookup(self, x, y, names):
        """Bilinear values of the named tables at world points, each with its x and y
        gradients: ``[(value, d/dx, d/dy), ...]``."""
        i, wx, wy = self._cell(x, y)
        w = self.shape[1]
        i1, i2 = i + 1, i + w
        i3 = i2 + 1
        out = []
        for name in names:
            t = self._tables[name]
            a, b, c, d = (np.take(t, j).astype(np.float64) for j in (i, i1, i2, i3))
            top, bot = a + wx * (b - a), c + wx * (d - c)
            out.append((top + wy * (bot - top), ((b - a) * (1 - wy) + (d - c) * wy) / CELL,
                        (bot - top) / CELL))
        return out

    def coords(self, x, y):
        """Road coordinates ``(s, l)`` of world points."""
        (s, _, _), (lat, _, _) = self._lookup(x, y, ("s", "l"))
        return s, lat

    def smooth(self, x, y):
        """Height of the smooth surface and its gradient ``(h, dh/dx, dh/dy)``."""
        (b, bx, by), (lat, lx, ly) = self._lookup(x, y, ("base", "l"))
        p, dp = self.lateral.h_and_slope(lat)
        return b + p, bx + dp * lx, by + dp * ly

    # ---- texture and material ------------------------------------------------------------
    def material(self, x, y):
        """Material indices of world points (lane lines included)."""
        s, lat = self.coords(x, y)
        mat = self.lateral.material[self.lateral.index(lat)].astype(np.int64)
        paint = MATERIAL_NAMES.index("paint")
        for off, dashed in self.lateral.lines:
            on = np.abs(lat - off) < 0.075
            if dashed:
                on &= np.mod(s + self._dash, 12.0) < 3.0
            mat = np.where(on, paint, mat)
        return mat

    def roughness(self, x, y, mat):
        """World-anchored height texture (m) at points of material ``mat``."""
        pts = np.stack([x, y], -1)
        out = np.zeros(len(x))
        for o, (lam, seed) in enumerate(zip(_WAVELENGTHS, self._seeds)):
            out += self.rough[mat, o] * _value_noise(pts / lam, seed)
        return out

    def height(self, x, y):
        """Ground height at world points, texture included."""
        h = self.smooth(x, y)[0]
        return h + self.roughness(x, y, self.material(x, y))

    # ---- ray casting ---------------------------------------------------------------------
    def cast(self, origin, dirs, max_range):
        """First hit of rays (origins (N, 3), unit directions (N, 3)) with the ground:
        ``(t, cos_incidence, reflectance)``, t inf where the ray misses within ``max_range``.

        Newton's method on the smooth surface from the hit with the plane under the ray's
        origin, the texture then added to first order along the ray; rays that do not
        descend relative to the local slope are first bracketed by a march."""
        n = len(dirs)
        t = np.full(n, np.inf)
        h0, gx0, gy0 = self.smooth(origin[:, 0], origin[:, 1])
        desc = dirs[:, 2] - gx0 * dirs[:, 0] - gy0 * dirs[:, 1]
        clear = origin[:, 2] - h0
        start = np.where(desc < -0.02, clear / np.maximum(-desc, 1e-9), np.nan)
        # Rays near level or climbing: march to the first sample below the surface.
        marching = np.flatnonzero(~np.isfinite(start))
        if len(marching):
            ts = np.geomspace(4.0, max_range, 14)
            o, d = origin[marching], dirs[marching]
            found = np.full(len(marching), np.nan)
            for tk in ts:
                todo = np.isnan(found)
                if not todo.any():
                    break
                p = o[todo] + tk * d[todo]
                below = p[:, 2] < self.smooth(p[:, 0], p[:, 1])[0]
                idx = np.flatnonzero(todo)[below]
                found[idx] = tk
            start[marching] = found
        active = np.flatnonzero(np.isfinite(start) & (start < max_range * 1.2))
        tt = np.minimum(start[active], max_range * 1.2)
        o, d = origin[active], dirs[active]
        todo = np.arange(len(active))
        for _ in range(8):                       # Newton, on the rays not yet converged
            p = o[todo] + tt[todo, None] * d[todo]
            h, gx, gy = self.smooth(p[:, 0], p[:, 1])
            f = p[:, 2] - h
            fp = d[todo, 2] - gx * d[todo, 0] - gy * d[todo, 1]
            step = np.where(fp < -1e-4, -f / np.minimum(fp, -1e-4), 0.0)
            tt[todo] = np.clip(tt[todo] + np.clip(step, -20.0, 20.0), 0.3, max_range * 1.2)
            todo = todo[np.abs(f) >= 1e-3]
            if not len(todo):
                break
        p = o + tt[:, None] * d
        h, gx, gy = self.smooth(p[:, 0], p[:, 1])
        fp = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
        ok = (np.abs(p[:, 2] - h) < 0.02) & (fp < -1e-4)
        mat = self.material(p[:, 0], p[:, 1])
        rough = self.roughness(p[:, 0], p[:, 1], mat)
        tt = tt + np.clip(rough / np.minimum(fp, -1e-4), -1.0, 1.0)   # f = -rough there
        ok &= (tt > 0.3) & (tt < max_range)
        t[active[ok]] = tt[ok]
        nrm = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        cos = np.zeros(n)
        refl = np.zeros(n)
        cos[active] = np.abs(np.sum(nrm * d, 1))
        refl[active] = self.refl[mat]
        return t, cos, refl


_LATTICE_BITS = 10
_LATTICE = (np.random.default_rng(0x5EED).random((1 << 2 * _LATTICE_BITS), dtype=np.float32)
            * 2.0 - 1.0)


def _value_noise(pts: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] on a unit lattice at 2-D points (M, 2): lattice values
    from one fixed random table (1024 x 1024, periodic; PCG64, identical on every machine),
    entered at an offset drawn from ``seed``, smoothstep-interpolated."""
    f = np.floor(pts)
    w = pts - f
    w = w * w * (3.0 - 2.0 * w)
    mask = (1 << _LATTICE_BITS) - 1
    ix = (f[:, 0].astype(np.int64) + seed) & mask
    iy = (f[:, 1].astype(np.int64) + (seed >> _LATTICE_BITS)) & mask
    jx, jy = (ix + 1) & mask, (iy + 1) & mask
    row, row1 = iy << _LATTICE_BITS, jy << _LATTICE_BITS
    a, b = np.take(_LATTICE, row + ix), np.take(_LATTICE, row + jx)
    c, d = np.take(_LATTICE, row1 + ix), np.take(_LATTICE, row1 + jx)
    top = a + w[:, 0] * (b - a)
    return top + w[:, 1] * (c + w[:, 0] * (d - c) - top)
