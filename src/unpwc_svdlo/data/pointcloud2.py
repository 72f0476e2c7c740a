"""``sensor_msgs/PointCloud2`` messages to scans, for the ROS bag and MCAP readers.

A PointCloud2 is a table of ``height * width`` points of ``point_step`` bytes each, its
columns described by ``fields`` (name, byte offset, datatype, count). This module turns a
decoded message (a ``rosbags`` message, or one ``mcap-ros2-support`` decoded: anything with
those attributes) into the reader contract's ``(N, 4)`` float32 ``x, y, z, intensity`` scan
and, where the cloud has a per-point time field, each point's time.

- **Points kept**: those whose ``x, y, z`` are all finite and not all zero. ROS drivers mark
  a pixel without a return by NaN (clouds with ``is_dense`` false) or by the origin (Ouster's
  organised clouds); neither is a measurement.
- **Intensity**: the first field of :data:`INTENSITY_FIELDS` present, in the recording's own
  units (0-255 for Velodyne, the signal count for Ouster); 0 where there is none. A
  non-finite intensity of a kept point makes the message unreadable.
- **Per-point time** (:data:`TIME_FIELDS`, the first present): seconds relative to the
  message's header stamp, float64. Integer fields are nanoseconds (Ouster's ``t``, Livox's
  ``offset_time``), float fields seconds (Velodyne's ``time``) unless they exceed 1e15,
  which only nanoseconds since 1970 do; a field whose values lie more than 1e6 s from zero
  holds absolute times (Hesai's ``timestamp``), and the header stamp is subtracted.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INTENSITY_FIELDS", "POINTCLOUD2", "TIME_FIELDS", "decode_cloud", "stamp_seconds"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
INTENSITY_FIELDS = ("intensity", "reflectivity", "reflectance", "i", "remission")
TIME_FIELDS = ("t", "time", "timestamp", "time_stamp", "offset_time", "time_offset")
# sensor_msgs/PointField datatypes
_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` (ROS 2: ``sec``, ``nanosec``; ROS 1 as rosbags reads
    it: the same names) as float64 seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _dtype(msg, where: str) -> np.dtype:
    """The numpy record type of one point: every named single-element field at its offset."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _TYPES:
            raise ValueError(f"{where}: field {f.name!r} has unknown PointField datatype "
                             f"{f.datatype}")
        if f.name in names or not f.name or f.count != 1:
            continue                      # padding, duplicates and arrays are not read
        size = np.dtype(_TYPES[f.datatype]).itemsize
        if f.offset < 0 or f.offset + size > msg.point_step:
            raise ValueError(f"{where}: field {f.name!r} at byte {f.offset} does not fit a "
                             f"point of {msg.point_step} bytes")
        names.append(f.name)
        formats.append(order + _TYPES[f.datatype])
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": msg.point_step})


def decode_cloud(msg, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``(scan (N, 4) float32, point times (N,) float64 seconds or None)`` of a decoded
    PointCloud2 (see the module docstring). ``where`` names the message in errors
    (``"FILE: message K on TOPIC"``); every problem is a ``ValueError`` starting with it."""
    dt = _dtype(msg, where)
    for need in "xyz":
        if need not in dt.names:
            have = ", ".join(dt.names) or "none"
            raise ValueError(f"{where}: the cloud has no field {need!r} (fields: {have})")
    n = int(msg.height) * int(msg.width)
    row = int(msg.row_step) if msg.height > 1 else n * msg.point_step
    if msg.point_step <= 0 or row < int(msg.width) * msg.point_step:
        raise ValueError(f"{where}: point_step {msg.point_step} and row_step {msg.row_step} "
                         f"do not hold {msg.width} points a row")
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    need = row * (int(msg.height) - 1) + int(msg.width) * msg.point_step if n else 0
    if data.size < need:
        raise ValueError(f"{where}: {data.size} bytes of point data, {need} needed for "
                         f"{msg.height} x {msg.width} points")
    # One strided view of every point, rows padded to row_step or not.
    pts = np.ndarray((int(msg.height), int(msg.width)), dtype=dt, buffer=data,
                     strides=(row, msg.point_step)).reshape(-1) if n else np.zeros(0, dt)
    x, y, z = pts["x"], pts["y"], pts["z"]
    with np.errstate(invalid="ignore"):
        keep = (np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
                & ((x != 0) | (y != 0) | (z != 0)))
    every = bool(keep.all())
    scan = np.zeros((n if every else int(keep.sum()), 4), dtype=np.float32)
    name = next((c for c in INTENSITY_FIELDS if c in dt.names), None)
    with np.errstate(over="ignore", invalid="ignore"):
        for j, col in enumerate((x, y, z) if name is None else (x, y, z, pts[name])):
            scan[:, j] = col if every else col[keep]
    # The kept coordinates are finite, but wider types may exceed float32; an intensity
    # may be anything.
    check = ([0, 1, 2] if any(c.dtype.itemsize > 4 for c in (x, y, z)) else []) + \
        ([3] if name is not None else [])
    if check and not np.isfinite(scan[:, check]).all():
        count = int((~np.isfinite(scan)).any(axis=1).sum())
        raise ValueError(f"{where}: intensities or coordinates beyond float32 (NaN or inf) "
                         f"at {count} point(s)")
    return scan, _times(pts, None if every else keep, msg, where)


def _times(pts: np.ndarray, keep: np.ndarray | None, msg, where: str) -> np.ndarray | None:
    """The points' times (``keep``: the points kept, None for all) as the module docstring
    says, or None without a time field."""
    name = next((c for c in TIME_FIELDS if c in pts.dtype.names), None)
    if name is None:
        return None
    raw = pts[name] if keep is None else pts[name][keep]
    t = raw.astype(np.float64)
    if raw.dtype.kind == "f" and not np.isfinite(t).all():
        raise ValueError(f"{where}: per-point time field {name!r} holds NaN or inf")
    if raw.dtype.kind in "iu" or (t.size and max(abs(t.min()), abs(t.max())) > 1e15):
        t *= 1e-9
    # The middle point's time tells absolute from relative (both ends could be outliers).
    if t.size and abs(t[t.size // 2]) > 1e6:
        t -= stamp_seconds(msg.header.stamp)
    return t
