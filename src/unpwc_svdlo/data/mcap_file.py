"""A plain MCAP file (``.mcap`` without a ROS 2 bag's ``metadata.yaml``) through ``mcap``
and ``mcap-ros2-support`` (``pip install 'unpwc_svdlo[mcap]'``).

The frames are the ROS 2 (CDR-encoded) ``sensor_msgs/msg/PointCloud2`` messages of one
channel topic, in log-time order: the topic named, or else the file's only point-cloud
topic. Scans, per-point times and timestamps as for ROS bags
(:mod:`unpwc_svdlo.data.rosbag`): header stamps in seconds, the log times where a header
stamp is zero. A ROS 2 bag folder whose storage is MCAP (``metadata.yaml`` beside the
``.mcap``) is a :class:`~unpwc_svdlo.data.rosbag.RosbagSequence`.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from unpwc_svdlo.data.pointcloud2 import POINTCLOUD2, decode_cloud
from unpwc_svdlo.data.recording import Recording
from unpwc_svdlo.data.rosbag import choose_topic, header_stamp

__all__ = ["McapSequence"]

INSTALL = "pip install 'unpwc_svdlo[mcap]' (or pip install mcap mcap-ros2-support)"
# Schema names of a point cloud: ROS 2's, and ROS 1's as files converted from bags name it.
CLOUD_SCHEMAS = (POINTCLOUD2, "sensor_msgs/PointCloud2")


def _mcap():
    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError as err:
        raise ImportError(f"reading MCAP files needs mcap and mcap-ros2-support: "
                          f"{INSTALL}") from err
    return make_reader, DecoderFactory


class McapSequence(Recording):
    """``McapSequence("drive.mcap", topic="/points")``; see the module docstring."""

    def __init__(self, path: str | os.PathLike, topic: str | None = None):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such MCAP file")
        self._init_recording(path, path.stem)
        self._decoders = _mcap()[1]()
        with self._open() as reader:
            channels = self._channels(reader)
            topics = {t: name for t, (name, _) in channels.items()}
            self.topic = choose_topic(path, topics, topic, CLOUD_SCHEMAS)
            encoding = channels[self.topic][1]
            if encoding != "cdr":
                raise ValueError(f"{path}: topic {self.topic!r} is {encoding}-encoded; only "
                                 f"ROS 2 (cdr) messages are read from a plain MCAP file")
            stamps, logged = [], []
            for _, message, msg in self._messages(reader):
                stamps.append(header_stamp(msg))
                logged.append(message.log_time)
        self._set_index(stamps, logged)

    @contextlib.contextmanager
    def _open(self):
        """``with``: an MCAP reader of the file, the file closed on leaving."""
        make_reader = _mcap()[0]
        with open(self.path, "rb") as f:
            try:
                reader = make_reader(f, decoder_factories=[self._decoders])
            except Exception as err:  # noqa: BLE001 - the library's errors of a file not MCAP
                raise ValueError(f"{self.path}: not a readable MCAP file "
                                 f"({type(err).__name__}: {err})") from None
            yield reader

    def _channels(self, reader) -> dict[str, tuple[str, str]]:
        """{topic: (schema name, message encoding)} from the summary, or from reading the
        whole file where it has none."""
        try:
            summary = reader.get_summary()
            if summary is not None:
                return {c.topic: (summary.schemas[c.schema_id].name
                                  if c.schema_id in summary.schemas else "(no schema)",
                                  c.message_encoding) for c in summary.channels.values()}
            found = {}
            for schema, channel, _ in reader.iter_messages(log_time_order=False):
                found[channel.topic] = (schema.name if schema else "(no schema)",
                                        channel.message_encoding)
            return found
        except Exception as err:  # noqa: BLE001
            raise ValueError(f"{self.path}: not a readable MCAP file "
                             f"({type(err).__name__}: {err})") from None

    def _messages(self, reader, at: int | None = None, first: int = 0):
        """(k, message record, decode) of the topic's messages in log-time order (only those
        logged at ``at`` ns when given, the first of them frame ``first``); the container's
        errors as ValueError naming the file. ``decode()`` gives the decoded message or a
        ValueError for it alone."""
        kw = {} if at is None else {"starting_at": at, "ending_at": at}
        it = reader.iter_messages(topics=[self.topic], **kw)
        k = first
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - mcap's errors of a damaged file
                raise ValueError(f"{self.path}: the file is damaged or truncated "
                                 f"({type(err).__name__}: {err})") from None
            yield k, message, (lambda s=schema, c=channel, m=message, i=k:
                               self._decode(s, c, m, i))
            k += 1

    def _decode(self, schema, channel, message, k: int):
        where = f"{self.path}: message {k} on {self.topic}"
        if schema is None or schema.name not in CLOUD_SCHEMAS:
            raise ValueError(f"{where}: a {schema.name if schema else 'schemaless'} "
                             f"message, not a {POINTCLOUD2}")
        try:
            return self._decoders.decoder_for(channel.message_encoding, schema)(message.data)
        except Exception as err:  # noqa: BLE001 - any failure is a corrupt message
            raise ValueError(f"{where}: cannot decode the message "
                             f"({type(err).__name__}: {err})") from None

    def _frame(self, k: int):
        with self._open() as reader:
            same = list(self._messages(reader, int(self._logged[k]), k - int(self._nth[k])))
            if len(same) <= self._nth[k]:
                raise ValueError(f"{self.path}: message {k} on {self.topic} is gone (the "
                                 f"file changed since it was opened)")
            return decode_cloud(same[self._nth[k]][2](),
                                f"{self.path}: message {k} on {self.topic}")

    def _stream(self):
        with self._open() as reader:
            for k, _, msg in self._messages(reader):
                if k >= len(self):
                    return
                yield k, (lambda m=msg, i=k: decode_cloud(
                    m(), f"{self.path}: message {i} on {self.topic}"))
