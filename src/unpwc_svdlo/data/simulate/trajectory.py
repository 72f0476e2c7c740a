"""How the ego vehicle drives a road: speed, lanes, and the body's pitch and roll.

The speed profile respects the family's cruise speed, the lateral acceleration a curve
allows, acceleration and braking limits, and stops (waits of a few seconds at zero speed).
The lane can change; the body pitches when braking or accelerating, rolls in curves, and
follows the ground under its four wheels plus suspension bumps. Poses are tabled at
``RATE`` Hz, so that every column of a sweep gets the pose at its own firing time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from unpwc_svdlo.data.simulate.road import DS, MARGIN, Centreline, Ground

RATE = 200.0            # Hz of the pose table
LANE_SPEED = 5.0        # m/s below which a lane change slows down with the car
WHEELBASE, TRACK = 2.7, 1.6


@dataclass
class DriveStyle:
    cruise: tuple            # (low, high) m/s, drawn per sequence
    a_lat: float = 3.0       # m/s^2 allowed in curves
    accel: float = 1.8       # m/s^2
    brake: float = 2.5       # m/s^2
    stop_every: float = 0.0  # mean metres between stops (0: none)
    stop_wait: tuple = (1.0, 5.0)
    start_at_rest: float = 0.15   # probability of starting at zero speed
    lanes: int = 1           # lanes in the ego's direction, right of the centreline
    lane_width: float = 3.5
    lane_base: float = 0.0   # m from the centreline to the innermost lane's inner edge
    lane_change_every: float = 0.0   # mean metres between lane changes (0: none)
    bumps: float = 1.0       # suspension excitation, relative


@dataclass
class Drive:
    """The tabled drive: times (T,), and per time the arc length, the lateral offset, the
    vehicle's ground point xyz and its yaw, pitch and roll."""
    t: np.ndarray
    s: np.ndarray
    lateral: np.ndarray
    xyz: np.ndarray
    ypr: np.ndarray

    def poses(self, times, mount_height: float, mount_pitch: float) -> np.ndarray:
        """(…, 4, 4) sensor poses in the world at ``times`` (s)."""
        times = np.asarray(times, dtype=np.float64)
        f = np.clip((times - self.t[0]) * RATE, 0, len(self.t) - 1.000001)
        i = f.astype(np.int64)
        w = (f - i)[..., None]
        xyz = self.xyz[i] * (1 - w) + self.xyz[i + 1] * w
        ypr = self.ypr[i] * (1 - w) + self.ypr[i + 1] * w
        rot = euler_zyx(ypr[..., 0], ypr[..., 1] + mount_pitch, ypr[..., 2])
        out = np.zeros(times.shape + (4, 4))
        out[..., :3, :3] = rot
        up = rot[..., :, 2]
        out[..., :3, 3] = xyz + mount_height * up
        out[..., 3, 3] = 1.0
        return out


def euler_zyx(yaw, pitch, roll) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) for arrays of angles: (…, 3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r = np.empty(np.shape(yaw) + (3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def speed_profile(rng: np.random.Generator, road: Centreline, style: DriveStyle,
                  s0: float):
    """Arc-length nodes (from ``s0``), the speed at each (m/s) and the wait (s) at each."""
    s = road.s[road.s >= s0]
    cruise = rng.uniform(*style.cruise)
    # The cruise speed wanders by +-10 % over a few hundred metres.
    knots = np.arange(s[0], s[-1] + 200.0, 200.0)
    wander = np.interp(s, knots, 1.0 + 0.1 * rng.uniform(-1.0, 1.0, len(knots)))
    kap = np.abs(np.interp(s, road.s, road.kappa))
    # Look a little ahead and behind so the car is slow through the whole curve.
    win = max(1, int(15.0 / DS))
    kap = _running_max(kap, win)
    vmax = np.minimum(cruise * wander, np.sqrt(style.a_lat / np.maximum(kap, 1e-6)))
    wait = np.zeros(len(s))
    if style.stop_every > 0:
        pos = s[0] + rng.exponential(style.stop_every)
        while pos < s[-1]:
            i = int((pos - s[0]) / DS)
            vmax[i] = 0.0
            wait[i] = rng.uniform(*style.stop_wait)
            pos += max(40.0, rng.exponential(style.stop_every))
    v = vmax.copy()
    if rng.random() < style.start_at_rest:
        v[0] = 0.0
    for i in range(1, len(v)):                       # acceleration limit
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * style.accel * DS))
    for i in range(len(v) - 2, -1, -1):              # braking limit
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * style.brake * DS))
    return s, v, wait


def _running_max(x, win):
    from numpy.lib.stride_tricks import sliding_window_view
    padded = np.pad(x, win, mode="edge")
    return sliding_window_view(padded, 2 * win)[: len(x)].max(1)


def drive(rng: np.random.Generator, road: Centreline, ground: Ground, style: DriveStyle,
          duration: float, lane_offset0: float) -> Drive:
    """Drive ``duration`` seconds from arc length ``MARGIN`` on."""
    s_nodes, v, wait = speed_profile(rng, road, style, MARGIN)
    # Time at every node: trapezoids, plus the waits.
    dt = 2 * DS / np.maximum(v[1:] + v[:-1], 1e-3)
    t_nodes = np.r_[0.0, np.cumsum(dt)]
    t_arr = np.r_[t_nodes + np.r_[0.0, np.cumsum(wait)[:-1]]]
    t_dep = t_arr + wait
    tt = np.ravel(np.stack([t_arr, t_dep], 1))
    ss = np.repeat(s_nodes, 2)
    times = np.arange(0.0, duration + 1.0, 1.0 / RATE)
    if tt[-1] < times[-1]:
        raise ValueError("simulate: the road is too short for the drive")
    s = np.interp(times, tt, ss)
    # Lane changes: smooth steps of one lane width over 3-6 s of driving. A change progresses
    # on a driving clock (time less ``lag``) that slows with the car below LANE_SPEED (and stops with it), so
    # that the sideways motion stays a fraction of the forward one: a car does not slide
    # sideways at rest.
    lag = np.r_[0.0, np.cumsum(1.0 - np.minimum(np.diff(s) * RATE / LANE_SPEED, 1.0))] / RATE
    lat = np.full(len(times), lane_offset0)
    if style.lane_change_every > 0 and style.lanes > 1:
        lane = int(round((-lane_offset0 - style.lane_base) / style.lane_width - 0.5))
        tc = rng.exponential(style.lane_change_every / max(np.mean(v), 1.0))
        while tc < times[-1]:
            dur = rng.uniform(3.0, 6.0)
            new = lane + (1 if lane == 0 else -1 if lane == style.lanes - 1
                          else int(rng.choice([-1, 1])))
            a = np.clip(((times - tc) - (lag - np.interp(tc, times, lag))) / dur, 0.0, 1.0)
            a = 0.5 - 0.5 * np.cos(math.pi * a)
            lat += a * (lane - new) * style.lane_width
            lane = new
            tc += dur + rng.exponential(style.lane_change_every / max(np.mean(v), 1.0))
    xy, head = road.offset(s, lat)
    # Heading follows the path actually driven (lane changes included).
    vel = np.gradient(xy, 1.0 / RATE, axis=0)
    moving = np.linalg.norm(vel, axis=1) > 0.05
    yaw = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), np.nan)
    yaw = _fill(yaw, head)
    yaw = head + np.angle(np.exp(1j * (yaw - head)))
    yaw = _smooth(yaw, int(0.15 * RATE))
    # The body on its wheels: ground under the four contacts, plus dynamics and bumps.
    c, sn = np.cos(yaw), np.sin(yaw)
    fwd, left = np.stack([c, sn], -1), np.stack([-sn, c], -1)
    wheels = [xy + a * fwd * WHEELBASE / 2 + b * left * TRACK / 2
              for a in (1, -1) for b in (1, -1)]
    hz = [ground.height(w[:, 0], w[:, 1]) for w in wheels]
    z = np.mean(hz, 0)
    pitch = -np.arctan((hz[0] + hz[1] - hz[2] - hz[3]) / 2 / WHEELBASE)
    roll = np.arctan((hz[0] + hz[2] - hz[1] - hz[3]) / 2 / TRACK)
    speed = np.gradient(s, 1.0 / RATE)
    acc = _smooth(np.gradient(speed, 1.0 / RATE), int(0.3 * RATE))
    kap = np.interp(s, road.s, road.kappa)
    pitch += -math.radians(0.35) * acc
    roll += math.radians(0.4) * speed ** 2 * kap
    k = int(0.25 * RATE)
    for arr, amp in ((pitch, 0.25), (roll, 0.2)):
        arr += style.bumps * math.radians(amp) * _smooth(rng.standard_normal(len(times)), k) * \
            math.sqrt(k) * np.minimum(speed / 10.0, 1.0)
    z += style.bumps * 0.01 * _smooth(rng.standard_normal(len(times)), k) * math.sqrt(k)
    return Drive(times, s, lat, np.c_[xy, z], np.stack([yaw, pitch, roll], -1))


def _fill(a, fallback):
    """NaNs of ``a`` (standing still) take the last valid value, else ``fallback``."""
    out = a.copy()
    last = np.nan
    for i in range(len(out)):
        if np.isnan(out[i]):
            out[i] = fallback[i] if np.isnan(last) else last
        else:
            last = out[i]
    return out


def _smooth(x, k):
    """A Hann-window moving average of half-width ``k`` samples (edges padded)."""
    if k < 1:
        return x
    w = np.hanning(2 * k + 1)
    w /= w.sum()
    return np.convolve(np.pad(x, k, mode="edge"), w, "valid")
