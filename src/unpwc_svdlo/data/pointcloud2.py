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
    rows = [np.frombuffer(data, dtype=dt, count=int(msg.width), offset=r * row)
            for r in range(int(msg.height))] if n else []
    pts = np.concatenate(rows) if rows else np.zeros(0, dtype=dt)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    scan = np.zeros((int(keep.sum()), 4), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        scan[:, :3] = xyz[keep]
        name = next((c for c in INTENSITY_FIELDS if c in dt.names), None)
        if name is not None:
            scan[:, 3] = pts[name][keep]
    if not np.isfinite(scan).all():
        raise ValueError(f"{where}: intensities or coordinates beyond float32 (NaN or inf) "
                         f"at {int((~np.isfinite(scan).all(axis=1)).sum())} point(s)")
    return scan, _times(pts, keep, msg, where)


def _times(pts: np.ndarray, keep: np.ndarray, msg, where: str) -> np.ndarray | None:
    name = next((c for c in TIME_FIELDS if c in pts.dtype.names), None)
    if name is None:
        return None
    raw = pts[name][keep]
    t = raw.astype(np.float64)
    if not np.isfinite(t).all():
        raise ValueError(f"{where}: per-point time field {name!r} holds NaN or inf")
    if raw.dtype.kind in "iu" or (t.size and np.abs(t).max() > 1e15):
        t = t * 1e-9
    if t.size and np.abs(np.median(t)) > 1e6:
        t = t - stamp_seconds(msg.header.stamp)
    return t
