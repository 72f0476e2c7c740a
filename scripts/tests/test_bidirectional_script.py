"""scripts/probe_bidirectional.py: the two-way motion is the midpoint of the forward motion
and the inverse of the reversed pair's."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from unpwc_svdlo import Odometry
from unpwc_svdlo.data import open_sequence
from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.geometry.se3 import euler_to_matrix
from unpwc_svdlo.train import train_main

from script_runs import TINY, load_script


@pytest.fixture(scope="module")
def probe():
    return load_script("probe_bidirectional")


def motion(angles, t):
    m = np.eye(4)
    m[:3, :3] = euler_to_matrix(torch.tensor(angles, dtype=torch.float64)).numpy()
    m[:3, 3] = t
    return m


def angle(r):
    return np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))


small = st.lists(st.floats(-0.8, 0.8), min_size=3, max_size=3)
shift = st.lists(st.floats(-5, 5), min_size=3, max_size=3)


@settings(max_examples=50, deadline=None)
@given(ra=small, rb=small, ta=shift, tb=shift)
def test_midpoint_halves_the_geodesic(probe, ra, rb, ta, tb):
    a, b = motion(ra, ta), motion(rb, tb)
    m = probe.midpoint(a, b)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    full = angle(a[:3, :3].T @ b[:3, :3])
    assert angle(a[:3, :3].T @ m[:3, :3]) == pytest.approx(full / 2, abs=1e-7)
    assert angle(m[:3, :3].T @ b[:3, :3]) == pytest.approx(full / 2, abs=1e-7)
    np.testing.assert_allclose(m[:3, 3], (a[:3, 3] + b[:3, 3]) / 2, atol=1e-12)
    np.testing.assert_allclose(probe.midpoint(b, a), m, atol=1e-9)
    np.testing.assert_allclose(probe.midpoint(a, a), a, atol=1e-12)
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])


def test_two_way_motion_and_report_on_a_tiny_run(probe, tmp_path):
    simulate(tmp_path / "sim", seq="00", frames=4, seed=3, scene="legacy-street")
    run = train_main(None, tmp_path / "sim", ["00"], [], tmp_path / "run", device="cpu",
                     epochs=1, overrides=TINY)
    weights = run / "last.pt"
    odo = Odometry(weights=weights, device="cpu")
    seq = open_sequence(tmp_path / "sim", "00")
    est = odo.estimator
    p, c = est.prepare(torch.as_tensor(seq[0])), est.prepare(torch.as_tensor(seq[1]))
    with torch.no_grad():                       # as Odometry.run calls the network
        fwd = est.estimate([p], [c])[0].motion  # prev -> cur, as Odometry ships
        back = est.estimate([c], [p])[0].motion  # the reversed pair's motion, cur -> prev
        two = probe.bidirectional(Odometry(weights=weights, device="cpu")).estimator.estimate(
            [p], [c])[0]
    np.testing.assert_allclose(two.motion, probe.midpoint(fwd, np.linalg.inv(back)), atol=1e-5)
    assert np.isfinite(two.score) and two.reason is None

    out = tmp_path / "probe.json"
    probe.main([str(tmp_path / "sim"), "--weights", str(weights), "--out", str(out),
                "--seqs", "00"])
    r = json.loads(out.read_text())
    assert set(r) == {"plain/00", "bidir/00"}
    assert all(np.isfinite(v["t_rel"]) and v["fps"] > 0 for v in r.values())
    with pytest.raises(SystemExit):
        probe.main([str(tmp_path / "sim"), "--weights", str(weights), "--out", str(out),
                    "--modes", "both"])
