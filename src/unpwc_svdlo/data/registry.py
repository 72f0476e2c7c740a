"""The dataset registry: every reader by name (:func:`dataset`) and :func:`open_sequence`,
which tells a KITTI layout, a recording and a folder of scans apart.

This module sits above the readers (one file and one class each, every one satisfying
:class:`~unpwc_svdlo.data.base.Sequence`) and imports them; they import only
:mod:`.base` and the file-format modules below it, never this one.
"""

from __future__ import annotations

import os
from pathlib import Path

from unpwc_svdlo.data.apollo import ApolloSouthBaySequence
from unpwc_svdlo.data.base import Sequence
from unpwc_svdlo.data.folder import FolderSequence
from unpwc_svdlo.data.ford import FordCampusSequence
from unpwc_svdlo.data.kitti import KittiSequence, seq_name
from unpwc_svdlo.data.mcap_file import McapSequence
from unpwc_svdlo.data.ouster_pcap import OusterPcapSequence
from unpwc_svdlo.data.rosbag import RosbagSequence

__all__ = ["DATASETS", "READERS", "RECORDINGS", "dataset", "open_sequence", "recording_kind"]

# Every reader by its name; the optional libraries a reader needs are imported when it
# opens a path, so this table costs no optional import.
READERS = {"kitti": KittiSequence, "folder": FolderSequence, "ford": FordCampusSequence,
           "apollo": ApolloSouthBaySequence, "rosbag": RosbagSequence, "mcap": McapSequence,
           "ouster": OusterPcapSequence}
DATASETS = tuple(READERS)

# What a recording's path opens as: its suffix (or, for a folder, its metadata.yaml).
RECORDINGS = {".bag": "rosbag", ".db3": "rosbag", ".mcap": "mcap", ".pcap": "ouster"}


def dataset(name: str, *args, **kwargs) -> Sequence:
    """Factory by name: ``dataset("kitti", root, "00")``, ``dataset("apollo", path)``,
    ``dataset("rosbag", "run.bag", topic="/points")``."""
    if name not in READERS:
        raise ValueError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    return READERS[name](*args, **kwargs)


def open_sequence(root: str | os.PathLike, seq: str | int | None = None, **kwargs) -> Sequence:
    """Open ``root`` as KITTI (``root/sequences/<seq>`` exists), a recording or a folder of
    scans.

    ``seq`` may be an int (formatted ``%02d``) or a name. A recording is a ROS 1 ``.bag``,
    a ROS 2 bag folder (``metadata.yaml``) or a storage file inside one
    (:class:`RosbagSequence`), a plain ``.mcap`` file (:class:`McapSequence`) or an Ouster
    ``.pcap`` (:class:`OusterPcapSequence`); ``kwargs`` go to the reader (``topic=``,
    ``meta=``). Otherwise the folder ``root`` (or ``root/<seq>`` when given) is read by
    :class:`FolderSequence`.
    """
    root = Path(root)
    kind = recording_kind(root) if seq is None else None
    if kind is not None:
        return dataset(kind, root, **kwargs)
    if seq is not None and (root / "sequences" / seq_name(seq)).is_dir():
        return KittiSequence(root, seq, **kwargs)
    folder = root if seq is None else root / str(seq)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: neither a KITTI sequence under "
                                f"{root / 'sequences'} nor a folder of scans")
    return FolderSequence(folder, **kwargs)


def recording_kind(path: Path) -> str | None:
    """The dataset name of the recording at ``path`` (:data:`RECORDINGS`; a folder with a
    ``metadata.yaml`` is a ROS 2 bag, a ``.mcap`` beside one too), None if it is none."""
    if path.is_dir():
        return "rosbag" if (path / "metadata.yaml").is_file() else None
    kind = RECORDINGS.get(path.suffix.lower())
    if kind == "mcap" and (path.parent / "metadata.yaml").is_file():
        return "rosbag"
    return kind
