"""Frame access for recordings whose frames are messages of one container (a ROS bag, an
MCAP file, an Ouster pcap) rather than files of their own.

A :class:`Recording` is indexed when opened: subclasses set ``timestamps`` and whatever
they need to find frame ``k`` again, and implement :meth:`Recording._frame` (one frame, by
random access) and :meth:`Recording._stream` (every frame in order, in one pass over the
container). Iteration and ``scans()`` take the one pass; ``seq[i]`` the random access.

Every problem of the input is a ``ValueError`` (``FileNotFoundError`` for a missing path)
whose message starts with the recording's path. A frame that cannot be decoded is, with
``scans(unreadable="mark")``, an :class:`~unpwc_svdlo.data.base.UnreadableScan` naming the
recording, and the pass goes on; an error of the container itself (a truncated file) ends
it.
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from unpwc_svdlo.data.base import ScanList, UnreadableScan, frame_index

__all__ = ["Recording"]

# A frame's scan (N, 4) float32 and its points' times (N,) float64 s or None.
Frame = tuple[np.ndarray, "np.ndarray | None"]


class Recording(ScanList, abc.ABC):
    """Base of the recording readers; satisfies :class:`~unpwc_svdlo.data.base.Sequence`.

    ``Tr`` is the identity, ``poses`` and ``poses_cam`` are None (recordings carry no
    ground truth). :meth:`point_times` gives each point's firing time where the recording
    has one.
    """

    path: Path

    def _init_recording(self, path: Path, name: str) -> None:
        self.path, self.name = path, name
        self.Tr = np.eye(4)
        self.poses = self.poses_cam = None

    def _set_index(self, stamps: list[float | None], logged_ns: list[int]) -> None:
        """Timestamps and the keys of random access from the indexing pass: each frame's
        header stamp (s; None for a message that cannot be decoded, a bad frame of its own)
        and log time (ns, non-decreasing). ``timestamps`` are the stamps, or the log times
        where any stamp is zero (unset by the driver): ``time_source``; a bad frame takes
        its log time either way."""
        if not logged_ns:
            raise ValueError(f"{self.path}: topic {self.topic!r} holds no messages")
        self._logged = np.array(logged_ns, dtype=np.int64)
        # Which of the messages logged in the same nanosecond frame k is.
        self._nth = np.arange(len(logged_ns)) - np.searchsorted(self._logged, self._logged)
        logged = self._logged * 1e-9
        known = np.array([t is not None for t in stamps])
        header = np.array([0.0 if t is None else t for t in stamps], dtype=np.float64)
        self.time_source = "header" if np.all(header[known] != 0) else "log time"
        self.timestamps = np.where(known, header, logged) if self.time_source == "header" \
            else logged

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._frame(frame_index(i, len(self)))[0]

    def point_times(self, i: int) -> np.ndarray | None:
        """(N,) float64: when each point of ``seq[i]`` was fired, in seconds relative to
        ``timestamps[i]`` (negative before it), in the order of the scan's rows; None when
        the recording has no per-point times. For deskewing."""
        return self._frame(frame_index(i, len(self)))[1]

    def timed_scans(self) -> Iterator[Frame]:
        """Yield ``(scan, point times or None)`` of every frame in order, in one pass."""
        for _, decode in self._stream():
            yield decode()

    def _scans(self, mark: bool) -> Iterator[np.ndarray | UnreadableScan]:
        for _, decode in self._stream():
            if not mark:
                yield decode()[0]
                continue
            try:
                scan = decode()[0]
            except (OSError, ValueError) as err:
                scan = UnreadableScan(self.path, err)
            yield scan

    def lazy_scans(self) -> None:
        """None: a recording's frames are decoded from one reader, in order (``scans``)."""
        return None

    @abc.abstractmethod
    def _frame(self, k: int) -> Frame:
        """Frame ``k`` (0 <= k < len) read on its own."""

    @abc.abstractmethod
    def _stream(self) -> Iterator[tuple[int, Callable[[], Frame]]]:
        """Yield ``(k, decode)`` for every frame in order; ``decode()`` gives the frame or
        raises ``ValueError`` for that frame alone."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, {len(self)} frames)"
