"""benchmarks/cross_domain.py on tiny inputs: it simulates the missing test sequences, runs
learned and classical methods on the same frames, scores them, reads real scans from
.bin.xz checked against SHA256SUMS, and writes its tables; a rerun reuses the results."""

import hashlib
import importlib.util
import json
import lzma

import numpy as np
import pytest

from script_runs import BENCHMARKS, load_script
from unpwc_svdlo.data import splits
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.data.splits import SeqSpec


@pytest.fixture
def xd(monkeypatch):
    tiny = {"test-a": SeqSpec("test-a", "test", "rural", 4, 5, "vlp16"),
            "other-b": SeqSpec("other-b", "other", "tunnel", 3, 6, "vlp16"),
            "val-c": SeqSpec("val-c", "val", "urban", 7, 7, "vlp16")}
    monkeypatch.setitem(splits.SPLITS, "cross-domain", tiny)
    monkeypatch.setattr(SeqSpec, "config", lambda s: SimConfig(
        frames=s.frames, seed=s.seed, scene=s.scene, sensor=s.sensor, azimuth_steps=200))
    return load_script("cross_domain", BENCHMARKS)


def _real(folder, corrupt=False):
    velo = folder / "velodyne"
    velo.mkdir(parents=True)
    scans = simulate_sequence(SimConfig(frames=3, seed=9, scene="urban", sensor="hdl64",
                                        azimuth_steps=300))[0]
    lines = []
    for i, s in enumerate(scans):
        raw = s.tobytes()
        (velo / f"{i:06d}.bin.xz").write_bytes(lzma.compress(raw[:-16] if corrupt and i == 1
                                                             else raw))
        lines.append(f"{hashlib.sha256(raw).hexdigest()}  velodyne/{i:06d}.bin")
    (folder / "SHA256SUMS").write_text("\n".join(lines) + "\n")
    return folder


HAVE_KISS = importlib.util.find_spec("kiss_icp") is not None


def odometry_inits(monkeypatch, *keys) -> list:
    """A list that gets, for every Odometry built from now on, the tuple of its keyword
    arguments ``keys`` (None where not given)."""
    from unpwc_svdlo import odometry
    seen = []
    real_init = odometry.Odometry.__init__

    def spy(self, *args, **kw):
        seen.append(tuple(kw.get(k) for k in keys))
        real_init(self, *args, **kw)
    monkeypatch.setattr(odometry.Odometry, "__init__", spy)
    return seen


def test_scores_every_method_on_the_same_frames(xd, tmp_path):
    real = _real(tmp_path / "real")
    out = tmp_path / "out"
    methods = ("lite", "lite@2", "po2pl") + (("kiss",) if HAVE_KISS else ())
    xd.main([str(tmp_path / "data"), str(out), "--methods", ",".join(methods),
             "--real", str(real), "--threads", "1"])
    res = json.loads((out / "cross_domain.json").read_text())
    for m in methods:
        for n in ("test-a", "other-b"):
            r = res[f"{m}/{n}"]
            assert r["frames"] == (4 if n == "test-a" else 3) and np.isfinite(r["t_rel"])
        assert len(res[f"real/{m}"]["poses"]) == 3
    # Agreement with itself is exact; the two classical references are each other's scale.
    assert res["real/po2pl"]["vs_po2pl"] == [0.0, 0.0]
    assert ("vs_kiss" in res["real/lite"]) == HAVE_KISS
    if HAVE_KISS:
        assert res["real/kiss"]["vs_kiss"] == [0.0, 0.0]
        assert res["real/po2pl"]["vs_kiss"] == res["real/kiss"]["vs_po2pl"]
    # A second network pass a pair changes the learned poses (the same network, moved frames).
    assert res["lite@2/test-a"]["t_rel"] != res["lite/test-a"]["t_rel"]
    md = (out / "cross_domain.md").read_text()
    assert "| test-a |" in md and "3 real scans" in md and "mean t_rel, tunnel apart" in md
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert set(manifest["sequences"]) == {"test-a", "other-b"}
    # A rerun keeps the results and runs nothing again.
    before = (out / "cross_domain.json").read_text()
    xd.run_method = None   # would fail if called
    xd.main([str(tmp_path / "data"), str(out), "--methods", ",".join(methods),
             "--real", str(real)])
    assert json.loads(before).keys() == json.loads((out / "cross_domain.json").read_text()).keys()


def test_bad_arguments_and_corrupt_real_scans(xd, tmp_path, monkeypatch):
    with pytest.raises(SystemExit, match="unknown methods"):
        xd.main([str(tmp_path), str(tmp_path / "o"), "--methods", "lite,icp"])
    for bad in ("po2pl@2", "lite@0", "lite@two", "po2pl+adapt", "lite+p2pl+adapt", "lite+x",
                "mine+adapt", "lite+p2pl+deskew", "lite+deskew+adapt", "lite+deskew+deskew"):
        with pytest.raises(SystemExit, match="unknown methods"):
            xd.main([str(tmp_path), str(tmp_path / "o"), "--methods", bad])
    with pytest.raises(SystemExit, match="unknown test sequences"):
        xd.main([str(tmp_path), str(tmp_path / "o"), "--seqs", "test-z"])
    with pytest.raises(SystemExit, match="unknown val sequences"):   # test ones are not val
        xd.main([str(tmp_path), str(tmp_path / "o"), "--role", "val", "--seqs", "test-a"])
    with pytest.raises(SystemExit, match="not a method"):
        xd.main([str(tmp_path), str(tmp_path / "o"), "--weights", "lite=x.pt"])
    with pytest.raises(SystemExit, match="no such folder"):
        xd.main([str(tmp_path), str(tmp_path / "o"), "--real", str(tmp_path / "none")])
    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda n, *a: None if n == "kiss_icp" else find(n, *a))
    with pytest.raises(SystemExit, match="kiss needs kiss-icp"):
        xd.main([str(tmp_path), str(tmp_path / "o"), "--methods", "po2pl,kiss"])
    real = _real(tmp_path / "bad", corrupt=True)
    with pytest.raises(ValueError, match="does not match its SHA256SUMS"):
        xd.real_scans(real, tmp_path / "work")


def test_adapt_methods_fine_tune_on_the_sequence_and_role_val_scores_validation(xd, tmp_path):
    """``lite+adapt`` adapts the network on the unlabeled sequence before running it (a
    summary is kept, the poses change); ``--role val`` scores the validation sequences only."""
    out = tmp_path / "out"
    xd.main([str(tmp_path / "data"), str(out), "--role", "val", "--methods",
             "lite,lite+adapt", "--threads", "1"])
    res = json.loads((out / "cross_domain.json").read_text())
    assert {k for k in res if not k.startswith("_")} == {"lite/val-c", "lite+adapt/val-c"}
    summary = res["lite+adapt/val-c"]["adapt"]
    assert summary["steps"] > 0 and summary["kept"] in ("last", "earlier", "initial")
    assert summary["loss_after"] <= summary["loss_before"]   # the kept state is never worse
    assert "adapt" not in res["lite/val-c"]
    if summary["kept"] != "initial":
        assert res["lite+adapt/val-c"]["t_rel"] != res["lite/val-c"]["t_rel"]
    table = (out / "cross_domain.md").read_text()
    assert "| val-c |" in table and "Simulated validation sequences" in table
    assert "check" not in summary
    # --adapt-check hybrid: the adapt rows carry the check's verdict; a folder scored
    # without it refuses a rerun with it.
    with pytest.raises(SystemExit, match="holds rows scored with --adapt-check none"):
        xd.main([str(tmp_path / "data"), str(out), "--role", "val", "--methods",
                 "lite+adapt", "--adapt-check", "hybrid", "--threads", "1"])
    out2 = tmp_path / "out2"
    xd.main([str(tmp_path / "data"), str(out2), "--role", "val", "--methods", "lite+adapt",
             "--adapt-check", "hybrid", "--threads", "1"])
    check = json.loads((out2 / "cross_domain.json").read_text())["lite+adapt/val-c"]["adapt"]
    assert check["check"]["metric"] == "t_rel" and isinstance(check["check"]["passed"], bool)


def test_refine_config_reaches_the_hybrid_rows(xd, tmp_path, monkeypatch):
    """--refine-config sets the hybrid rows' RefineConfig fields (and only theirs); a field
    that is not one, or a bad value, is refused by name."""
    seen = odometry_inits(monkeypatch, "refine", "refine_config")
    xd.main([str(tmp_path / "data"), str(tmp_path / "out"), "--methods", "lite,lite+p2pl",
             "--seqs", "test-a", "--threads", "1",
             "--refine-config", "max_frames=5,voxel_size=0.4,kernel=none"])
    (plain, none), (hybrid, cfg) = seen
    assert plain is None and none is None and hybrid == "p2pl"
    assert (cfg.max_frames, cfg.voxel_size, cfg.kernel, cfg.iterations) == (5, 0.4, None, 15)
    # A folder's rows all come from one refinement setting: a rerun with the same settings
    # reuses them, one with other settings is refused before anything is written.
    args = [str(tmp_path / "data"), str(tmp_path / "out"), "--methods", "lite+p2pl", "--seqs",
            "test-a", "--threads", "1", "--refine-config"]
    xd.main(args + ["max_frames=5,voxel_size=0.4,kernel=none"])
    assert len(seen) == 2
    before = (tmp_path / "out" / "cross_domain.json").read_text()
    with pytest.raises(SystemExit, match="holds rows scored with --refine-config"):
        xd.main(args + ["max_frames=6"])
    assert (tmp_path / "out" / "cross_domain.json").read_text() == before
    for bad, what in (("frames=3", "takes key=value of"), ("max_frames", "takes key=value"),
                      ("voxel_size=big", "not a number"), ("voxel_size=0", "must be positive")):
        with pytest.raises(SystemExit, match=what):
            xd.main([str(tmp_path / "data"), str(tmp_path / "o2"), "--refine-config", bad])


def test_deskew_modifier_reaches_odometry(xd, tmp_path, monkeypatch):
    """``NAME+deskew[+p2pl]`` runs ``Odometry(deskew=True)``; the plain rows do not deskew,
    and the deskewed poses differ from the raw ones (the scans are moved)."""
    seen = odometry_inits(monkeypatch, "refine", "deskew")
    assert xd.parse_learned("lite+adapt+deskew+p2pl@2") == ("lite", True, "p2pl", 2, True)
    out = tmp_path / "out"
    xd.main([str(tmp_path / "data"), str(out), "--methods", "lite,lite+deskew,lite+deskew+p2pl",
             "--seqs", "test-a", "--threads", "1"])
    assert seen == [(None, False), (None, True), ("p2pl", True)]
    res = json.loads((out / "cross_domain.json").read_text())
    assert res["lite+deskew/test-a"]["t_rel"] != res["lite/test-a"]["t_rel"]
