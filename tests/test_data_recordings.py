"""Readers of recordings: ROS 1 and ROS 2 bags (rosbags), plain MCAP files (mcap,
mcap-ros2-support) and Ouster pcaps (ouster-sdk), on small recordings written with each
library's own writer (tests/recordings.py); PointCloud2 decoding on hand-made messages."""

import types

import numpy as np
import pytest

from recordings import (POINTCLOUD2, point_times, ros2_writer, ros_cloud, stores, write_bag,
                        write_mcap, write_mcap_bag, write_ouster)
from unpwc_svdlo.data import DATASETS, Sequence, dataset, open_sequence
from unpwc_svdlo.data.base import UnreadableScan
from unpwc_svdlo.data.pointcloud2 import decode_cloud

STAMPS = [1_700_000_000_000_000_000 + k * 100_000_000 + 123 for k in range(3)]


def scans(n=3, points=50, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = rng.uniform(-20, 20, (points, 4)).astype(np.float32)
        s[:, 3] = rng.uniform(0, 255, points)
        out.append(s)
    return out


def check_recording(seq, expect, intensity=True, times=True):
    """``seq`` holds ``expect`` (the scans written) with the header stamps of STAMPS."""
    assert isinstance(seq, Sequence) and len(seq) == len(expect)
    assert seq.poses is None and seq.poses_cam is None
    np.testing.assert_array_equal(seq.Tr, np.eye(4))
    np.testing.assert_allclose(seq.timestamps, np.array(STAMPS) * 1e-9, rtol=0, atol=1e-6)
    assert seq.timestamps.dtype == np.float64 and seq.time_source == "header"
    for k, want in enumerate(expect):
        want = want.copy()
        if not intensity:
            want[:, 3] = 0
        got = seq[k]
        assert got.dtype == np.float32 and got.shape == (len(want), 4)
        np.testing.assert_array_equal(got, want)
        pt = seq.point_times(k)
        if times:
            np.testing.assert_allclose(pt, point_times(len(want)), atol=1e-6)
        else:
            assert pt is None
    np.testing.assert_array_equal(seq[-1], seq[len(expect) - 1])
    for got, want in zip(seq, [seq[k] for k in range(len(seq))]):
        np.testing.assert_array_equal(got, want)
    assert [t[0].shape for t in seq.timed_scans()] == [s.shape for s in expect]
    with pytest.raises(IndexError):
        seq[len(expect)]


# ---------------------------------------------------------------------- PointCloud2 decoding

def field(name, offset, datatype):
    return types.SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


def message(rec, fields, height=1, big=False, stamp=(5, 0)):
    return types.SimpleNamespace(
        header=types.SimpleNamespace(stamp=types.SimpleNamespace(sec=stamp[0],
                                                                 nanosec=stamp[1])),
        height=height, width=len(rec) // height, fields=fields, is_bigendian=big,
        point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * (len(rec) // height),
        data=rec.tobytes())


def test_pointcloud2_big_endian_float64_and_no_intensity():
    rec = np.zeros(4, dtype=[("z", ">f8"), ("y", ">f8"), ("x", ">f8")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3, 4], 5, 6
    scan, times = decode_cloud(message(rec, [field("z", 0, 8), field("y", 8, 8),
                                             field("x", 16, 8)], big=True), "m")
    np.testing.assert_array_equal(scan, [[x, 5, 6, 0] for x in (1, 2, 3, 4)])
    assert times is None


def test_pointcloud2_rows_padded_to_row_step_and_float64_beyond_float32():
    rec = np.zeros(8, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    rec["x"] = np.arange(8) + 1
    data = rec.reshape(2, 4)
    padded = b"".join(r.tobytes() + b"\xff" * 16 for r in data)      # 16 bytes after a row
    fields = [field(c, 8 * j, 8) for j, c in enumerate("xyz")]
    msg = message(rec, fields, height=2)
    msg.row_step, msg.data = 4 * 24 + 16, padded
    scan, _ = decode_cloud(msg, "m")
    np.testing.assert_array_equal(scan[:, 0], np.arange(8) + 1)
    rec["y"][3] = 1e39
    with pytest.raises(ValueError, match="m: intensities or coordinates beyond float32 .* "
                                         "at 1 point"):
        decode_cloud(message(rec, fields), "m")


def test_pointcloud2_absolute_times_are_made_relative_to_the_stamp():
    rec = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<f8")])
    rec["x"] = 1
    rec["timestamp"] = 1000.0 + 1e6 + np.array([0.0, 0.05, 0.1])
    _, times = decode_cloud(message(rec, [field(c, 4 * j, 7) for j, c in enumerate("xyz")]
                                    + [field("timestamp", 12, 8)], stamp=(1000 + 10**6, 0)),
                            "m")
    np.testing.assert_allclose(times, [0.0, 0.05, 0.1], atol=1e-6)


@pytest.mark.parametrize("fields, words", [
    ([field("x", 0, 7), field("y", 4, 7)], ["no field 'z'", "fields: x, y"]),
    ([field("x", 0, 7), field("y", 4, 7), field("z", 8, 9)], ["unknown PointField datatype 9"]),
    ([field("x", 0, 7), field("y", 4, 7), field("z", 12, 7)], ["does not fit a point"]),
])
def test_pointcloud2_bad_layouts_name_the_message(fields, words):
    rec = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    with pytest.raises(ValueError) as err:
        decode_cloud(message(rec, fields), "bag.bag: message 3 on /p")
    assert str(err.value).startswith("bag.bag: message 3 on /p: ")
    assert all(w in str(err.value) for w in words)


def test_pointcloud2_short_data_and_nonfinite_intensity_are_refused():
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    rec["x"] = 1
    fields = [field(c, 4 * j, 7) for j, c in enumerate(["x", "y", "z", "intensity"])]
    msg = message(rec, fields)
    msg.width = 5
    with pytest.raises(ValueError, match="64 bytes of point data, 80 needed"):
        decode_cloud(msg, "m")
    rec["intensity"][2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        decode_cloud(message(rec, fields), "m")


# ------------------------------------------------------------------------------- ROS bags

@pytest.fixture
def ros():
    pytest.importorskip("rosbags", reason="the ROS bag reader needs rosbags (extra ros)")


@pytest.fixture
def mcap(ros):
    pytest.importorskip("mcap_ros2", reason="the MCAP reader needs mcap and mcap-ros2-support "
                                            "(extra mcap)")


@pytest.fixture
def ouster():
    pytest.importorskip("ouster.sdk", reason="the Ouster reader needs ouster-sdk (extra "
                                             "ouster)")


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("intensity", [True, False])
def test_ros_bags_read_back(ros, tmp_path, version, intensity):
    data = scans()
    path = write_bag(tmp_path / ("run.bag" if version == 1 else "run"), data, STAMPS, version,
                     intensity=intensity, others=[("/chatter", "hello")])
    seq = open_sequence(path)
    assert type(seq).__name__ == "RosbagSequence" and seq.name == "run"
    assert seq.topic == "/points"
    check_recording(seq, data, intensity)
    assert "RosbagSequence" in repr(seq) and "3 frames" in repr(seq)


@pytest.mark.parametrize("times", ["t", "time", "timestamp", None])
def test_per_point_time_fields_in_seconds_from_the_stamp(ros, tmp_path, times):
    data = scans(n=2, points=200)
    seq = dataset("rosbag", write_bag(tmp_path / "b", data, STAMPS[:2], 2, times=times))
    for k in range(2):
        pt = seq.point_times(k)
        if times is None:
            assert pt is None
        else:
            assert pt.dtype == np.float64
            np.testing.assert_allclose(pt, point_times(200), atol=1e-6)


def test_organised_clouds_drop_points_without_a_return(ros, tmp_path):
    data = scans(n=2)
    seq = dataset("rosbag", write_bag(tmp_path / "b.bag", data, STAMPS[:2], 1,
                                      organised=True))
    for k in range(2):
        np.testing.assert_array_equal(seq[k], data[k])
        assert len(seq.point_times(k)) == len(data[k])


def test_topics_are_chosen_or_named_with_the_point_cloud_topics(ros, tmp_path):
    data = scans(n=2)
    path = write_bag(tmp_path / "two", data, STAMPS[:2], 2, topic=("/front", "/rear"),
                     others=[("/chatter", "x")])
    with pytest.raises(ValueError) as err:
        dataset("rosbag", path)
    assert str(err.value) == (f"{path}: 2 point-cloud topics (/front, /rear); name one "
                              f"(topic=..., --topic)")
    assert dataset("rosbag", path, topic="/rear").topic == "/rear"
    with pytest.raises(ValueError) as err:
        dataset("rosbag", path, topic="/points")
    assert str(err.value) == f"{path}: no topic '/points' (point-cloud topics: /front, /rear)"
    with pytest.raises(ValueError) as err:
        dataset("rosbag", path, topic="/chatter")
    assert "holds std_msgs/msg/String, not sensor_msgs/msg/PointCloud2" in str(err.value)
    assert "(point-cloud topics: /front, /rear)" in str(err.value)


@pytest.mark.parametrize("version", [1, 2])
def test_a_bag_of_the_wrong_message_type_is_refused(ros, tmp_path, version):
    path = write_bag(tmp_path / ("s.bag" if version == 1 else "s"), None, [], version,
                     others=[("/points", "not a cloud")])
    with pytest.raises(ValueError) as err:
        open_sequence(path)
    assert str(err.value) == (f"{path}: no {POINTCLOUD2} topic (topics: /points "
                              f"(std_msgs/msg/String))")
    with pytest.raises(ValueError, match=r"topic '/points' holds std_msgs/msg/String"):
        open_sequence(path, topic="/points")


def test_unset_header_stamps_fall_back_to_the_log_time(ros, tmp_path):
    seq = dataset("rosbag", write_bag(tmp_path / "b.bag", scans(), STAMPS, 1,
                                      stamp_in_header=False))
    assert seq.time_source == "log time"
    np.testing.assert_allclose(seq.timestamps, (np.array(STAMPS) + 1000) * 1e-9, atol=1e-6)


def test_a_ros2_bag_with_mcap_storage(mcap, tmp_path):
    data = scans()
    folder = write_mcap_bag(tmp_path / "mc", data, STAMPS)
    seq = open_sequence(folder)
    assert type(seq).__name__ == "RosbagSequence"
    check_recording(seq, data)
    # the storage file itself opens its bag folder
    assert type(open_sequence(folder / "mc_0.mcap")).__name__ == "RosbagSequence"


def test_bad_bags_give_one_error_naming_the_file(ros, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.bag: no such bag file or folder"):
        open_sequence(tmp_path / "nowhere.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    with pytest.raises(ValueError) as err:
        open_sequence(junk)
    assert str(err.value).startswith(f"{junk}: not a readable ROS bag (")
    assert "\n" not in str(err.value)
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="plain: no metadata.yaml, so not a ROS 2 bag"):
        dataset("rosbag", tmp_path / "plain")
    good = write_bag(tmp_path / "good.bag", scans(points=2000), STAMPS, 1)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError) as err:
        open_sequence(cut)
    assert str(err.value).startswith(f"{cut}: ")
    empty = write_bag(tmp_path / "empty", [], [], 2)
    with pytest.raises(ValueError, match=f"{empty}: topic '/points' holds no messages"):
        open_sequence(empty)


def test_a_message_that_cannot_be_decoded_is_a_bad_frame_of_the_bag(ros, tmp_path):
    _, store = stores()
    path = tmp_path / "bad"
    data = scans(n=4)
    stamps = STAMPS + [STAMPS[-1] + 10**8]
    with ros2_writer(path) as w:
        conn = w.add_connection("/points", POINTCLOUD2, typestore=store)
        for k, (scan, ns) in enumerate(zip(data, stamps)):
            msg = ros_cloud(store, scan, ns)
            if k == 1:
                msg.width *= 2                   # promises more points than it holds
            raw = store.serialize_cdr(msg, POINTCLOUD2)
            w.write(conn, ns + 7, raw[:40] if k == 3 else raw)    # 3: cut short
    seq = open_sequence(path)
    assert seq.time_source == "header"
    np.testing.assert_allclose(seq.timestamps, (np.array(stamps) + [0, 0, 0, 7]) * 1e-9,
                               atol=1e-6)            # the undecodable one: its log time
    got = list(seq.scans(unreadable="mark"))
    assert isinstance(got[1], UnreadableScan) and got[1].path == path
    assert got[1].reason.startswith("could not read bad: message 1 on /points: ")
    np.testing.assert_array_equal(got[2], data[2])
    assert isinstance(got[3], UnreadableScan)
    assert "message 3 on /points: cannot decode the message" in got[3].reason
    with pytest.raises(ValueError) as err:
        seq[1]
    assert str(err.value).startswith(f"{path}: message 1 on /points: ")
    with pytest.raises(ValueError):
        list(seq)


# -------------------------------------------------------------------------------- MCAP

def test_plain_mcap_files_read_back(mcap, tmp_path):
    data = scans()
    path = write_mcap(tmp_path / "drive.mcap", data, STAMPS, others=[("/chatter", "x")])
    seq = open_sequence(path)
    assert type(seq).__name__ == "McapSequence" and seq.name == "drive"
    assert seq.topic == "/points"
    check_recording(seq, data)
    with pytest.raises(ValueError) as err:
        dataset("mcap", path, topic="/chatter")
    assert str(err.value) == (f"{path}: topic '/chatter' holds std_msgs/msg/String, not "
                              f"{POINTCLOUD2} (point-cloud topics: /points)")
    with pytest.raises(ValueError, match=r"no topic '/lidar' \(point-cloud topics: /points\)"):
        dataset("mcap", path, topic="/lidar")


def test_bad_mcap_files_give_one_error_naming_the_file(mcap, tmp_path):
    with pytest.raises(FileNotFoundError, match="gone.mcap: no such MCAP file"):
        dataset("mcap", tmp_path / "gone.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(ValueError) as err:
        open_sequence(junk)
    assert str(err.value).startswith(f"{junk}: not a readable MCAP file (")
    good = write_mcap(tmp_path / "good.mcap", scans(points=3000), STAMPS)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError) as err:
        open_sequence(cut)
    assert str(err.value).startswith(f"{cut}: ")
    only_text = write_mcap(tmp_path / "text.mcap", [], [], others=[("/points", "x")])
    with pytest.raises(ValueError, match=r"no sensor_msgs/msg/PointCloud2 topic \(topics: "
                                         r"/points \(std_msgs/msg/String\)\)"):
        open_sequence(only_text)


def test_ros1_messages_in_a_plain_mcap_file_are_refused(mcap, tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1")
        schema = w.register_schema("sensor_msgs/PointCloud2", "ros1msg", b"uint8[] data")
        channel = w.register_channel("/points", "ros1", schema)
        w.add_message(channel, log_time=1, data=b"\0" * 8, publish_time=1)
        w.finish()
    with pytest.raises(ValueError, match=r"ros1.mcap: topic '/points' is ros1-encoded; only "
                                         r"ROS 2 \(cdr\) messages"):
        open_sequence(path)


# ------------------------------------------------------------------------------- Ouster

def test_ouster_pcaps_read_back(ouster, tmp_path):
    ranges = [np.full((64, 512), 10_000 + 1000 * k) for k in range(3)]
    ranges[1][5] = 0                                     # a beam without returns
    pcap, meta = write_ouster(tmp_path / "drive.pcap", ranges, STAMPS)
    seq = open_sequence(pcap)                            # drive.json beside it
    assert type(seq).__name__ == "OusterPcapSequence" and len(seq) == 3
    assert isinstance(seq, Sequence) and seq.poses is None
    np.testing.assert_allclose(seq.timestamps, np.array(STAMPS) * 1e-9, atol=1e-6)
    for k in range(3):
        scan = seq[k]
        assert scan.dtype == np.float32 and scan.shape == (64 * 512 - 512 * (k == 1), 4)
        dist = np.linalg.norm(scan[:, :3], axis=1)
        # the range is measured from the beam origin, 15.8 mm off the axis
        assert np.all(np.abs(dist - (10 + k)) < 0.05)
        np.testing.assert_array_equal(scan[:, 3], 7)
        t = seq.point_times(k)
        assert t.shape == (len(scan),) and t.min() == 0 and 0.099 < t.max() < 0.1
    assert [s.shape for s in seq] == [seq[k].shape for k in range(3)]
    again = dataset("ouster", pcap, meta=meta)
    np.testing.assert_array_equal(again[2], seq[2])


def test_bad_ouster_input_gives_one_error_naming_the_file(ouster, tmp_path):
    pcap, meta = write_ouster(tmp_path / "a.pcap", [np.full((64, 512), 5000)], STAMPS[:1])
    lone = tmp_path / "lone.pcap"
    lone.write_bytes(pcap.read_bytes())
    with pytest.raises(FileNotFoundError, match=r"lone.pcap: no metadata JSON named, and no "
                                                r"lone.json beside it"):
        dataset("ouster", lone)
    with pytest.raises(FileNotFoundError, match="missing.json: no such metadata file"):
        dataset("ouster", pcap, meta=tmp_path / "missing.json")
    bad_meta = tmp_path / "bad.json"
    bad_meta.write_text("{not json")
    with pytest.raises(ValueError, match=f"{bad_meta}: not Ouster sensor metadata"):
        dataset("ouster", pcap, meta=bad_meta)
    junk = tmp_path / "junk.pcap"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError) as err:
        dataset("ouster", junk, meta=meta)
    assert str(err.value).startswith(f"{junk}: ") and "\n" not in str(err.value)


def test_every_recording_reader_is_registered():
    assert {"rosbag", "mcap", "ouster"} <= set(DATASETS)
