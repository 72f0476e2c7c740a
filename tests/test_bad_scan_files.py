"""Runs that lose nothing: a scan file that cannot be read is a bad frame (skipped and
listed, or with ``bad_frames="raise"`` the reader's error), and a run that stops early
(Ctrl-C, an error) keeps the poses of the frames it did. Through ``Odometry.run`` and
``unpwc-svdlo run`` (exit codes 3 and 130)."""

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from unpwc_svdlo import Odometry
from unpwc_svdlo.cli import app
from unpwc_svdlo.data import (FolderSequence, KittiSequence, read_kitti_poses, read_tum_poses,
                              simulate, write_scan)
from unpwc_svdlo.data.base import ScanList, UnreadableScan
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)
TRUNCATED = "could not read 000003.bin: size 4091 bytes is not a multiple of 16"


def make_odo(refine=None, **kw):
    """The network alone unless ``refine`` says otherwise (the library's default is the
    hybrid mode)."""
    torch.manual_seed(0)
    return Odometry(TINY, model=UnPWCSVDLO(TINY), preprocess=PRE, device="cpu", refine=refine,
                    **kw)


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    simulate(root, seq="00", frames=6, seed=3, scene="legacy-street")
    return root


@pytest.fixture
def root(layout, tmp_path):
    """A fresh copy of the 6-frame KITTI layout whose frame 3 is truncated (its size no
    longer a multiple of 16 bytes)."""
    out = tmp_path / "root"
    shutil.copytree(layout, out)
    scan = out / "sequences" / "00" / "velodyne" / "000003.bin"
    scan.write_bytes(scan.read_bytes()[:4091])
    return out


def good_scans(root):
    """The frames of ``root`` with an empty scan in place of the unreadable frame 3."""
    seq = KittiSequence(root, "00")
    return [np.zeros((0, 4), np.float32) if i == 3 else seq[i] for i in range(len(seq))]


def fail_at(monkeypatch, name, error):
    """Make the sequence reader raise ``error`` when it reaches the file ``name``."""
    read = ScanList._read

    def failing(self, path):
        if path.name == name:
            raise error
        return read(self, path)
    monkeypatch.setattr(ScanList, "_read", failing)


# -- the sequence --------------------------------------------------------------------------

def test_iterating_a_sequence_still_raises_the_readers_error(root):
    seq = KittiSequence(root, "00")
    with pytest.raises(ValueError, match=r"000003\.bin: size 4091 bytes is not a multiple"):
        list(seq)
    with pytest.raises(ValueError, match="not a multiple of 16"):
        seq[3]
    marked = list(seq.scans(unreadable="mark"))
    assert [type(s) for s in marked] == [np.ndarray] * 3 + [UnreadableScan] + [np.ndarray] * 2
    bad = marked[3]
    assert bad.path.name == "000003.bin" and isinstance(bad.error, ValueError)
    assert bad.reason.startswith(TRUNCATED) and "\n" not in bad.reason
    with pytest.raises(ValueError, match="unreadable must be one of"):
        seq.scans(unreadable="skip")


# -- Odometry.run --------------------------------------------------------------------------

@pytest.mark.parametrize("prefetch, ahead, batch", [(0, None, 1), (None, None, 1),
                                                    (None, True, 3), (0, None, 3)])
def test_an_unreadable_scan_is_a_skipped_frame(root, prefetch, ahead, batch):
    seq = KittiSequence(root, "00")
    odo = make_odo(batch_size=batch)
    runner = "staged" if ahead and prefetch != 0 else None
    with pytest.warns(UserWarning, match=r"frame 3 skipped \(could not read 000003\.bin"):
        traj = odo.run(seq, progress=False, prefetch=prefetch, runner=runner)
    assert len(traj) == 6 and traj.skipped_frames == [3] and not traj.partial
    assert traj.reasons[3].startswith(TRUNCATED)
    np.testing.assert_array_equal(traj.timestamps, seq.timestamps)
    # The same poses as with an empty scan there: the constant-velocity guess on frame 3,
    # frame 4 registered to frame 2.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        same = make_odo(batch_size=batch).run(good_scans(root), progress=False, prefetch=0)
    np.testing.assert_array_equal(traj.poses, same.poses)
    np.testing.assert_array_equal(traj.skipped, same.skipped)


def test_other_unreadable_files(tmp_path, layout):
    seq = KittiSequence(layout, "00")
    folder = tmp_path / "pcd"
    folder.mkdir()
    for i in range(5):
        write_scan(folder / f"{i:03d}.pcd", seq[i])
    (folder / "001.pcd").write_bytes(b"\x00\xffgarbage, not a point cloud\n" * 10)
    scans = FolderSequence(folder)
    (folder / "004.pcd").unlink()                     # gone after the sequence was opened
    with pytest.warns(UserWarning, match="skipped") as said:
        traj = make_odo().run(scans, progress=False)
    assert traj.skipped_frames == [1, 4] and len(said) == 2
    assert traj.reasons[1].startswith("could not read 001.pcd: ")
    assert traj.reasons[4].startswith("could not read 004.pcd: ")
    assert np.isfinite(traj.poses).all()


def test_bad_frames_raise_gives_the_readers_error_at_its_frame(root):
    odo = make_odo(bad_frames="raise")
    with pytest.raises(ValueError, match=r"000003\.bin: size 4091 bytes is not a multiple"):
        odo.run(KittiSequence(root, "00"), progress=False)
    assert odo.info.index == 2
    part = odo.partial_trajectory
    assert part.partial and len(part) == 3 and not part.skipped.any()


def test_step_takes_an_unreadable_scan(root):
    bad = list(KittiSequence(root, "00").scans(unreadable="mark"))[3]
    odo = make_odo()
    odo.step(good_scans(root)[0])
    with pytest.warns(UserWarning, match="frame 1 skipped"):
        pose = odo.step(bad)
    assert isinstance(pose, np.ndarray) and odo.info.skipped
    assert odo.info.reason.startswith(TRUNCATED)
    with pytest.raises(ValueError, match="not a multiple of 16"):
        make_odo(bad_frames="raise").step(bad)


@pytest.mark.parametrize("prefetch, ahead, batch, done", [
    (0, None, 1, 3), (None, None, 1, 3), (None, True, 1, 3),
    (None, True, 2, 2),     # Ctrl-C stops at once: frame 2, read into a batch, is not done
])
def test_an_interrupted_run_keeps_the_frames_done(root, monkeypatch, prefetch, ahead, batch,
                                                  done):
    full = make_odo().run(good_scans(root)[:3], progress=False)
    fail_at(monkeypatch, "000003.bin", KeyboardInterrupt())
    odo = make_odo(batch_size=batch)
    runner = "staged" if ahead and prefetch != 0 else None
    with pytest.raises(KeyboardInterrupt):
        odo.run(KittiSequence(root, "00"), progress=False, prefetch=prefetch, runner=runner)
    part = odo.partial_trajectory
    assert part.partial and len(part) == done and part.poses.shape == (done, 4, 4)
    np.testing.assert_array_equal(part.poses, full.poses[:done])
    np.testing.assert_array_equal(part.timestamps,
                                  KittiSequence(root, "00").timestamps[:done])
    odo.run(good_scans(root)[:2], progress=False)       # a finished run clears it
    assert odo.partial_trajectory is None


# -- unpwc-svdlo run -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    torch.manual_seed(0)
    torch.save({"config": {"model": TINY.to_dict()}, "model": UnPWCSVDLO(TINY).state_dict()},
               path)
    return path


def run_cli(root, out, weights, *more):
    return CliRunner().invoke(app, ["run", "--data", str(root), "--seq", "00", "--out",
                                    str(out), "--weights", str(weights), "--device", "cpu",
                                    "--no-progress", *more])


def outputs(out):
    cfg = json.loads((out / "00_config.json").read_text())
    metrics = json.loads((out / "00_metrics.json").read_text())
    return read_kitti_poses(out / "00.txt"), read_tum_poses(out / "00_tum.txt"), cfg, metrics


def test_run_skips_an_unreadable_scan_and_exits_3(root, tmp_path, weights):
    r = run_cli(root, tmp_path / "out", weights)
    assert r.exit_code == 3, r.output
    warned = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert any("frame 3 skipped" in ln and "000003.bin" in ln for ln in warned), r.output
    assert any("1 of 6 frames skipped" in ln for ln in warned), r.output
    assert "error:" not in r.output and "6 frames ->" in r.output
    kitti, (stamps, tum), cfg, metrics = outputs(tmp_path / "out")
    assert kitti.shape == tum.shape == (6, 4, 4) and np.isfinite(kitti).all()
    for record in (cfg, metrics):
        assert record["partial"] is False and record["frames_done"] == 6
        assert record["frames_total"] == 6 and len(record["skipped_frames"]) == 1
        assert record["skipped_frames"][0]["frame"] == 3
        assert record["skipped_frames"][0]["reason"].startswith(TRUNCATED)
    assert cfg["bad_frames"] == "skip" and metrics["frames"] == 6


def test_run_precision_is_recorded_and_checked(root, tmp_path, weights):
    """--precision bfloat16 runs (the config says so); a bad value is one error line."""
    r = run_cli(root, tmp_path / "out", weights, "--precision", "bfloat16")
    assert r.exit_code in (0, 3), r.output
    cfg = json.loads((tmp_path / "out" / "00_config.json").read_text())
    assert cfg["precision"] == "bfloat16"
    bad = run_cli(root, tmp_path / "bad", weights, "--precision", "half")
    errors = [ln for ln in bad.output.splitlines() if ln.startswith("error:")]
    assert bad.exit_code == 1 and len(errors) == 1 and "precision must be one of" in errors[0]


def test_run_with_bad_frames_raise_stops_and_keeps_the_frames_done(root, tmp_path, weights):
    r = run_cli(root, tmp_path / "out", weights, "--bad-frames", "raise")
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(errors) == 1, r.output
    assert "000003.bin" in errors[0] and "not a multiple of 16" in errors[0]
    assert "3 of 6 frames done" in r.output
    kitti, (stamps, tum), cfg, metrics = outputs(tmp_path / "out")
    assert kitti.shape == tum.shape == (3, 4, 4)
    np.testing.assert_allclose(stamps, KittiSequence(root, "00").timestamps[:3], atol=1e-6)
    for record in (cfg, metrics):
        assert record["partial"] is True and record["frames_done"] == 3
        assert record["frames_total"] == 6 and "not a multiple of 16" in record["stopped_by"]
    assert cfg["bad_frames"] == "raise" and metrics["frames"] == 3


def test_run_interrupted_writes_the_frames_done_and_exits_130(root, tmp_path, weights,
                                                               monkeypatch):
    fail_at(monkeypatch, "000004.bin", KeyboardInterrupt())
    # One pair a batch: Ctrl-C stops at once, and the frames of a batch still being gathered
    # (up to batch_size - 1 of them, read but not yet through the network) are not done.
    r = run_cli(root, tmp_path / "out", weights, "--batch-size", "1")
    assert r.exit_code == 130, r.output
    assert "interrupted" in r.output and "4 of 6 frames done" in r.output
    kitti, (_, tum), cfg, metrics = outputs(tmp_path / "out")
    assert kitti.shape == tum.shape == (4, 4, 4)
    for record in (cfg, metrics):
        assert record["partial"] is True and record["frames_done"] == 4
        assert record["stopped_by"] == "Ctrl-C"
        assert [s["frame"] for s in record["skipped_frames"]] == [3]    # the truncated one


@pytest.mark.parametrize("policy", ["raise", "skip"])
def test_run_stopped_by_an_unexpected_error_writes_the_frames_done(layout, tmp_path, weights,
                                                                  monkeypatch, policy):
    fail_at(monkeypatch, "000002.bin", RuntimeError("the disk went away"))
    r = run_cli(layout, tmp_path / "out", weights, "--bad-frames", policy)
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and errors == ["error: run: the disk went away"], r.output
    kitti, _, cfg, metrics = outputs(tmp_path / "out")
    assert kitti.shape == (2, 4, 4)
    assert cfg["partial"] is True and cfg["frames_done"] == 2
    assert cfg["stopped_by"] == "RuntimeError: the disk went away" and metrics["partial"]


def test_run_stopped_before_any_frame_writes_nothing(layout, tmp_path, weights, monkeypatch):
    fail_at(monkeypatch, "000000.bin", KeyboardInterrupt())
    r = run_cli(layout, tmp_path / "out", weights)
    assert r.exit_code == 130 and "no frame was done" in r.output, r.output
    assert not (tmp_path / "out" / "00.txt").exists()


def test_run_bad_frames_option_is_checked(layout, tmp_path):
    r = CliRunner().invoke(app, ["run", "--data", str(layout), "--seq", "00", "--out",
                                 str(tmp_path), "--bad-frames", "ignore"])
    assert r.exit_code == 2 and "bad-frames must be skip or raise" in r.output
    r = CliRunner().invoke(app, ["run", "--help"])
    assert "Exit codes" in r.output and "130" in r.output
