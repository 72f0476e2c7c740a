"""The simulated splits (unpwc_svdlo.data.splits) and scripts/make_sim_data.py, which writes
them."""

import json

import pytest

from script_runs import load_script
from unpwc_svdlo.data import splits
from unpwc_svdlo.data.splits import HELD_OUT_SCENE, HELD_OUT_SENSOR, SeqSpec


@pytest.fixture(scope="module")
def sim():
    return load_script("make_sim_data")


def _roles(name):
    return {r: set(splits.names(name, r)) for r in splits.ROLES}


def test_legacy_split_is_the_shipped_weights_data():
    r = _roles("legacy")
    assert not r["train"] & r["val"] and not r["train"] & r["test"] and not r["val"] & r["test"]
    assert r["test"] == {"07", "08", "09", "10"} and r["other"] == {"12"}
    assert r["val"] == {"11", "13", "14", "15", "16", "17", "18"} and len(r["train"]) == 79
    legacy = splits.split("legacy")
    assert all(legacy[s].seed == 1000 + int(s) for s in legacy)
    assert all(legacy[s].frames == 400 and legacy[s].scene == "legacy-street" for s in r["test"])
    assert legacy["12"].scene == "legacy-tunnel"


def test_cross_domain_test_sequences_are_unseen_in_training_and_validation():
    xd = splits.split("cross-domain")
    r = _roles("cross-domain")
    seen = [xd[s] for s in r["train"] | r["val"]]
    assert all(s.scene != HELD_OUT_SCENE and s.sensor != HELD_OUT_SENSOR for s in seen)
    test = [xd[s] for s in r["test"]]
    # Leave one family out, leave one sensor out, and both at once.
    assert any(s.scene == HELD_OUT_SCENE and s.sensor != HELD_OUT_SENSOR for s in test)
    assert any(s.scene != HELD_OUT_SCENE and s.sensor == HELD_OUT_SENSOR for s in test)
    assert any(s.scene == HELD_OUT_SCENE and s.sensor == HELD_OUT_SENSOR for s in test)
    assert all(s.scene == HELD_OUT_SCENE or s.sensor == HELD_OUT_SENSOR for s in test)
    assert len({s.seed for s in xd.values()}) == len(xd)       # no seed used twice
    trained = {(s.scene, s.sensor) for s in seen if s.role == "train"}
    assert len(trained) == len(splits.TRAIN_SCENES) * len(splits.TRAIN_SENSORS)


def test_every_seen_family_and_sensor_has_one_validation_drive_and_the_test_seeds_stay():
    xd = splits.split("cross-domain")
    val = [xd[s] for s in splits.names("cross-domain", "val")]
    pairs = sorted((s.scene, s.sensor) for s in val)
    assert pairs == sorted((f, s) for f in splits.TRAIN_SCENES if f != "tunnel"
                           for s in splits.TRAIN_SENSORS)
    # the second round of validation drives was drawn after everything else: the test
    # drives (and every sequence before them) keep the seeds of their first release
    assert {s: xd[s].seed for s in splits.names("cross-domain", "test")} == {
        "test-suburban-hdl64-00": 1599425941, "test-suburban-vlp16-00": 1996392176,
        "test-suburban-os128-00": 812872917, "test-urban-hdl32-00": 2094482558,
        "test-rural-hdl32-00": 1702948192, "test-highway-hdl32-00": 1393542388,
        "test-suburban-hdl32-00": 1168428499}


def test_every_cross_domain_test_drive_is_long_enough_for_the_kitti_metric():
    from unpwc_svdlo.data.simulate import drive_metres

    xd = splits.split("cross-domain")
    for name in splits.names("cross-domain", "test") + splits.names("cross-domain", "other"):
        assert drive_metres(xd[name].config()) >= 200.0, name
    for name in splits.names("cross-domain", "val"):
        assert drive_metres(xd[name].config()) >= 130.0, name


def test_unknown_names_are_clear_errors(sim, tmp_path):
    with pytest.raises(ValueError, match="unknown split 'nope'"):
        splits.split("nope")
    with pytest.raises(ValueError, match="role must be one of"):
        splits.names("legacy", "training")
    with pytest.raises(SystemExit) as err:
        sim.main([str(tmp_path), "--split", "legacy", "--only", "07,99", "--workers", "1"])
    assert "unknown sequences ['99']" in str(err.value)
    with pytest.raises(SystemExit) as err:
        sim.main([str(tmp_path), "--split", "nope"])
    assert "unknown split 'nope'" in str(err.value)
    assert not any(tmp_path.iterdir())   # nothing written before the checks


def test_writes_the_manifest_and_keeps_what_is_written(sim, tmp_path, monkeypatch, capsys):
    tiny = {"a": SeqSpec("a", "train", "rural", 2, 5, "vlp16"),
            "b": SeqSpec("b", "test", "legacy-street", 2, 6)}
    monkeypatch.setitem(splits.SPLITS, "tiny", tiny)
    monkeypatch.setattr(SeqSpec, "config", lambda self: _small(self))
    # The workers are processes: run them in this one so the patches hold.
    monkeypatch.setattr(sim, "ProcessPoolExecutor", _InProcess)
    sim.main([str(tmp_path), "--split", "tiny", "--workers", "1"])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["split"] == "tiny" and set(manifest["sequences"]) == {"a", "b"}
    a = manifest["sequences"]["a"]
    assert a["seed"] == 5 and a["sensor"] == "vlp16" and a["frames"] == 2 and a["metres"] > 0
    assert (tmp_path / "sequences" / "b" / "velodyne" / "000001.bin").is_file()
    sim.main([str(tmp_path), "--split", "tiny", "--workers", "1"])
    assert capsys.readouterr().out.count("already written") == 2
    with pytest.raises(SystemExit, match="holds the 'tiny' split"):
        sim.main([str(tmp_path), "--split", "legacy", "--only", "07"])


def test_scans_option_writes_every_sequence_raw_or_compensated(sim, tmp_path, monkeypatch):
    """``--scans compensated`` writes the split's drives (same seeds) with motion-compensated
    scans, ``--scans raw`` with raw ones; a folder holding the other kind is refused, as is
    an unknown value."""
    import numpy as np

    tiny = {"a": SeqSpec("a", "val", "urban", 3, 5, "vlp16", motion_compensated=False)}
    monkeypatch.setitem(splits.SPLITS, "tiny", tiny)
    monkeypatch.setattr(SeqSpec, "config", lambda self: _small(self))
    monkeypatch.setattr(sim, "ProcessPoolExecutor", _InProcess)
    scans = {}
    for kind in ("raw", "compensated"):
        sim.main([str(tmp_path / kind), "--split", "tiny", "--workers", "1", "--scans", kind])
        entry = json.loads((tmp_path / kind / "manifest.json").read_text())["sequences"]["a"]
        assert entry["motion_compensated"] is (kind == "compensated")
        scans[kind] = np.fromfile(tmp_path / kind / "sequences" / "a" / "velodyne" /
                                  "000002.bin", dtype=np.float32)
    assert scans["raw"].shape != scans["compensated"].shape or \
        not np.array_equal(scans["raw"], scans["compensated"])
    with pytest.raises(SystemExit, match="holds a with compensated scans"):
        sim.main([str(tmp_path / "compensated"), "--split", "tiny", "--scans", "raw"])
    with pytest.raises(SystemExit, match="--scans must be one of"):
        sim.main([str(tmp_path / "x"), "--split", "tiny", "--scans", "deskewed"])
    assert not (tmp_path / "x").exists()


def _small(spec):
    from unpwc_svdlo.data.simulate import SimConfig

    return SimConfig(frames=spec.frames, seed=spec.seed, scene=spec.scene, sensor=spec.sensor,
                     motion_compensated=spec.motion_compensated, azimuth_steps=64)


class _InProcess:
    def __init__(self, *_, initializer=None, initargs=()):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, arg):
        from concurrent.futures import Future

        f = Future()
        f.set_result(fn(arg))
        return f
