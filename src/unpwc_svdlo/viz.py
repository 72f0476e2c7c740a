"""A live view of a run in the rerun viewer (``rerun-sdk``: the optional ``viz`` extra).

``unpwc-svdlo run --viz`` opens the viewer; ``--viz-save FILE.rrd`` writes the same
recording to a file (for a machine without a display: ``rerun FILE.rrd`` shows it later).
What is logged, in the lidar frame of frame 0 (x forward, y left, z up), on the timelines
``frame`` (the frame index) and ``time`` (the sequence's timestamps, s):

- ``world/scan``: each frame's scan as it was read, its points moved by the frame's
  estimated pose, coloured by intensity (by height where the scan has none);
- ``world/sensor``: the frame's pose, as a transform with axes;
- ``world/trajectory/NNNN``: the estimated positions so far as line strips of at most
  :data:`STRIP` frames each (so that re-logging the growing path costs a bounded amount a
  frame).

The hybrid mode's local map is not logged: :class:`~unpwc_svdlo.odometry.Odometry` builds it
in the newest frame's coordinates only when it registers, and exposes no map to read
without building it again. The viewer's visible time range (a 3D view's "visible time
range" setting) shows several scans at once instead.

Poses reach the viewer as :meth:`Odometry.run` finishes each frame, through its
``on_frame`` callback (``on_frame=lambda k, pose, info: viewer.frame_done(k, pose)``); the
scans from the iterable the run reads (:meth:`RunViewer.frames`). A
failure of the viewer ends the live view with a warning; it never stops the run.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import threading
import warnings
from pathlib import Path

import numpy as np

__all__ = ["INSTALL", "RunViewer", "available", "no_display"]

INSTALL = "pip install 'unpwc_svdlo[viz]' (or pip install rerun-sdk)"
STRIP = 500          # frames a trajectory line strip holds


def available() -> bool:
    """Whether rerun-sdk can be imported."""
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


def no_display() -> bool:
    """Whether this is a Linux machine without a display for the viewer's window (no
    ``DISPLAY`` or ``WAYLAND_DISPLAY``), where only a recording file can be written."""
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or
                                                     os.environ.get("WAYLAND_DISPLAY"))


def _viewer() -> str | None:
    """The rerun viewer executable: on PATH, else the one rerun-sdk installed beside this
    Python (a virtual environment that was not activated); None: let rerun search."""
    if shutil.which("rerun"):
        return None
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(beside) if beside.is_file() else None


def _colors(scan: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of a scan: its intensity (or its height, where every intensity
    is 0) scaled to the 1st-99th percentiles through matplotlib's turbo map."""
    from matplotlib import colormaps

    v = scan[:, 3] if scan.shape[1] > 3 and np.any(scan[:, 3]) else scan[:, 2]
    if v.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo, hi = np.percentile(v, [1, 99])
    v = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    return colormaps["turbo"](v, bytes=True)[:, :3]


class RunViewer:
    """Logs a run to rerun: ``spawn=True`` starts a viewer and streams to it, ``save=PATH``
    writes a recording file (both: both), ``stream=`` logs to a ready
    ``rerun.RecordingStream`` instead (a test's in-memory one). ``timestamps`` (K,) put the
    frames on the ``time`` timeline."""

    def __init__(self, name: str, *, spawn: bool = False, save: str | Path | None = None,
                 stream=None, timestamps=None):
        try:
            import rerun as rr
        except ImportError as err:
            raise ImportError(f"the live view needs rerun-sdk: {INSTALL}") from err
        self._rr = rr
        if stream is not None:
            self.rec = stream
        else:
            self.rec = rr.RecordingStream("unpwc-svdlo")
            self.rec.send_recording_name(name)
            sinks = []
            if spawn:                                 # the viewer, listening on its port
                rr.spawn(connect=False, recording=self.rec, executable_path=_viewer())
                sinks.append(rr.GrpcSink())
            if save is not None:
                Path(save).parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(save)))
            if not sinks:
                raise ValueError("RunViewer: give spawn=True, save=PATH or stream=")
            self.rec.set_sinks(*sinks)
        self.timestamps = None if timestamps is None else np.asarray(timestamps, np.float64)
        self._pending: dict[int, np.ndarray | None] = {}
        self._read = 0
        self._lock = threading.Lock()
        self._path: list[np.ndarray] = []
        self.enabled = True
        self.logged = 0
        self._guard(lambda: self.rec.log("world", rr.ViewCoordinates.FLU, static=True))

    def frames(self, frames):
        """Yield ``frames`` as they are, keeping each numpy scan until its pose arrives
        (anything else, an unreadable file's marker or a torch scan, is not drawn)."""
        for scan in frames:
            with self._lock:
                self._pending[self._read] = scan if isinstance(scan, np.ndarray) else None
                self._read += 1
            yield scan

    def frame_done(self, index: int, pose) -> None:
        """Log frame ``index`` with its (4, 4) pose (numpy or torch)."""
        with self._lock:
            scan = self._pending.pop(index, None)
        if self.enabled:
            pose = np.asarray(pose.cpu() if hasattr(pose, "cpu") else pose, dtype=np.float64)
            self._guard(lambda: self._log(index, pose, scan))

    def _log(self, k: int, pose: np.ndarray, scan: np.ndarray | None) -> None:
        rr, rec = self._rr, self.rec
        rec.set_time("frame", sequence=k)
        if self.timestamps is not None and k < len(self.timestamps):
            rec.set_time("time", duration=float(self.timestamps[k]))
        rec.log("world/sensor", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
                rr.TransformAxes3D(1.0))
        if scan is not None:
            pts = scan[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
            rec.log("world/scan", rr.Points3D(pts.astype(np.float32), colors=_colors(scan),
                                              radii=0.03))
        block = self.logged // STRIP
        if self.logged and self.logged % STRIP == 0:
            self._path = self._path[-1:]     # a new strip starts where the last one ends
        self._path.append(pose[:3, 3].copy())
        rec.log(f"world/trajectory/{block:04d}",
                rr.LineStrips3D([np.array(self._path)], radii=0.05, colors=[(230, 40, 40)]))
        self.logged += 1

    def _guard(self, work) -> None:
        try:
            work()
        except Exception as err:  # noqa: BLE001 - the view must not stop the run
            self.enabled = False
            warnings.warn(f"live view stopped: {type(err).__name__}: {err}", stacklevel=3)

    def close(self) -> None:
        """Flush what was logged (a file sink is complete after this)."""
        with contextlib.suppress(Exception):
            self.rec.flush()
        with contextlib.suppress(Exception):
            self.rec.disconnect()
