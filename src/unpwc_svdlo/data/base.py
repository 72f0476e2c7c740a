"""The sequence contract and the frame access the readers share.

A sequence is a lazily read list of scans with per-frame timestamps and, when ground
truth exists, per-frame poses in the lidar frame. Every dataset class (one per file:
:mod:`.kitti`, :mod:`.folder`, :mod:`.ford`, :mod:`.apollo`, and the recordings of
:mod:`.recording`: :mod:`.rosbag`, :mod:`.mcap_file`, :mod:`.ouster_pcap`) satisfies
:class:`Sequence`. The readers import this module; :mod:`.registry` (``dataset``,
``open_sequence``) imports the readers.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Callable, Iterator, Protocol, runtime_checkable

import numpy as np

from unpwc_svdlo.data.poses import parse_numbers
from unpwc_svdlo.data.scans import read_scan

__all__ = ["LazyScan", "Sequence", "ScanList", "UnreadableScan", "frame_index", "read_times"]

UNREADABLE = ("raise", "mark")


@runtime_checkable
class Sequence(Protocol):
    """What every dataset reader offers.

    ``seq[i]`` is the (N, 4) float32 scan of frame ``i`` (read on access; negative
    indices allowed); ``timestamps`` (K,) float64 seconds; ``Tr`` (4, 4) float64 maps
    lidar to the frame ``poses_cam`` is given in (identity where the dataset has no
    camera frame); ``poses`` (K, 4, 4) float64 lidar-frame poses of each scan in the
    frame of the world, or ``None`` without ground truth; ``poses_cam`` the poses as
    the dataset ships them (KITTI: cam0), or ``None``.
    ``scans(unreadable="mark")`` iterates as ``iter(seq)`` does, but yields an
    :class:`UnreadableScan` for a file its reader refuses and goes on.
    """

    name: str
    timestamps: np.ndarray
    Tr: np.ndarray
    poses: np.ndarray | None
    poses_cam: np.ndarray | None

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> np.ndarray: ...

    def __iter__(self) -> Iterator[np.ndarray]: ...

    def scans(self, unreadable: str = "raise") -> Iterator[np.ndarray | UnreadableScan]: ...

    def pairs(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]: ...


class ScanList:
    """Frame access over a list of scan files; the dataset classes derive from it."""

    files: list[Path]

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._read(self.files[frame_index(i, len(self.files))])

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.scans()

    def scans(self, unreadable: str = "raise") -> Iterator[np.ndarray | UnreadableScan]:
        """Yield every frame's scan in order. ``unreadable="raise"`` (as iterating the
        sequence does): a file the reader refuses raises its error, which ends the
        iteration. ``"mark"``: such a file (the reader's ``ValueError`` or ``OSError``)
        yields an :class:`UnreadableScan` in its place and the iteration goes on, for a
        consumer that handles bad frames one by one (``Odometry.run``)."""
        if unreadable not in UNREADABLE:
            raise ValueError(f"scans: unreadable must be one of {UNREADABLE}, got "
                             f"{unreadable!r}")
        return self._scans(unreadable == "mark")

    def _scans(self, mark: bool) -> Iterator[np.ndarray | UnreadableScan]:
        for f in self.files:
            if not mark:
                yield self._read(f)
                continue
            try:
                scan = self._read(f)
            except (OSError, ValueError) as err:
                scan = UnreadableScan(f, err)
            yield scan

    def lazy_scans(self) -> Iterator["LazyScan"] | None:
        """Every frame in order as a :class:`LazyScan`, read when its ``read()`` is called
        (from any thread, so that several frames can be read at once: ``Odometry.run``'s
        staged runner does); None where the frames can only be read one after the other."""
        return (LazyScan(functools.partial(self._read, f), f) for f in self.files)

    def _read(self, path: Path) -> np.ndarray:
        """One frame's (N, 4) float32 scan; a dataset with its own format overrides this."""
        return read_scan(path)

    def pairs(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Yield ``(i, scan_i, scan_i+1)`` for i = 0 .. K-2, reading each scan once."""
        it = iter(self)
        prev = next(it, None)
        for i, cur in enumerate(it):
            yield i, prev, cur
            prev = cur

    def __repr__(self) -> str:
        gt = "with" if getattr(self, "poses", None) is not None else "without"
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, {gt} poses)"

    def _check_counts(self, where) -> None:
        k = len(self.files)
        if len(self.timestamps) != k:
            raise ValueError(f"{where}: {len(self.timestamps)} timestamps for {k} scans")
        if self.poses is not None and len(self.poses) != k:
            raise ValueError(f"{where}: {len(self.poses)} poses for {k} scans")


def frame_index(i, k: int) -> int:
    """Frame ``i`` of a sequence of ``k`` frames as an index in ``0 .. k-1`` (negative
    indices count from the end); ``TypeError`` for a non-integer, ``IndexError`` outside."""
    if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
        raise TypeError(f"frame index must be an int, got {type(i).__name__}")
    if not -k <= i < k:
        raise IndexError(f"frame {i} out of range for a sequence of {k} frames")
    return int(i) % k


class LazyScan:
    """One frame of a sequence to be read later: ``read()`` gives its scan, or an
    :class:`UnreadableScan` where the reader refuses the file (its ``ValueError`` or
    ``OSError``), as ``scans(unreadable="mark")`` yields them."""

    __slots__ = ("_read", "path")

    def __init__(self, read: Callable[[], np.ndarray], path: str | os.PathLike):
        self._read, self.path = read, Path(path)

    def read(self) -> "np.ndarray | UnreadableScan":
        try:
            return self._read()
        except (OSError, ValueError) as err:
            return UnreadableScan(self.path, err)

    def __repr__(self) -> str:
        return f"LazyScan({str(self.path)!r})"


class UnreadableScan:
    """What :meth:`ScanList.scans` yields with ``unreadable="mark"`` for a scan file its
    reader refused: the file's ``path``, the reader's ``error`` and a one-line ``reason``."""

    __slots__ = ("path", "error")

    def __init__(self, path: str | os.PathLike, error: BaseException):
        self.path, self.error = Path(path), error

    @property
    def reason(self) -> str:
        """``could not read NAME: what the reader said`` (without its leading path)."""
        msg = " ".join(str(self.error).split()) or type(self.error).__name__
        msg = msg.removeprefix(f"{self.path}: ")
        return f"could not read {self.path.name}: {msg}"

    def __repr__(self) -> str:
        return f"UnreadableScan({str(self.path)!r}, {self.reason!r})"


def read_times(path: str | os.PathLike) -> np.ndarray:
    """A ``times.txt`` (one number of seconds a line) as (K,) float64."""
    path = Path(path)
    rows = [(n, ln) for n, ln in enumerate(path.read_text().splitlines(), 1) if ln.strip()]
    return np.array([parse_numbers(path, ln, n, 1)[0] for n, ln in rows], dtype=np.float64)
