"""benchmarks/ring_thinning.py: rings recovered from KITTI's point order and from a raw
simulated scan's elevations, the thinning, the motion difference against closed-form
motions, the whole script on a tiny simulated drive and real-format scans, bad options."""

import json

import numpy as np
import pytest

from script_runs import BENCHMARKS, load_script
from unpwc_svdlo.data.simulate import SENSORS, SimConfig, simulate_sequence

rt = load_script("ring_thinning", BENCHMARKS)


def _kitti_ordered(rings=8, per_ring=90, start=0.14):
    """A scan stored as KITTI's: ring after ring, each counter-clockwise from ``start`` rad
    (just left of forward) round to just right of forward."""
    pts, ids = [], []
    for r in range(rings):
        az = start + np.linspace(0.0, 2 * np.pi - 0.3, per_ring)
        az = np.angle(np.exp(1j * az))                 # wrapped to (-pi, pi]: +pi -> -pi inside
        el = np.deg2rad(2.0 - 0.4 * r)
        d = 10.0 + r
        pts.append(np.c_[d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az),
                         np.full(per_ring, d * np.sin(el)), np.zeros(per_ring)])
        ids.append(np.full(per_ring, r))
    return np.concatenate(pts).astype(np.float32), np.concatenate(ids)


def test_rings_from_order_recovers_every_ring_of_a_kitti_ordered_scan():
    scan, truth = _kitti_ordered()
    assert np.array_equal(rt.rings_from_order(scan), truth)


def test_points_on_the_axis_get_no_ring_and_are_thinned_away():
    scan, truth = _kitti_ordered()
    padded = np.r_[scan, np.zeros((2, 4), np.float32)]   # KITTI's trailing zero points
    rings = rt.rings_from_order(padded)
    assert np.array_equal(rings, np.r_[truth, -1, -1])
    assert len(rt.thin([padded], [rings], 1)[0]) == len(padded)
    assert np.array_equal(rt.thin([padded], [rings], 2)[0], scan[truth % 2 == 0])


def test_a_scan_not_in_kitti_order_is_refused_by_name():
    scan, _ = _kitti_ordered(rings=64, per_ring=200)
    shuffled = scan[np.random.default_rng(0).permutation(len(scan))]
    with pytest.raises(ValueError, match="not in KITTI's laser-by-laser point order"):
        rt.rings_from_order(shuffled)
    with pytest.raises(ValueError, match="expected an"):
        rt.rings_from_order(np.zeros((5, 2)))


def test_beams_of_a_raw_simulated_scan_lie_on_their_nominal_elevations():
    scan = simulate_sequence(SimConfig(frames=2, seed=3, scene="urban", sensor="vlp16",
                                       azimuth_steps=300))[0][0]
    beams = rt.beams_from_elevation(scan, SENSORS["vlp16"].elevation_deg)
    el = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    nominal = np.asarray(SENSORS["vlp16"].elevation_deg)[beams]
    assert np.abs(el - nominal).max() < 1e-3          # float32 points
    assert len(np.unique(beams)) >= 12                # most of the 16 beams hit something
    kept = rt.thin([scan], [beams], 4)[0]
    assert set(np.unique(rt.beams_from_elevation(kept, SENSORS["vlp16"].elevation_deg))) <= \
        {0, 4, 8, 12}


def test_motion_difference_is_the_closed_form_motion_between_two_trajectories():
    def pose(x, pitch):
        c, s = np.cos(pitch), np.sin(pitch)
        t = np.eye(4)
        t[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        t[0, 3] = x
        return t

    ref = np.stack([pose(1.0 * k, 0.0) for k in range(5)])
    est = [np.eye(4)]                                  # each frame's motion, then 0.05 deg up
    for k in range(4):
        est.append(est[-1] @ np.linalg.inv(ref[k]) @ ref[k + 1] @ pose(0.0, np.deg2rad(0.05)))
    est = np.stack(est)
    d = rt.motion_difference(ref, est)
    assert d.shape == (4, 6)
    np.testing.assert_allclose(d[:, 4], 0.05, rtol=1e-6)     # +0.05 deg of pitch a frame
    np.testing.assert_allclose(d[:, [0, 1, 2, 3, 5]], 0.0, atol=1e-4)
    assert np.all(rt.motion_difference(ref, ref) == 0.0)


def test_the_script_on_a_tiny_drive_and_real_format_scans(tmp_path, monkeypatch):
    monkeypatch.setattr(rt, "_sim", lambda key, frames: _tiny_sim(frames))
    real = tmp_path / "real"
    real.mkdir()
    for i in range(4):                                 # a KITTI-ordered scan moving 0.5 m a frame
        s, _ = _kitti_ordered(rings=16, per_ring=120)
        s[:, 0] -= 0.5 * i
        s.tofile(real / f"{i:06d}.bin")
    out = tmp_path / "out"
    rt.main([str(out), "--scans", str(real), "--sim", "urban:vlp16", "--frames", "6",
             "--keep", "2", "--methods", "po2pl", "--window", "3"])
    res = json.loads((out / "ring_thinning.json").read_text())
    rows = {k: v for k, v in res.items() if not k.startswith("_")}
    assert sorted(rows) == ["real / 1 / po2pl", "real / 2 / po2pl",
                            "sim urban:vlp16 / 1 / po2pl", "sim urban:vlp16 / 2 / po2pl"]
    assert rows["real / 2 / po2pl"]["rings"] == 8 and rows["real / 1 / po2pl"]["rings"] == 16
    full = rows["real / 1 / po2pl"]["change"]
    assert all(full[p]["mean"] == 0.0 and full[p]["std"] == 0.0 for p in rt.PARTS)
    sim = rows["sim urban:vlp16 / 2 / po2pl"]
    assert "truth" not in rows["real / 2 / po2pl"] and set(sim["truth"]) == set(rt.PARTS)
    assert sim["windows"]["windows"] == 1 and sim["windows"]["frames"] == 3
    assert "| real | 8 | po2pl |" in (out / "ring_thinning.md").read_text()
    calls = []
    monkeypatch.setattr(rt, "run_method", lambda *a: calls.append(a))
    rt.main([str(out), "--scans", str(real), "--sim", "urban:vlp16", "--frames", "6",
             "--keep", "2", "--methods", "po2pl", "--window", "3"])
    assert calls == []                                 # a rerun skips the rows it holds


def _tiny_sim(frames):
    scans, gt, _ = simulate_sequence(SimConfig(frames=frames, seed=5, scene="urban",
                                               sensor="vlp16", azimuth_steps=400))
    el = SENSORS["vlp16"].elevation_deg
    return scans, [rt.beams_from_elevation(s, el) for s in scans], np.asarray(gt)


@pytest.mark.parametrize("args, message", [
    (["--sim", "urban:hdl64", "--keep", "0"], "--keep '0': expected positive integers"),
    (["--sim", "urban:hdl64", "--keep", "a"], "--keep 'a': expected positive integers"),
    (["--sim", "urban:hdl64", "--methods", "gicp"], "known methods are"),
    ([], "give --scans FOLDER, --sim scene:sensor or both"),
    (["--sim", "mall:hdl64"], "not a scene:sensor pair of the realism check"),
    (["--sim", "urban:hdl64", "--window", "2"], "must be at least 3"),
    (["--scans", "/nonexistent/scans"], "no such folder"),
])
def test_bad_options_get_one_line_naming_the_problem(tmp_path, args, message):
    with pytest.raises(SystemExit) as e:
        rt.main([str(tmp_path / "out"), *args])
    assert message in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()
