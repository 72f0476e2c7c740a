"""The live view (unpwc_svdlo.viz) on rerun's file sink: what a run logs, that poses arrive
frame by frame from Odometry.run, and that a failing view never stops the run."""

import warnings

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the live view needs rerun-sdk (extra viz)")

import unpwc_svdlo.viz as viz  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402
from unpwc_svdlo import Odometry  # noqa: E402
from unpwc_svdlo.data import simulate_sequence, SimConfig  # noqa: E402
from unpwc_svdlo.model import ModelConfig  # noqa: E402

TINY = dict(num_points=[256, 64, 32, 16], width=0.125, conv_k=8, cost_k=8, predictor_k=8,
            context_points=8)


def rows(path):
    """{entity path: rows logged} of a recording file."""
    out = {}
    for c in RrdReader(path).stream():
        out[str(c.entity_path)] = out.get(str(c.entity_path), 0) + c.num_rows
    return out


def logged_points(path, entity="/world/scan", column="Points3D:positions"):
    """{frame: (N, 3) points} that ``entity`` logged in ``column`` of a recording file."""
    out = {}
    for c in RrdReader(path).stream():
        if str(c.entity_path) == entity:
            rb = c.to_record_batch()
            for f, p in zip(rb.column("frame").to_pylist(), rb.column(column).to_pylist()):
                out[f] = np.array(p, dtype=np.float64).reshape(-1, 3)
    return out


def test_each_frame_logs_its_scan_pose_and_the_path_in_bounded_strips(tmp_path, monkeypatch):
    monkeypatch.setattr(viz, "STRIP", 3)
    path = tmp_path / "v.rrd"
    view = viz.RunViewer("drive", save=path, timestamps=np.arange(7) * 0.1)
    scans = [np.c_[np.random.default_rng(k).normal(size=(50, 3)), np.zeros(50)]
             for k in range(7)]
    for k, _ in enumerate(view.frames(scans)):
        pose = np.eye(4)
        pose[0, 3] = k
        view.frame_done(k, pose)
    view.close()
    assert view.logged == 7 and view.enabled
    got = rows(path)
    assert got["/world/scan"] == 7 and got["/world/sensor"] == 7
    # frames 0-2, 3-5 and 6, each strip re-logged as it grows
    assert [got[f"/world/trajectory/{b:04d}"] for b in range(3)] == [3, 3, 1]
    assert "/world/trajectory/0003" not in got
    points = logged_points(path)                 # in frame 0's lidar frame: moved by the pose
    for k in range(7):
        np.testing.assert_allclose(points[k], scans[k][:, :3] + [k, 0, 0], atol=1e-5)
    strips = logged_points(path, "/world/trajectory/0001", "LineStrips3D:strips")
    # the second strip starts where the first ends (frame 2) and grows to frame 5
    assert sorted(strips) == [3, 4, 5]
    np.testing.assert_allclose(strips[5][:, 0], [2, 3, 4, 5])


def test_colours_follow_intensity_or_else_height():
    scan = np.zeros((4, 4), np.float32)
    scan[:, 2] = [0, 1, 2, 3]
    by_height = viz._colors(scan)
    scan[:, 3] = [3, 2, 1, 0]
    by_intensity = viz._colors(scan)
    assert by_height.shape == (4, 3) and by_height.dtype == np.uint8
    np.testing.assert_array_equal(by_height, by_intensity[::-1])


def test_the_viewer_gets_every_pose_of_a_run_as_it_is_done(tmp_path):
    scans, _, stamps = simulate_sequence(SimConfig(frames=4, seed=1, scene="legacy-street"))
    scans = [s[::16] for s in scans]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                     # randomly initialised network
        odo = Odometry(config=ModelConfig(**TINY), device="cpu")
    view = viz.RunViewer("sim", save=tmp_path / "v.rrd", timestamps=stamps)
    seen = []
    done = view.frame_done
    view.frame_done = lambda k, pose: (seen.append((k, np.array(pose))), done(k, pose))
    traj = odo.run(view.frames(scans), progress=False,
                   on_frame=lambda k, pose, info: view.frame_done(k, pose))
    view.close()
    assert [k for k, _ in seen] == [0, 1, 2, 3]
    np.testing.assert_array_equal(np.stack([p for _, p in seen]), traj.poses)
    assert view.logged == 4 and not view._pending
    assert rows(tmp_path / "v.rrd")["/world/scan"] == 4


def test_a_failing_view_warns_once_and_the_run_goes_on(tmp_path):
    view = viz.RunViewer("x", save=tmp_path / "v.rrd")

    def broken(*args):
        raise RuntimeError("viewer gone")

    view._log = broken
    with pytest.warns(UserWarning, match="live view stopped: RuntimeError: viewer gone"):
        for k, _ in enumerate(view.frames([np.zeros((3, 4))] * 3)):
            view.frame_done(k, np.eye(4))
    assert not view.enabled and not view._pending
    view.close()


def test_a_viewer_needs_somewhere_to_log():
    with pytest.raises(ValueError, match="spawn=True, save=PATH or stream="):
        viz.RunViewer("x")
