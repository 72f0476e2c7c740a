"""Spinning lidar models and what makes a measured point differ from the true surface.

A :class:`SensorModel` is a datasheet: beam elevations, columns a sweep, range limits,
noise. :func:`mount` draws one physical unit from it for a sequence (per-beam calibration
errors, mounting height and pitch). The effects applied to every return live here too:
range noise that grows with range and incidence, dropouts of weak returns (dark or grazing
surfaces, far ranges, weather), mixed pixels at depth edges and the reported intensity.

Sweep timing: the head turns clockwise seen from above (as Velodyne and Ouster units do),
starting and ending behind the vehicle, so that it faces forward (+x) at the middle of the
sweep, the frame's timestamp (as in KITTI, where the cameras fire when the lidar faces
forward). Column ``c`` of ``C`` looks at azimuth ``pi - (c + 0.5) 2 pi / C`` and fires at
``(c + 0.5) / C - 0.5`` sweeps from the frame's time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    name: str
    description: str
    elevation_deg: tuple          # (B,) beam elevations, top to bottom
    columns: int                  # azimuth steps a sweep
    max_range: float              # m
    min_range: float              # m (returns closer than this are not reported)
    range_noise: float            # m, one sigma at short range and normal incidence
    noise_per_100m: float         # m of extra sigma per 100 m of range
    divergence_mrad: float        # beam footprint: sets how wide mixed pixels spread
    sensitivity: float            # weakest reflectance x cos / (range/100)^2 still seen

    @property
    def beams(self) -> int:
        return len(self.elevation_deg)


def _hdl64_elevations() -> tuple:
    # Two blocks as on the HDL-64E: 32 upper lasers at about 1/3 deg, 32 lower at 1/2 deg.
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.33, 32)
    return tuple(float(v) for v in np.r_[upper, lower])


def _uniform(top: float, bottom: float, beams: int) -> tuple:
    return tuple(float(v) for v in np.linspace(top, bottom, beams))


SENSORS = {
    "vlp16": SensorModel("vlp16", "16 beams, +15 to -15 deg, 1800 columns, 100 m (VLP-16-like)",
                         _uniform(15.0, -15.0, 16), 1800, 100.0, 1.0, 0.025, 0.01, 3.0, 0.004),
    "hdl32": SensorModel("hdl32", "32 beams, +10.67 to -30.67 deg, 2170 columns, 100 m "
                         "(HDL-32E-like)", _uniform(10.67, -30.67, 32), 2170, 100.0, 1.0,
                         0.02, 0.01, 2.8, 0.004),
    "hdl64": SensorModel("hdl64", "64 beams in two blocks, +2 to -24.3 deg, 2000 columns, "
                         "120 m (HDL-64E-like, as in KITTI)", _hdl64_elevations(), 2000, 120.0,
                         2.5, 0.015, 0.01, 2.0, 0.002),
    "os64": SensorModel("os64", "64 beams, +16.6 to -16.6 deg, 1024 columns, 120 m "
                        "(OS1-64-like)", _uniform(16.6, -16.6, 64), 1024, 120.0, 1.0, 0.015,
                        0.015, 3.0, 0.003),
    "os128": SensorModel("os128", "128 beams, +22.5 to -22.5 deg, 1024 columns, 120 m "
                         "(OS1-128-like)", _uniform(22.5, -22.5, 128), 1024, 120.0, 1.0,
                         0.015, 0.015, 3.0, 0.003),
}


@dataclass
class MountedSensor:
    """One unit on one vehicle: the model, its true beam angles (nominal plus calibration
    error), per-beam range bias, and where it sits on the vehicle."""
    model: SensorModel
    columns: int
    elevation: np.ndarray         # (B,) rad, nominal (what the unit reports)
    elevation_true: np.ndarray    # (B,) rad, what its lasers really point at
    azimuth_offset: np.ndarray    # (B,) rad, true minus nominal
    range_bias: np.ndarray        # (B,) m
    height: float                 # m above the ground under the vehicle
    pitch: float                  # rad, nose down positive about the vehicle's y

    @property
    def beams(self) -> int:
        return len(self.elevation)

    def azimuth(self) -> np.ndarray:
        """(C,) nominal azimuth of every column (rad)."""
        c = np.arange(self.columns)
        return math.pi - (c + 0.5) * (2.0 * math.pi / self.columns)

    def column_time(self) -> np.ndarray:
        """(C,) firing time of every column in sweeps from the frame's time."""
        return (np.arange(self.columns) + 0.5) / self.columns - 0.5

    def directions(self, true: bool) -> np.ndarray:
        """(B, C, 3) unit ray directions in the sensor frame: the nominal ones (how the unit
        turns a range into a point) or the true ones (where its lasers point)."""
        az = self.azimuth()[None, :]
        if true:
            el, az = self.elevation_true[:, None], az + self.azimuth_offset[:, None]
        else:
            el = self.elevation[:, None]
        ce = np.cos(el)
        return np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az),
                                            np.sin(el) + 0 * az), -1)


def mount(model: SensorModel, rng: np.random.Generator, *, columns: int | None = None,
          height: float | None = None, pitch_deg: float | None = None,
          calibrated: bool = False) -> MountedSensor:
    """Draw one unit of ``model`` for a sequence: calibration errors of a few hundredths of
    a degree and a centimetre per beam (none with ``calibrated``), mounting height 1.4-2.2 m
    and pitch within +-2 deg unless given."""
    b = model.beams
    el = np.deg2rad(np.asarray(model.elevation_deg, dtype=np.float64))
    draw_h = rng.uniform(1.4, 2.2)
    draw_p = rng.normal(0.0, 0.8)
    err_el = rng.normal(0.0, math.radians(0.03), b)
    err_az = rng.normal(0.0, math.radians(0.05), b)
    bias = rng.normal(0.0, 0.01, b)
    if calibrated:
        err_el[:], err_az[:], bias[:] = 0.0, 0.0, 0.0
    return MountedSensor(model, int(columns or model.columns), el, el + err_el, err_az, bias,
                         float(draw_h if height is None else height),
                         math.radians(float(np.clip(draw_p, -2.0, 2.0)
                                            if pitch_deg is None else pitch_deg)))


def measure(sensor: MountedSensor, rng: np.random.Generator, dist: np.ndarray,
            cos_inc: np.ndarray, refl: np.ndarray, weather: float):
    """Turn true hit distances (B, C) into measured ranges and intensities.

    ``dist`` is inf where a ray hit nothing, ``cos_inc`` the cosine of the incidence angle
    and ``refl`` the surface's reflectance in [0, 1]. Returns ``(range, intensity)``, both
    (B, C), range NaN where no return is reported. Effects: range noise with sigma
    ``range_noise + noise_per_100m * r / 100``, growing as the footprint stretches at
    grazing incidence; a return is seen with a probability that falls off as ``refl * cos /
    (r/100)^2`` nears the sensor's sensitivity; ``weather`` (0-0.9) drops about that share
    of the returns at 25 m, fewer of the near ones and more of the far ones; mixed pixels at
    depth edges.
    """
    m = sensor.model
    finite = np.isfinite(dist)
    r = np.where(finite, dist, 0.0)
    cos_inc = np.clip(cos_inc, 0.02, 1.0)
    sigma = (m.range_noise + m.noise_per_100m * r / 100.0) * \
        np.minimum(1.0 / cos_inc, 6.0) ** 0.5
    noisy = r + sigma * rng.standard_normal(r.shape) + sensor.range_bias[:, None]
    power = refl * cos_inc / np.maximum(r / 100.0, 0.05) ** 2
    p_seen = 1.0 / (1.0 + (m.sensitivity / np.maximum(power, 1e-9)) ** 2)
    p_seen *= (1.0 - weather) ** (0.5 + r / 50.0)   # about that share lost at 25 m
    seen = finite & (rng.random(r.shape) < p_seen) & (r < m.max_range) & (r > m.min_range)
    noisy = _mixed_pixels(sensor, rng, np.where(seen, noisy, np.nan))
    intensity = np.clip(refl * (0.35 + 0.65 * cos_inc) *
                        np.exp(rng.normal(0.0, 0.08, r.shape)), 0.0, 0.99)
    return noisy, intensity


def _mixed_pixels(sensor: MountedSensor, rng: np.random.Generator, rng_img: np.ndarray):
    """Where neighbouring columns of a beam see ranges far apart (a depth edge), the beam's
    footprint straddles both surfaces and the unit reports a range between them, a point
    in mid-air, for some of the edge's returns."""
    left = np.roll(rng_img, 1, axis=1)
    with np.errstate(invalid="ignore"):
        edge = np.abs(rng_img - left) > 0.6
    mix = edge & (rng.random(rng_img.shape) < 0.35)
    w = rng.random(rng_img.shape)
    return np.where(mix, w * rng_img + (1.0 - w) * left, rng_img)
