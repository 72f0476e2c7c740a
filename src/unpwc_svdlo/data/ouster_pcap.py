"""An Ouster recording: a ``.pcap`` of the sensor's UDP packets and the sensor's metadata
JSON, through ``ouster-sdk`` (``pip install 'unpwc_svdlo[ouster]'``).

```
drive.pcap        the packets (one sensor)
drive.json        its metadata (the sensor's, as the SDK or Ouster Studio saves it);
                  taken from beside the pcap when not named
```

Each lidar frame (one rotation) becomes a scan: the pixels with a return (range > 0, of
columns the sensor marked valid) as ``x, y, z`` in metres in the sensor frame (the SDK's
lookup table, without extrinsics), and the ``REFLECTIVITY`` field (else ``SIGNAL``, else 0)
as intensity. ``timestamps``: each frame's first valid column's timestamp in seconds (the
packets' capture time where the sensor sent none); ``point_times``: each point's column
timestamp relative to it. Opening indexes the pcap and reads every frame once.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from unpwc_svdlo.data.recording import Recording

__all__ = ["OusterPcapSequence"]

INSTALL = "pip install 'unpwc_svdlo[ouster]' (or pip install ouster-sdk)"


def _sdk():
    try:
        from ouster.sdk import core, pcap
    except ImportError as err:
        raise ImportError(f"reading Ouster pcaps needs ouster-sdk: {INSTALL}") from err
    return core, pcap


class OusterPcapSequence(Recording):
    """``OusterPcapSequence("drive.pcap", meta="drive.json")``; see the module docstring."""

    def __init__(self, path: str | os.PathLike, meta: str | os.PathLike | None = None):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such pcap file")
        if meta is None:
            meta = path.with_suffix(".json")
            if not meta.is_file():
                raise FileNotFoundError(f"{path}: no metadata JSON named, and no {meta.name} "
                                        f"beside it (pass meta=..., --meta)")
        self.meta = Path(meta)
        if not self.meta.is_file():
            raise FileNotFoundError(f"{self.meta}: no such metadata file")
        self._init_recording(path, path.stem)
        core, _ = _sdk()
        try:
            self.sensor_info = core.SensorInfo(self.meta.read_text())
        except (RuntimeError, ValueError, UnicodeDecodeError) as err:
            raise ValueError(f"{self.meta}: not Ouster sensor metadata ({err})") from None
        self._lut = core.XYZLut(self.sensor_info)
        self._lock = threading.Lock()
        self._source = self._open(index=True)
        try:
            n = len(self._source)
        except RuntimeError as err:
            raise ValueError(f"{path}: cannot index the packets ({err})") from None
        if n == 0:
            raise ValueError(f"{path}: no lidar frames for the sensor of {self.meta.name} (do "
                             f"the two belong together?)")
        self._stamps_ns = np.array([self._stamp_ns(self._lidar_frame(self._source[k], k))
                                    for k in range(n)], dtype=np.int64)
        self.timestamps = self._stamps_ns * 1e-9

    def _open(self, index: bool):
        _, pcap = _sdk()
        try:
            return pcap.PcapFrameSetSource(str(self.path), meta=[str(self.meta)], index=index)
        except RuntimeError as err:
            raise ValueError(f"{self.path}: not a readable pcap of this sensor "
                             f"({' '.join(str(err).split())})") from None

    def _lidar_frame(self, frames, k: int):
        frame = frames[0] if len(frames) else None
        if frame is None:
            raise ValueError(f"{self.path}: frame {k} holds no lidar data")
        return frame

    @staticmethod
    def _valid(frame) -> np.ndarray:
        return (np.asarray(frame.status) & 1).astype(bool)

    def _stamp_ns(self, frame) -> int:
        ts = np.asarray(frame.timestamp)[self._valid(frame)]
        if ts.size and ts[0] != 0:
            return int(ts[0])
        return int(frame.get_first_valid_packet_timestamp())

    def _decode(self, frame, k: int):
        core, _ = _sdk()
        where = f"{self.path}: frame {k}"
        if core.ChanField.RANGE not in frame.fields:
            raise ValueError(f"{where}: no RANGE field (fields: {', '.join(frame.fields)})")
        rng = np.asarray(frame.field(core.ChanField.RANGE))
        h, w = rng.shape
        keep = (rng > 0) & self._valid(frame)[None, :]
        xyz = np.asarray(self._lut(frame)).reshape(h, w, 3)[keep]
        name = next((f for f in (core.ChanField.REFLECTIVITY, core.ChanField.SIGNAL)
                     if f in frame.fields), None)
        scan = np.zeros((len(xyz), 4), dtype=np.float32)
        scan[:, :3] = xyz
        if name is not None:
            scan[:, 3] = np.asarray(frame.field(name))[keep]
        if not np.isfinite(scan).all():
            raise ValueError(f"{where}: non-finite points")
        cols = np.broadcast_to(np.asarray(frame.timestamp, dtype=np.int64)[None, :], (h, w))
        return scan, (cols[keep] - self._stamps_ns[k]) * 1e-9

    def _frame(self, k: int):
        with self._lock:
            frame = self._lidar_frame(self._source[k], k)
            return self._decode(frame, k)

    def _stream(self):
        source = self._open(index=False)
        try:
            for k, frames in enumerate(source):
                if k >= len(self):
                    return
                yield k, (lambda f=frames, i=k: self._decode(self._lidar_frame(f, i), i))
        finally:
            source.close()
