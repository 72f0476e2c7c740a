"""``unpwc-svdlo run`` on recordings (``--bag``, ``--pcap``) and its live view (``--viz``,
``--viz-save``): the same outputs as for a folder of the same scans, the input errors, and
the view's recording."""

import json
import shutil

import numpy as np
import pytest

from cli_helpers import failed, invoke, write_tiny
import unpwc_svdlo.viz as viz
from recordings import write_bag, write_mcap, write_mcap_bag, write_ouster
from unpwc_svdlo.data import KittiSequence, read_kitti_poses, read_tum_poses, simulate

STAMPS = [1_700_000_000_000_000_000 + k * 100_000_000 for k in range(4)]




@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A randomly initialised tiny network."""
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    return write_tiny(path)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(folder of .bin scans, the scans): 4 simulated frames, every 8th point."""
    root = tmp_path_factory.mktemp("sim")
    simulate(root, seq="00", frames=4, seed=3, scene="legacy-street")
    scans = [s[::8].copy() for s in KittiSequence(root, "00")]
    folder = root / "drive"
    folder.mkdir()
    for k, s in enumerate(scans):
        s.astype("<f4").tofile(folder / f"{k:06d}.bin")
    return folder, scans


def run(weights, out, *args):
    return invoke("run", *args, "--out", out, "--weights", weights, "--device", "cpu",
                  "--no-progress")


@pytest.fixture(scope="module")
def reference(weights, drive, tmp_path_factory):
    """The poses (KITTI file) ``run --scans`` gives on the drive's folder."""
    out = tmp_path_factory.mktemp("ref")
    r = run(weights, out, "--scans", drive[0])
    assert r.exit_code == 0, r.output
    return read_kitti_poses(out / "drive.txt")


def write_input(kind, tmp_path, scans):
    if kind == "ros1":
        return write_bag(tmp_path / "drive.bag", scans, STAMPS, 1)
    if kind == "ros2":
        return write_bag(tmp_path / "drive", scans, STAMPS, 2, others=[("/chatter", "x")])
    pytest.importorskip("mcap_ros2", reason="MCAP needs mcap and mcap-ros2-support")
    if kind == "ros2-mcap":
        return write_mcap_bag(tmp_path / "drive", scans, STAMPS)
    return write_mcap(tmp_path / "drive.mcap", scans, STAMPS)


@pytest.mark.parametrize("kind", ["ros1", "ros2", "ros2-mcap", "mcap"])
def test_run_on_a_bag_gives_what_the_same_scans_give(weights, drive, reference, tmp_path,
                                                     kind):
    pytest.importorskip("rosbags", reason="--bag needs rosbags (extra ros)")
    bag = write_input(kind, tmp_path, drive[1])
    r = run(weights, tmp_path / "out", "--bag", bag)
    assert r.exit_code == 0, r.output
    assert "4 frames" in r.output and "no ground truth" in r.output
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["drive.png", "drive.txt",
                                                     "drive_config.json", "drive_tum.txt"]
    np.testing.assert_allclose(read_kitti_poses(out / "drive.txt"), reference, atol=1e-9)
    stamps, _ = read_tum_poses(out / "drive_tum.txt")
    np.testing.assert_allclose(stamps, np.array(STAMPS) * 1e-9, rtol=0, atol=1e-3)
    cfg = json.loads((out / "drive_config.json").read_text())
    assert cfg["topic"] == "/points" and cfg["input"] == str(bag)
    assert cfg["frames_done"] == 4 and cfg["skipped_frames"] == []


def test_run_on_an_ouster_pcap(weights, tmp_path):
    pytest.importorskip("ouster.sdk", reason="--pcap needs ouster-sdk (extra ouster)")
    rng = np.random.default_rng(0)
    ranges = [rng.integers(3000, 30000, (64, 512)) for _ in range(3)]
    pcap, meta = write_ouster(tmp_path / "os.pcap", ranges, STAMPS[:3])
    r = run(weights, tmp_path / "out", "--pcap", pcap, "--meta", meta)
    assert r.exit_code == 0, r.output
    assert read_kitti_poses(tmp_path / "out" / "os.txt").shape == (3, 4, 4)
    shutil.move(meta, tmp_path / "elsewhere.json")
    failed(run(weights, tmp_path / "o2", "--pcap", pcap), "error: run:", "--meta JSON",
           "os.json")


def test_run_refuses_no_input_and_two_inputs_in_one_line(weights, drive, tmp_path):
    folder, _ = drive
    for args in [(), ("--scans", folder, "--bag", folder), ("--bag", folder, "--pcap", folder)]:
        line = failed(run(weights, tmp_path / "o", *args), "give exactly one input",
                      "--data ROOT --seq NAME", "--scans FOLDER", "--bag FILE_OR_FOLDER",
                      "--pcap FILE --meta JSON")
        if args:
            assert f"(got {args[0]} and {args[2]})" in line
    failed(run(weights, tmp_path / "o", "--scans", folder, "--topic", "/p"),
           "--topic goes with --bag, not with --scans")
    failed(run(weights, tmp_path / "o", "--scans", folder, "--meta", folder),
           "--meta goes with --pcap")
    failed(run(weights, tmp_path / "o", "--bag", tmp_path / "none.bag"),
           "--bag", "none.bag: no such file or folder")
    failed(run(weights, tmp_path / "o", "--bag", folder), "--bag", "without metadata.yaml",
           "0 .mcap files")
    failed(run(weights, tmp_path / "o", "--pcap", tmp_path / "none.pcap"),
           "--pcap", "no such file")
    assert not (tmp_path / "o").exists()


def test_run_names_the_point_cloud_topics_of_a_bag(weights, drive, tmp_path):
    pytest.importorskip("rosbags", reason="--bag needs rosbags (extra ros)")
    _, scans = drive
    bag = write_bag(tmp_path / "b", scans[:2], STAMPS[:2], 2, topic=("/front", "/rear"),
                    others=[("/chatter", "x")])
    failed(run(weights, tmp_path / "o", "--bag", bag), "2 point-cloud topics (/front, /rear)",
           "--topic")
    failed(run(weights, tmp_path / "o", "--bag", bag, "--topic", "/points"),
           "no topic '/points' (point-cloud topics: /front, /rear)")
    failed(run(weights, tmp_path / "o", "--bag", bag, "--topic", "/chatter"),
           "holds std_msgs/msg/String")
    r = run(weights, tmp_path / "o", "--bag", bag, "--topic", "/rear")
    assert r.exit_code == 0, r.output


def test_viz_save_records_scans_poses_and_the_trajectory(weights, drive, reference,
                                                         tmp_path):
    pytest.importorskip("rerun", reason="--viz needs rerun-sdk (extra viz)")
    from rerun.chunk import RrdReader

    rrd = tmp_path / "view" / "run.rrd"
    r = run(weights, tmp_path / "out", "--scans", drive[0], "--viz-save", rrd)
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "out" / "drive.txt"), reference,
                               atol=1e-12)                 # the view changes nothing
    paths = {str(c.entity_path) for c in RrdReader(rrd).stream()}
    assert {"/world", "/world/scan", "/world/sensor", "/world/trajectory/0000"} <= paths


def test_viz_without_rerun_says_how_to_get_it_and_runs(weights, drive, tmp_path, monkeypatch):
    monkeypatch.setattr(viz, "available", lambda: False)
    folder, _ = drive
    r = run(weights, tmp_path / "out", "--scans", folder, "--viz")
    assert r.exit_code == 0, r.output
    assert "needs rerun-sdk: pip install 'unpwc_svdlo[viz]'" in r.output
    assert (tmp_path / "out" / "drive.txt").is_file()


def test_viz_without_a_display_points_to_viz_save(weights, drive, tmp_path, monkeypatch):
    pytest.importorskip("rerun", reason="--viz needs rerun-sdk (extra viz)")
    monkeypatch.setattr(viz, "no_display", lambda: True)
    r = run(weights, tmp_path / "out", "--scans", drive[0], "--viz")
    assert r.exit_code == 0, r.output
    assert "--viz needs a display" in r.output and "--viz-save FILE.rrd" in r.output
