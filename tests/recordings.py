"""Small recordings for the reader tests, written with each format's own library: ROS 1 and
ROS 2 bags with rosbags' writers, MCAP files with mcap-ros2-support's, Ouster pcaps with
ouster-sdk's packet encoder and pcap recorder."""

from __future__ import annotations

from pathlib import Path

import numpy as np

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def cloud_layout(intensity: bool, times: str | None):
    """(field names, PointField datatypes, numpy record type) of a test cloud: x y z as
    float32, ``intensity`` float32, a time field ``times`` (``t``: uint32 ns, Ouster's;
    ``time``: float32 s, Velodyne's; ``timestamp``: float64 absolute s, Hesai's), then 4
    bytes of padding, as drivers leave."""
    names, types, fmts = ["x", "y", "z"], [7, 7, 7], ["<f4"] * 3
    if intensity:
        names, types, fmts = names + ["intensity"], types + [7], fmts + ["<f4"]
    if times == "t":
        names, types, fmts = names + ["t"], types + [6], fmts + ["<u4"]
    elif times == "time":
        names, types, fmts = names + ["time"], types + [7], fmts + ["<f4"]
    elif times == "timestamp":
        names, types, fmts = names + ["timestamp"], types + [8], fmts + ["<f8"]
    offsets = np.cumsum([0] + [np.dtype(f).itemsize for f in fmts[:-1]]).tolist()
    size = offsets[-1] + np.dtype(fmts[-1]).itemsize + 4
    dt = np.dtype({"names": names, "formats": fmts, "offsets": offsets, "itemsize": size})
    return names, types, dt


def point_times(n: int) -> np.ndarray:
    """The per-point time offsets the test clouds carry: 0 .. 0.1 s across the points."""
    return np.linspace(0.0, 0.1, n, endpoint=False)


def cloud_fields(scan: np.ndarray, stamp_s: float, intensity: bool, times: str | None):
    """(PointField tuples (name, offset, datatype), point step, data bytes) of a scan."""
    names, types, dt = cloud_layout(intensity, times)
    rec = np.zeros(len(scan), dtype=dt)
    for j, c in enumerate("xyz"):
        rec[c] = scan[:, j]
    if intensity:
        rec["intensity"] = scan[:, 3]
    off = point_times(len(scan))
    if times == "t":
        rec["t"] = np.round(off * 1e9).astype(np.uint32)
    elif times == "time":
        rec["time"] = off
    elif times == "timestamp":
        rec["timestamp"] = stamp_s + off
    fields = [(nm, dt.fields[nm][1], ty) for nm, ty in zip(names, types)]
    return fields, dt.itemsize, rec.tobytes()


def ros_cloud(store, scan, stamp_ns: int, intensity=True, times="t", organised=False):
    """A rosbags PointCloud2 of ``scan`` (N, 4) stamped ``stamp_ns``; ``organised``: two
    rows, the second with NaN and origin points that readers drop."""
    T = store.types
    fields, step, data = cloud_fields(scan, stamp_ns * 1e-9, intensity, times)
    height, width = 1, len(scan)
    if organised:
        blank = np.zeros((len(scan), 4), np.float32)
        blank[::2, :3] = np.nan
        _, _, more = cloud_fields(blank, stamp_ns * 1e-9, intensity, times)
        data, height = data + more, 2
    header = {"stamp": T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                       nanosec=stamp_ns % 10**9),
              "frame_id": "lidar"}
    if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:      # ROS 1
        header["seq"] = 0
    return T[POINTCLOUD2](
        header=T["std_msgs/msg/Header"](**header), height=height, width=width,
        fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
                for n, o, d in fields],
        is_bigendian=False, point_step=step, row_step=step * width,
        data=np.frombuffer(data, np.uint8), is_dense=not organised)


def stores():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)


def ros2_writer(path: Path):
    """rosbags' ROS 2 (SQLite) bag writer, in either API: rosbags 0.9 (which ouster-sdk pins)
    takes the path alone, 0.10 and later need the bag format version too."""
    import inspect

    from rosbags.rosbag2 import Writer

    if "version" in inspect.signature(Writer).parameters:
        return Writer(path, version=8)
    return Writer(path)


def write_bag(path: Path, scans, stamps_ns, version: int, topic="/points", intensity=True,
              times="t", organised=False, others=(), stamp_in_header=True) -> Path:
    """A ROS 1 ``.bag`` (``version=1``) or ROS 2 ``.db3`` bag folder (``version=2``) holding
    one PointCloud2 a scan on ``topic`` (a tuple: on each of them); ``others``: (topic,
    text) std_msgs/String messages beside them (a topic of the wrong type)."""
    from rosbags.rosbag1 import Writer as Writer1

    s1, s2 = stores()
    store = s1 if version == 1 else s2
    ser = store.serialize_ros1 if version == 1 else store.serialize_cdr
    writer = Writer1(path) if version == 1 else ros2_writer(path)
    with writer as w:
        conns, topics = {}, (topic,) if isinstance(topic, str) else topic
        if scans is not None:
            for t in topics:
                conns[t] = w.add_connection(t, POINTCLOUD2, typestore=store)
        for t, _ in others:
            if t not in conns:
                conns[t] = w.add_connection(t, "std_msgs/msg/String", typestore=store)
        for k, (scan, ns) in enumerate(zip(scans if scans is not None else [], stamps_ns)):
            msg = ros_cloud(store, scan, ns if stamp_in_header else 0, intensity, times,
                            organised)
            for t in topics:
                w.write(conns[t], ns + 1000, ser(msg, POINTCLOUD2))
        for k, (t, text) in enumerate(others):
            msg = store.types["std_msgs/msg/String"](data=text)
            w.write(conns[t], 10**9 * (k + 1), ser(msg, "std_msgs/msg/String"))
    return path


def write_mcap(path: Path, scans, stamps_ns, topic="/points", intensity=True, times="t",
               others=()) -> Path:
    """A plain MCAP file (ROS 2 profile, CDR) of PointCloud2 messages, through
    mcap-ros2-support's writer, with the schema text rosbags generates."""
    from mcap_ros2.writer import Writer

    _, s2 = stores()
    with open(path, "wb") as f:
        w = Writer(f)
        cloud_schema = w.register_msgdef(POINTCLOUD2, s2.generate_msgdef(POINTCLOUD2,
                                                                         ros_version=2)[0])
        for scan, ns in zip(scans, stamps_ns):
            fields, step, data = cloud_fields(scan, ns * 1e-9, intensity, times)
            msg = {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9},
                              "frame_id": "lidar"},
                   "height": 1, "width": len(scan),
                   "fields": [{"name": n, "offset": o, "datatype": d, "count": 1}
                              for n, o, d in fields],
                   "is_bigendian": False, "point_step": step, "row_step": step * len(scan),
                   "data": data, "is_dense": True}
            w.write_message(topic, cloud_schema, msg, log_time=ns + 1000)
        if others:
            text = w.register_msgdef("std_msgs/msg/String", "string data\n")
            for k, (t, s) in enumerate(others):
                w.write_message(t, text, {"data": s}, log_time=10**9 * (k + 1))
        w.finish()
    return path


def write_mcap_bag(folder: Path, scans, stamps_ns, topic="/points", **kw) -> Path:
    """A ROS 2 bag folder with MCAP storage: the MCAP file and its ``metadata.yaml``."""
    folder.mkdir(parents=True)
    write_mcap(folder / f"{folder.name}_0.mcap", scans, stamps_ns, topic, **kw)
    _, s2 = stores()
    n, start = len(scans), stamps_ns[0] + 1000
    (folder / "metadata.yaml").write_text(f"""rosbag2_bagfile_information:
  version: 8
  storage_identifier: mcap
  relative_file_paths: [{folder.name}_0.mcap]
  duration: {{nanoseconds: {stamps_ns[-1] - stamps_ns[0]}}}
  starting_time: {{nanoseconds_since_epoch: {start}}}
  message_count: {n}
  topics_with_message_count:
    - topic_metadata:
        name: {topic}
        type: {POINTCLOUD2}
        serialization_format: cdr
        offered_qos_profiles: ''
        type_description_hash: {s2.hash_rihs01(POINTCLOUD2)}
      message_count: {n}
  compression_format: ''
  compression_mode: ''
  files: []
  custom_data: {{}}
  ros_distro: rosbags
""")
    return folder


def write_ouster(path: Path, ranges_mm, stamps_ns, reflectivity=7) -> tuple[Path, Path]:
    """An Ouster pcap (the SDK's OS-1-64 design values at 512 x 10 Hz, LEGACY packets) and
    its metadata JSON: frame k with every pixel at ``ranges_mm[k]`` (an (64, 512) array or
    a number; 0: no return) and column timestamps ``stamps_ns[k]`` + 0 .. 100 ms."""
    from ouster.sdk import core, pcap

    info = core.SensorInfo.from_default(core.LidarMode._512x10)
    info.config.udp_port_lidar, info.config.udp_port_imu = 7502, 7503
    info.config.udp_profile_lidar = core.UDPProfileLidar.LEGACY
    fmt = core.PacketFormat(info)
    packets = []
    for k, (rng, ns) in enumerate(zip(ranges_mm, stamps_ns)):
        frame = core.LidarFrame(info)
        frame.field(core.ChanField.RANGE)[:] = rng
        frame.field(core.ChanField.REFLECTIVITY)[:] = reflectivity
        frame.timestamp[:] = ns + np.arange(info.w) * (100_000_000 // info.w)
        frame.status[:] = 1
        frame.measurement_id[:] = np.arange(info.w)
        frame.frame_id = k
        for p in core.frame_to_packets(frame, fmt, info.init_id, int(info.sn)):
            p.host_timestamp = ns
            packets.append(p)
    pcap.record(packets, str(path))
    meta = path.with_suffix(".json")
    meta.write_text(info.to_json_string())
    return path, meta
