"""Scene families: how each kind of place is laid out, driven and furnished.

A family is a function of the sequence's random generator that returns a :class:`Layout`:
the road's shape (segments), its elevation, its cross-section and materials, how the ego
vehicle drives it, and a ``furnish`` step that places the family's objects along the road.
Every size, spacing and density is drawn per sequence, so that two sequences of one family
differ as two streets do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from unpwc_svdlo.data.simulate.objects import SceneBuilder
from unpwc_svdlo.data.simulate.road import Lateral
from unpwc_svdlo.data.simulate.trajectory import DriveStyle


@dataclass
class Layout:
    description: str
    segments: Callable            # rng -> iterator of (straight m, radius m, turn rad)
    max_grade: float
    hilliness: float
    terrain: float                # m of rolling terrain away from the road
    lateral: Lateral
    style: DriveStyle
    lane0: float                  # the ego's lateral offset at the start
    clearance: float              # objects stay beyond this offset
    furnish: Callable             # (SceneBuilder, traffic density) -> None


def _segments(straight, gentle, tight, p_tight, gentle_turn):
    def gen(rng):
        while True:
            if rng.random() < p_tight:
                yield (rng.uniform(*straight), rng.uniform(*tight),
                       rng.choice([-1, 1]) * math.pi / 2 * rng.uniform(0.9, 1.0))
            else:
                yield (rng.uniform(*straight), rng.uniform(*gentle),
                       rng.choice([-1, 1]) * rng.uniform(*gentle_turn))
    return gen


def _lanes(half, lane_w, per_dir, centre_line):
    """Paint: edge lines, dashed lane lines, the centre line."""
    lines = [(-half + 0.15, False), (half - 0.15, False)]
    for k in range(1, per_dir):
        lines += [(-k * lane_w, True), (k * lane_w, True)]
    if centre_line:
        lines.append((0.0, bool(centre_line == "dashed")))
    return lines


def _side(sg, l0, h0, pieces):
    """Bands of one side of the road, outward from offset ``l0`` (>= 0) at height ``h0``:
    ``pieces`` are ``(width, material, end height)``; heights are continuous by
    construction. ``sg`` is +1 (left) or -1 (right)."""
    out, l, h = [], l0, h0
    for width, mat, h1 in pieces:
        out.append((sg * l, sg * (l + width), mat, h, h1))
        l, h = l + width, h1
    out.append((sg * l, sg * 160.0, out[-1][2], h, h))
    return out


def _crossfall(half, camber):
    return [(-half, 0.0, "asphalt", -camber * half, 0.0), (0.0, half, "asphalt", 0.0,
                                                            -camber * half)]


def _moving_traffic(b: SceneBuilder, density, lane_w, per_dir, speed, both_ways=True):
    rng = b.rng
    n = int(rng.poisson(density * (b.s_hi - b.s_lo) / 60.0))
    for _ in range(n):
        lane = int(rng.integers(per_dir))
        sign = -1 if (both_ways and rng.random() < 0.5) else 1
        lat = (lane + 0.5) * lane_w * (1 if sign < 0 else -1)
        b.traffic(rng.uniform(b.s_lo, b.s_hi), lat, sign * speed * rng.uniform(0.7, 1.2))


# ---- urban canyon -----------------------------------------------------------------------
def urban(rng) -> Layout:
    lane_w, per_dir = rng.uniform(3.0, 3.5), int(rng.integers(1, 3))
    park = rng.uniform(2.0, 2.4) if rng.random() < 0.75 else 0.0
    half = per_dir * lane_w + park
    walk = rng.uniform(2.5, 5.0)
    curb = rng.uniform(0.12, 0.18)
    bands = _crossfall(half, 0.02)
    for sg in (-1, 1):   # under the sidewalk slab, then the ground behind it
        bands += _side(sg, half, -0.02 * half, [(walk, "concrete", curb * 0.8)])
    lat = Lateral.build(bands, _lanes(per_dir * lane_w, lane_w, per_dir, "solid"))

    def furnish(b: SceneBuilder, density):
        r = b.rng
        b.slab(b.s_lo, b.s_hi, half, half + walk, curb)
        b.slab(b.s_lo, b.s_hi, -half, -half - walk, curb)
        for side in (-1, 1):
            s = b.s_lo
            while s < b.s_hi:                       # blocks, with side streets between
                ln = r.uniform(8, 30)
                if r.random() < 0.08:
                    s += r.uniform(10, 16)          # a side street or a gap
                    continue
                b.building(s + ln / 2, side * (half + walk + r.uniform(0, 1.5)), ln,
                           r.uniform(10, 20), r.uniform(8, 32), side)
                s += ln + r.uniform(0, 0.5)
            if park:
                for s in b.positions(r.uniform(5.5, 8.0), 0.2):
                    if r.random() < 0.75 * min(1.0, density):
                        b.car(s, side * (half - park / 2), r.normal(0, 0.03))
            for s in b.positions(r.uniform(20, 35)):
                b.pole(s, side * (half + 0.5))
            for s in b.positions(r.uniform(25, 60)):
                b.sign(s, side * (half + 0.4))
            if r.random() < 0.6:
                for s in b.positions(r.uniform(7, 14)):
                    b.tree(s, side * (half + walk * 0.4), scale=0.7)
            for s in b.positions(r.uniform(30, 80)):
                b.bollards(s, side * (half + 0.35), int(r.integers(2, 6)))
            for s in b.positions(r.uniform(6, 20) / max(density, 0.1)):
                b.pedestrian(s, side * (half + walk * r.uniform(0.3, 0.8)),
                             r.choice([-1, 1]) * r.uniform(0.0, 1.7))
        for s in b.positions(r.uniform(80, 200) / max(density, 0.1)):
            b.cyclist(s, -(per_dir * lane_w - 0.6), r.uniform(3.0, 7.0))
        _moving_traffic(b, density, lane_w, per_dir, 10.0)

    return Layout("urban canyon: facades with windows close to the road, parked cars, "
                  "poles, signs, street trees, pedestrians", _segments(
                      (40, 160), (150, 500), (9, 16), 0.45, (0.1, 0.4)),
                  0.04, 0.6, 0.0, lat,
                  DriveStyle((6.0, 14.0), stop_every=160.0, stop_wait=(1.0, 8.0),
                             start_at_rest=0.3, lanes=per_dir, lane_width=lane_w,
                             lane_change_every=500.0 if per_dir > 1 else 0.0),
                  -0.5 * lane_w, per_dir * lane_w, furnish)


# ---- suburban ----------------------------------------------------------------------------
def suburban(rng) -> Layout:
    lane_w = rng.uniform(3.0, 3.5)
    half = lane_w + rng.uniform(0.0, 2.2)
    has_curb = rng.random() < 0.7
    walk = rng.uniform(1.5, 2.2)
    curb = rng.uniform(0.10, 0.15) if has_curb else 0.0
    verge = rng.uniform(1.0, 3.0)
    edge = half + verge + walk
    bands = _crossfall(half, 0.025)
    for sg in (-1, 1):   # curb stone, verge, sidewalk, lawns rising gently
        bands += _side(sg, half, -0.025 * half,
                       [(0.3, "concrete", curb), (verge - 0.3, "grass", curb + 0.05),
                        (walk, "concrete", curb + 0.08), (20.0, "grass", curb + 0.3)])
    lat = Lateral.build(bands, _lanes(lane_w, lane_w, 1, "dashed"))

    def furnish(b: SceneBuilder, density):
        r = b.rng
        for side in (-1, 1):
            if has_curb:
                b.slab(b.s_lo, b.s_hi, side * half, side * (half + 0.3), curb)
            s = b.s_lo
            while s < b.s_hi:                       # lots: a house, a hedge or fence, trees
                lot = r.uniform(15, 30)
                front = side * (edge + r.uniform(5, 15))
                b.building(s + lot / 2, front, r.uniform(8, 16), r.uniform(8, 12),
                           r.uniform(3, 8), side)
                if r.random() < 0.5:
                    b.hedge(s, s + lot * r.uniform(0.5, 0.9), side * (edge + 0.8))
                elif r.random() < 0.5:
                    b.wall(s, s + lot * 0.8, side * (edge + 0.5), r.uniform(0.8, 1.6), 0.05,
                           0.4, posts=2.5)
                for _ in range(int(r.integers(0, 3))):
                    b.tree(s + r.uniform(0, lot), side * (edge + r.uniform(2, 12)))
                for _ in range(int(r.integers(0, 3))):
                    b.bush(s + r.uniform(0, lot), side * (edge + r.uniform(1, 6)))
                if r.random() < 0.5 * density:       # a car in the driveway
                    b.car(s + lot * 0.8, side * (edge + r.uniform(3, 6)), math.pi / 2)
                if r.random() < 0.2:
                    b.box(b.at(s + lot * 0.1, side * (edge + 0.5))[0],
                          b.at(s, side * edge)[2], (0.2, 0.2, 0.6), 0.0, 0.5)   # mailbox
                s += lot
            for s in b.positions(r.uniform(8, 25) / max(density, 0.1)):
                if r.random() < 0.5:
                    b.car(s, side * (half - 1.0), r.normal(0, 0.04))
            for s in b.positions(r.uniform(35, 60)):
                b.pole(s, side * (half + verge * 0.5), light=r.random() < 0.5)
            for s in b.positions(r.uniform(60, 150)):
                b.sign(s, side * (half + 0.5))
            for s in b.positions(r.uniform(30, 90) / max(density, 0.1)):
                b.pedestrian(s, side * (half + verge + walk / 2),
                             r.choice([-1, 1]) * r.uniform(0.0, 1.6))
        _moving_traffic(b, density * 0.5, lane_w, 1, 11.0)

    return Layout("suburban: houses set back behind lawns, hedges, fences, trees, parked "
                  "cars, curving streets", _segments((20, 100), (30, 200), (10, 14), 0.25,
                                                      (0.3, 1.2)),
                  0.05, 0.8, 1.0, lat,
                  DriveStyle((7.0, 15.0), stop_every=350.0, start_at_rest=0.2,
                             lane_width=lane_w),
                  -0.5 * lane_w, half - 1.1, furnish)


# ---- highway -----------------------------------------------------------------------------
def highway(rng) -> Layout:
    lane_w, per_dir = 3.6, int(rng.integers(2, 5))
    median = rng.uniform(1.0, 8.0)
    inner, outer = 0.8, rng.uniform(2.0, 3.0)
    road_half = median / 2 + inner + per_dir * lane_w + outer
    ditch = rng.uniform(0.3, 0.9)
    bands = []
    for sg in (-1, 1):   # median, carriageway falling outward, shoulder, ditch, embankment
        carriage = road_half - outer - median / 2
        bands += _side(sg, 0.0, 0.0,
                       [(median / 2, "grass" if median > 3 else "concrete", 0.0),
                        (carriage, "asphalt", -0.02 * carriage),
                        (outer, "gravel", -0.02 * carriage - 0.05), (3.0, "grass", -ditch),
                        (4.0, "grass", rng.uniform(-0.2, 2.5))])
    lines = []
    for sg in (-1, 1):
        a = median / 2 + inner
        lines += [(sg * (a + 0.1), False), (sg * (a + per_dir * lane_w - 0.1), False)]
        lines += [(sg * (a + k * lane_w), True) for k in range(1, per_dir)]
    lat = Lateral.build(bands, lines)

    def furnish(b: SceneBuilder, density):
        r = b.rng
        if median > 3:
            for sg in (-1, 1):
                b.wall(b.s_lo, b.s_hi, sg * (median / 2 - 0.3), 0.3, 0.1, 0.6, bottom=0.5,
                       seg=6.0, posts=4.0)
        else:
            b.wall(b.s_lo, b.s_hi, 0.0, 0.85, 0.5, 0.35, seg=6.0)   # concrete barrier
        for s in b.positions(r.uniform(35, 50), 0.05):
            b.pole(s, 0.0, height=r.uniform(10, 14), light=True)
        for sg in (-1, 1):
            b.wall(b.s_lo, b.s_hi, sg * (road_half + 0.3), 0.3, 0.1, 0.6, bottom=0.45,
                   seg=6.0, posts=r.uniform(2.0, 4.0), post_radius=0.09)
            for s in b.positions(50.0, 0.02):        # delineator posts with reflectors
                xy, head, z = b.at(s, sg * (road_half + 0.9))
                b.cylinder(xy, z, 1.0, 0.05, 0.5)
                b.box(xy, z + 0.85, (0.03, 0.06, 0.1), head, 0.95)
            s = b.s_lo
            while s < b.s_hi:        # noise walls, woods and scrub, or sheds beside the road
                ln = r.uniform(100, 400)
                kind = r.random()
                if kind < 0.3:
                    b.wall(s, s + ln, sg * (road_half + r.uniform(4, 8)),
                           r.uniform(3, 6), 0.3, 0.3)
                elif kind < 0.85:
                    for sv in np.arange(s, s + ln, r.uniform(4, 12)):
                        if r.random() < 0.6:
                            b.tree(sv, sg * (road_half + r.uniform(4, 20)))
                        else:
                            b.bush(sv, sg * (road_half + r.uniform(3, 10)), r.uniform(0.8, 2))
                else:
                    for sv in np.arange(s, s + ln, r.uniform(30, 70)):
                        b.building(sv, sg * (road_half + r.uniform(12, 35)), r.uniform(20, 50),
                                   r.uniform(15, 30), r.uniform(5, 12), sg, facade=False)
                s += ln
            for s in b.positions(r.uniform(150, 400)):
                b.sign(s, sg * (road_half + 1.0))
        for s in b.positions(r.uniform(300, 900)):   # overpasses: a deck on piers
            deck = r.uniform(10, 18)
            xy, head, z = b.at(s, 0.0)
            b.box(xy, z + r.uniform(5.2, 6.2), (deck / 2, road_half + 20, 0.6), head, 0.3)
            for lat in (0.0, road_half + 2.0, -(road_half + 2.0)):
                pxy, phead, pz = b.at(s, lat)
                b.box(pxy, pz, (deck / 3, 0.6, 3.0), phead, 0.3)
        for s in b.positions(r.uniform(400, 900)):   # gantries over the carriageways
            for sg in (-1, 1):
                b.cylinder(b.at(s, sg * (road_half + 0.8))[0], b.at(s, sg * road_half)[2], 7.0,
                           0.25, 0.4)
            xy, head, z = b.at(s, 0.0)
            b.box(xy, z + 5.8, (0.3, road_half + 0.8, 0.15), head, 0.5)
            for sg in (-1, 1):
                sxy, shead, _ = b.at(s, sg * road_half / 2)
                b.box(sxy, z + 5.9, (0.05, r.uniform(2, 4), r.uniform(0.8, 1.4)), shead, 0.95)
        a = median / 2 + inner
        n = int(r.poisson(density * 2.0 * (b.s_hi - b.s_lo) / 60.0))
        for _ in range(n):
            lane = int(r.integers(per_dir))
            sg = -1 if r.random() < 0.5 else 1
            b.traffic(r.uniform(b.s_lo, b.s_hi), -sg * (a + (lane + 0.5) * lane_w),
                      sg * r.uniform(18.0, 32.0))

    return Layout("highway: several lanes each way, barriers, guard rails, delineators, "
                  "noise walls, woods, sheds, gantries, overpasses, embankments, fast traffic",
                  _segments((200, 800), (600, 2500), (600, 2500), 0.0, (0.05, 0.3)),
                  0.03, 1.0, 2.0, lat,
                  DriveStyle((18.0, 25.0), a_lat=2.0, accel=1.2, brake=2.0,
                             start_at_rest=0.0, lanes=per_dir, lane_width=lane_w,
                             lane_base=median / 2 + inner, lane_change_every=350.0,
                             bumps=0.6),
                  -(median / 2 + inner + 0.5 * lane_w), median / 2 + inner + per_dir * lane_w,
                  furnish)


# ---- rural road with vegetation ----------------------------------------------------------
def rural(rng) -> Layout:
    lane_w = rng.uniform(2.8, 3.3)
    half = lane_w
    shoulder = rng.uniform(0.4, 1.5)
    ditch = rng.uniform(0.2, 0.8)
    bands = _crossfall(half, 0.025)
    for sg in (-1, 1):   # gravel shoulder, ditch, then a field
        bands += _side(sg, half, -0.025 * half,
                       [(shoulder, "gravel", -0.025 * half - 0.04), (1.5, "grass", -ditch),
                        (2.0, "grass", rng.uniform(-0.3, 0.4)),
                        (1.0, "soil" if rng.random() < 0.4 else "grass", 0.1)])
    lat = Lateral.build(bands, _lanes(half, lane_w, 1, "dashed") if rng.random() < 0.6 else ())

    def furnish(b: SceneBuilder, density):
        r = b.rng
        e = half + shoulder
        for sg in (-1, 1):
            s = b.s_lo
            while s < b.s_hi:
                ln = r.uniform(40, 250)
                kind = r.choice(["forest", "hedgerow", "field", "trees"], p=[.3, .3, .2, .2])
                if kind == "forest":
                    for sv in np.arange(s, s + ln, r.uniform(2.5, 5)):
                        b.tree(sv + r.uniform(-1, 1), sg * (e + r.uniform(4, 25)),
                               scale=r.uniform(0.9, 1.6))
                        if r.random() < 0.5:
                            b.bush(sv, sg * (e + r.uniform(3, 8)))
                elif kind == "hedgerow":
                    b.hedge(s, s + ln, sg * (e + r.uniform(3, 6)), r.uniform(1.0, 3.0),
                            r.uniform(1.0, 2.5))
                elif kind == "trees":
                    for sv in np.arange(s, s + ln, r.uniform(8, 20)):
                        b.tree(sv, sg * (e + r.uniform(3, 6)), scale=r.uniform(0.9, 1.4))
                else:
                    for sv in np.arange(s, s + ln, r.uniform(3, 6)):
                        b.cylinder(b.at(sv, sg * (e + 4))[0], b.at(sv, sg * (e + 4))[2],
                                   1.2, 0.06, 0.3)   # fence posts
                    if r.random() < 0.3:
                        b.building(s + ln / 2, sg * (e + r.uniform(15, 40)), r.uniform(10, 25),
                                   r.uniform(8, 15), r.uniform(4, 9), sg, facade=False)
                s += ln
            for s in b.positions(r.uniform(40, 80), 0.1):
                b.sign(s, sg * (e + 0.5)) if r.random() < 0.15 else None
        side = 1 if r.random() < 0.5 else -1
        for s in b.positions(r.uniform(40, 55), 0.1):
            b.pole(s, side * (e + r.uniform(1.5, 3)), height=r.uniform(7, 10), radius=0.13,
                   light=False)
        _moving_traffic(b, density * 0.3, lane_w, 1, 16.0)

    return Layout("rural road: narrow, no curbs, gravel shoulders, ditches, fields, "
                  "hedgerows, forest edges, utility poles, hills",
                  _segments((30, 200), (50, 400), (20, 30), 0.1, (0.2, 1.0)),
                  0.07, 1.0, 3.0, lat,
                  DriveStyle((10.0, 22.0), a_lat=3.0, start_at_rest=0.05, lane_width=lane_w,
                             bumps=1.5),
                  -0.5 * lane_w, half + 0.2, furnish)


# ---- open square or parking lot ----------------------------------------------------------
def parking(rng) -> Layout:
    aisle = rng.uniform(6.0, 7.5)
    stall = 5.0
    lat = Lateral.build([(-160, 160, "asphalt", 0.0, 0.0)], ())

    def furnish(b: SceneBuilder, density):
        r = b.rng
        a = aisle / 2
        fill = min(0.95, 0.45 + 0.4 * density)
        for sg in (-1, 1):
            for row in range(2):                    # two rows of stalls, back to back
                l0 = sg * (a + stall / 2 + row * stall)
                for s in b.positions(2.6, 0.02):
                    if r.random() < fill:
                        b.car(s, l0, math.pi / 2 + r.normal(0, 0.05), check=False)
            for s in b.positions(r.uniform(25, 40), 0.05):   # islands: curbs, a tree, lamps
                b.slab(s, s + 2.5, sg * (a + 2 * stall + 0.3), sg * (a + 2 * stall + 2.5), 0.15)
                if r.random() < 0.7:
                    b.tree(s + 1.2, sg * (a + 2 * stall + 1.4), scale=0.8)
                else:
                    b.bush(s + 1.2, sg * (a + 2 * stall + 1.4))
                b.pole(s + 1.2, sg * (a + 2 * stall + 1.0), height=r.uniform(6, 9))
            s = b.s_lo
            while s < b.s_hi:                        # the square's edge: buildings, fences
                ln = r.uniform(15, 50)
                dist = a + 2 * stall + r.uniform(6, 40)
                if r.random() < 0.7:
                    b.building(s + ln / 2, sg * dist, ln, r.uniform(10, 20), r.uniform(4, 20),
                               sg)
                else:
                    b.wall(s, s + ln, sg * dist, r.uniform(1, 2.5), 0.1, 0.4, posts=3.0)
                s += ln + r.uniform(0, 10)
            for s in b.positions(r.uniform(10, 30) / max(density, 0.1)):
                b.pedestrian(s, sg * (a + r.uniform(0.3, 1.5)),
                             r.choice([-1, 1]) * r.uniform(0.0, 1.4))
        for s in b.positions(r.uniform(60, 150) / max(density, 0.1)):
            b.traffic(s, r.choice([-1, 1]) * 1.5, r.choice([-1, 1]) * r.uniform(2.0, 5.0),
                      shape="sedan")

    return Layout("open square or parking lot: rows of parked cars, islands with trees and "
                  "lamps, buildings at the edges, slow driving with tight turns",
                  _segments((25, 70), (6, 9), (6, 9), 0.85, (1.4, 1.6)),
                  0.01, 0.3, 0.3, lat,
                  DriveStyle((3.0, 8.0), a_lat=2.0, accel=1.2, brake=2.0, stop_every=120.0,
                             stop_wait=(1.0, 4.0), start_at_rest=0.5, bumps=0.5),
                  0.0, aisle / 2, furnish)


# ---- tunnel ------------------------------------------------------------------------------
def tunnel(rng) -> Layout:
    # One bore, two lanes in the ego's direction, right of the centreline (l from -2 lanes
    # to 0); the tube's middle is at l = -lane_w.
    lane_w, per_dir = 3.5, 2
    half = per_dir * lane_w / 2 + 0.5
    mid = -lane_w
    walk = rng.uniform(0.8, 1.2)
    height = rng.uniform(5.0, 6.5)
    bands = [(mid - half, mid + half, "asphalt", 0.0, 0.0)]
    bands += [(mid + half, 160, "concrete", 0.0, 0.0), (mid - half, -160, "concrete", 0.0, 0.0)]
    lat = Lateral.build(bands, [(mid - half + 0.2, False), (mid + half - 0.2, False),
                                (mid, True)])

    def furnish(b: SceneBuilder, density):
        r = b.rng
        wall = half + walk + 0.3
        portal = b.s_lo + r.uniform(0.0, 80.0) if r.random() < 0.5 else b.s_lo - 200
        if portal > b.s_lo:                          # the approach: open road, a few trees
            for s in np.arange(b.s_lo, portal, 10.0):
                for sg in (-1, 1):
                    b.tree(s, mid + sg * (wall + r.uniform(3, 10)))
            for sg in (-1, 1):
                b.wall(b.s_lo, portal, mid + sg * wall, 1.0, 0.3, 0.35)
        start = max(b.s_lo, portal)
        for sg in (-1, 1):
            b.slab(start, b.s_hi, mid + sg * half, mid + sg * (half + walk), 0.25)
            # The wall, broken by emergency niches: 3 m gaps with a back wall 2 m deeper.
            niches = np.arange(start + r.uniform(50, 150), b.s_hi, r.uniform(120, 250))
            s0 = start
            for s in niches:
                b.wall(s0, s, mid + sg * wall, height, 0.6, 0.3, bottom=-0.3, seg=5.0)
                b.wall(s, s + 3.0, mid + sg * (wall + 2.2), height, 0.6, 0.3, bottom=-0.3)
                for e in (s, s + 3.0):
                    b.wall(e - 0.3, e, mid + sg * (wall + 1.1), height, 2.2, 0.3, bottom=-0.3)
                s0 = s + 3.0
            b.wall(s0, b.s_hi, mid + sg * wall, height, 0.6, 0.3, bottom=-0.3, seg=5.0)
            b.wall(start, b.s_hi, mid + sg * (wall - 0.4), 0.08, 0.15, 0.5,
                   bottom=height - 1.2, seg=6.0)     # cable tray
        s = start
        while s < b.s_hi:                            # ceiling, stepped like a vault
            xy, head, z = b.at(s + 2.5, mid)
            b.box(xy, z + height, (2.52, wall + 0.3, 0.3), head, 0.3)
            for sg in (-1, 1):
                exy, ehead, _ = b.at(s + 2.5, mid + sg * (wall - 0.7))
                b.box(exy, z + height - 0.45, (2.52, 0.8, 0.25), ehead, 0.3)
            s += 5.0
        for s in np.arange(start, b.s_hi, r.uniform(8, 16)):   # lights
            xy, head, z = b.at(s, mid + r.choice([-1, 1]) * half * 0.6)
            b.box(xy, z + height - 0.2, (0.6, 0.1, 0.08), head, 0.8)
        for s in np.arange(start + 40, b.s_hi, r.uniform(90, 160)):   # jet fans
            for sg in (-1, 1):
                xy, head, z = b.at(s, mid + sg * lane_w * 0.6)
                b.box(xy, z + height - 1.3, (1.8, 0.5, 0.5), head, 0.5)
        _moving_traffic(b, density, lane_w, per_dir, 18.0, both_ways=False)

    return Layout("tunnel: smooth walls and a vaulted ceiling with lights and fans, little "
                  "structure along the tube (degenerate for registration)",
                  _segments((200, 600), (400, 1500), (400, 1500), 0.0, (0.05, 0.3)),
                  0.02, 0.5, 0.0, lat,
                  DriveStyle((14.0, 22.0), a_lat=2.0, start_at_rest=0.0, lanes=per_dir,
                             lane_width=lane_w, lane_change_every=800.0, bumps=0.5),
                  -0.5 * lane_w, half, furnish)


FAMILIES = {"urban": urban, "suburban": suburban, "highway": highway, "rural": rural,
            "parking": parking, "tunnel": tunnel}
