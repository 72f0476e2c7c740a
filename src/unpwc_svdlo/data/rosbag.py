"""ROS 1 bags and ROS 2 bag folders (SQLite ``.db3`` or ``.mcap`` storage) through
``rosbags`` (pure Python, no ROS install: ``pip install 'unpwc_svdlo[ros]'``).

```
my_run.bag                       ROS 1: one file
my_run/metadata.yaml             ROS 2: a folder with its metadata and storage files
my_run/my_run_0.db3 | .mcap
```

The frames are the ``sensor_msgs/PointCloud2`` messages of one topic, in the order they were
recorded: the topic named, or else the bag's only point-cloud topic. Each message becomes
a scan as :mod:`unpwc_svdlo.data.pointcloud2` describes (x, y, z, intensity where present,
per-point times kept for :meth:`~unpwc_svdlo.data.recording.Recording.point_times`).
``timestamps`` are the messages' header stamps in seconds; where any header stamp is zero
(a driver that leaves it unset) all frames take the time the message was recorded instead
(``time_source`` says which). Opening reads the topic once, for the stamps; iteration
reads it again in one pass.

A plain ``.mcap`` file without ``metadata.yaml`` is read by
:class:`~unpwc_svdlo.data.mcap_file.McapSequence`.
"""

from __future__ import annotations

import contextlib
import functools
import os
from pathlib import Path

from unpwc_svdlo.data.pointcloud2 import POINTCLOUD2, decode_cloud, stamp_seconds
from unpwc_svdlo.data.recording import Recording

__all__ = ["RosbagSequence", "bag_name", "choose_topic", "header_stamp"]

INSTALL = "pip install 'unpwc_svdlo[ros]' (or pip install rosbags)"


def bag_name(path: Path) -> str:
    """The sequence name of a bag: the file's stem or the folder's name."""
    return path.stem if path.is_file() else path.name


def choose_topic(where, topics: dict[str, str], topic: str | None, wanted=(POINTCLOUD2,)
                 ) -> str:
    """The point-cloud topic to read from ``topics`` ({name: message type}): ``topic``
    when given (it must exist and be a point cloud), else the only point-cloud topic.
    Every other case is one ``ValueError`` naming ``where`` and the point-cloud topics."""
    clouds = sorted(t for t, typ in topics.items() if typ in wanted)
    listed = ", ".join(clouds) or "none"
    if topic is not None:
        if topic not in topics:
            raise ValueError(f"{where}: no topic {topic!r} (point-cloud topics: {listed})")
        if topics[topic] not in wanted:
            raise ValueError(f"{where}: topic {topic!r} holds {topics[topic]}, not "
                             f"{POINTCLOUD2} (point-cloud topics: {listed})")
        return topic
    if len(clouds) == 1:
        return clouds[0]
    if not clouds:
        others = ", ".join(f"{t} ({typ})" for t, typ in sorted(topics.items())) or "none"
        raise ValueError(f"{where}: no {POINTCLOUD2} topic (topics: {others})")
    raise ValueError(f"{where}: {len(clouds)} point-cloud topics ({listed}); name one "
                     f"(topic=..., --topic)")


def header_stamp(decode) -> float | None:
    """The header stamp (s) of the message ``decode()`` gives, None if it cannot be
    decoded (the frame is then a bad frame when read)."""
    try:
        return stamp_seconds(decode().header.stamp)
    except (ValueError, AttributeError):
        return None


@functools.lru_cache(maxsize=1)
def _rosbags():
    """rosbags' reader, its error, and the message types of bags that carry none (old
    ROS 2 bags), built once."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError as err:
        raise ImportError(f"reading ROS bags needs rosbags: {INSTALL}") from err
    return AnyReader, AnyReaderError, get_typestore(Stores.ROS2_HUMBLE)


class RosbagSequence(Recording):
    """``RosbagSequence("run.bag")``, ``RosbagSequence("run_folder/", topic="/points")``."""

    def __init__(self, path: str | os.PathLike, topic: str | None = None):
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such bag file or folder")
        if path.is_file() and (path.parent / "metadata.yaml").is_file() and \
                path.suffix.lower() in (".db3", ".mcap"):
            path = path.parent                # a ROS 2 bag's storage file: its folder
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            raise ValueError(f"{path}: no metadata.yaml, so not a ROS 2 bag folder (a ROS 1 "
                             f"bag is one .bag file; a plain .mcap file opens on its own)")
        if path.is_file() and path.suffix.lower() == ".mcap":
            raise ValueError(f"{path}: a plain MCAP file without metadata.yaml; open it with "
                             f"McapSequence (dataset 'mcap')")
        self._init_recording(path, bag_name(path))
        stamps, logged = [], []
        with self._open() as reader:
            topics = {t: info.msgtype for t, info in reader.topics.items()}
            self.topic = choose_topic(path, topics, topic)
            for k, (conn, log_ns, raw) in enumerate(self._messages(reader)):
                stamps.append(header_stamp(lambda: self._decode(reader, conn, raw, k)))
                logged.append(log_ns)
        self._set_index(stamps, logged)

    def _open(self):
        """The bag's AnyReader, open, as a context manager that closes it."""
        AnyReader, AnyReaderError, store = _rosbags()
        try:
            reader = AnyReader([self.path], default_typestore=store)
            reader.open()
        except AnyReaderError as err:
            raise ValueError(f"{self.path}: not a readable ROS bag "
                             f"({' '.join(str(err).split())})") from None
        return contextlib.closing(reader)

    def _messages(self, reader, start: int | None = None, stop: int | None = None):
        """(connection, log time ns, raw bytes) of the topic's messages in recorded order;
        the container's errors as ValueError naming the bag."""
        conns = [c for c in reader.connections if c.topic == self.topic]
        it = reader.messages(conns, start=start, stop=stop)
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - rosbags' many errors of a damaged file
                raise ValueError(f"{self.path}: the bag is damaged or truncated "
                                 f"({type(err).__name__}: {err})") from None
            yield item

    def _decode(self, reader, conn, raw, k: int):
        where = f"{self.path}: message {k} on {self.topic}"
        if conn.msgtype != POINTCLOUD2:
            raise ValueError(f"{where}: a {conn.msgtype}, not a {POINTCLOUD2}")
        try:
            return reader.deserialize(raw, conn.msgtype)
        except Exception as err:  # noqa: BLE001 - any failure is a corrupt message to the user
            raise ValueError(f"{where}: cannot decode the message "
                             f"({type(err).__name__}: {err})") from None

    def _frame(self, k: int):
        t = int(self._logged[k])
        with self._open() as reader:
            # A window one nanosecond wider than the log time: rosbags' MCAP storage skips
            # a chunk whose last message is logged exactly at the window's start.
            same = [m for m in self._messages(reader, start=t - 1, stop=t + 1) if m[1] == t]
            if len(same) <= self._nth[k]:
                raise ValueError(f"{self.path}: message {k} on {self.topic} is gone (the "
                                 f"bag changed since it was opened)")
            conn, _, raw = same[self._nth[k]]
            return self._cloud(reader, conn, raw, k)

    def _cloud(self, reader, conn, raw, k: int):
        msg = self._decode(reader, conn, raw, k)
        return decode_cloud(msg, f"{self.path}: message {k} on {self.topic}")

    def _stream(self):
        with self._open() as reader:
            for k, (conn, _, raw) in enumerate(self._messages(reader)):
                if k >= len(self):
                    return
                yield k, (lambda c=conn, r=raw, i=k: self._cloud(reader, c, r, i))
