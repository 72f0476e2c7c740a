"""scripts/pose_error_budget.py: trajectories with parts of each pose taken from the truth."""

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st

from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.geometry.se3 import euler_to_matrix
from unpwc_svdlo.train import train_main

from script_runs import TINY, load_script


@pytest.fixture(scope="module")
def budget():
    return load_script("pose_error_budget")


def trajectory(seed, n=6, noise=1.0):
    g = torch.Generator().manual_seed(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        rel = np.eye(4)
        rel[:3, :3] = euler_to_matrix(0.05 * noise * torch.randn(3, generator=g,
                                                                 dtype=torch.float64)).numpy()
        rel[:3, 3] = (torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
                      + 0.1 * noise * torch.randn(3, generator=g, dtype=torch.float64)).numpy()
        poses.append(poses[-1] @ rel)
    return np.asarray(poses)


def rel(poses, i):
    return np.linalg.inv(poses[i]) @ poses[i + 1]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6))
@example(seed=363051)
def test_taking_parts_from_the_truth(budget, seed):
    gt, est = trajectory(seed), trajectory(seed + 1)
    np.testing.assert_allclose(budget.with_truth(est, gt, ""), est, atol=1e-9)
    np.testing.assert_allclose(budget.with_truth(est, gt, "rpyXYZ"), gt, atol=1e-9)
    rot = budget.with_truth(est, gt, "rpy")       # the truth's rotations, est's translations
    xyz = budget.with_truth(est, gt, "XYZ")       # the other way round
    for i in range(len(gt) - 1):
        np.testing.assert_allclose(rel(rot, i)[:3, :3], rel(gt, i)[:3, :3], atol=1e-9)
        # 1e-9 throughout: the trajectory is composed and taken apart again, and the kept
        # rotation goes through the log and exp maps (seed 363051 is 9.5e-12 off)
        np.testing.assert_allclose(rel(rot, i)[:3, 3], rel(est, i)[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rel(xyz, i)[:3, :3], rel(est, i)[:3, :3], atol=1e-9)
        np.testing.assert_allclose(rel(xyz, i)[:3, 3], rel(gt, i)[:3, 3], atol=1e-9)
        # only the yaw of the error is left: R_rp R_true^T turns about z alone
        e = budget.rotation_vector(rel(budget.with_truth(est, gt, "rp"), i)[:3, :3]
                                   @ rel(gt, i)[:3, :3].T)
        want = budget.rotation_vector(rel(est, i)[:3, :3] @ rel(gt, i)[:3, :3].T)
        np.testing.assert_allclose(e, [0.0, 0.0, want[2]], atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), gain=st.floats(0.5, 1.5), bias=st.floats(-0.2, 0.2))
def test_turn_gain_finds_a_scaled_and_shifted_yaw(budget, seed, gain, bias):
    """A trajectory whose every yaw is gain * the truth's + bias (degrees) gives back both;
    the truth against itself gives gain 1, no bias, no error."""
    rng = np.random.default_rng(seed)
    yaws = rng.uniform(-2.0, 2.0, size=12)
    def drive(ys):
        poses = [np.eye(4)]
        for y in ys:
            rel = np.eye(4)
            rel[:3, :3] = euler_to_matrix(torch.tensor([0.0, 0.0, np.radians(y)],
                                                       dtype=torch.float64)).numpy()
            rel[0, 3] = 1.0
            poses.append(poses[-1] @ rel)
        return np.asarray(poses)
    gt = drive(yaws)
    np.testing.assert_allclose(budget.frame_yaws(gt), yaws, atol=1e-9)
    r = budget.turn_gain(drive(gain * yaws + bias), gt)
    assert r["gain"] == pytest.approx(gain, abs=1e-7)
    assert r["bias_deg"] == pytest.approx(bias, abs=1e-7)
    assert r["residual_std_deg"] == pytest.approx(0.0, abs=1e-7)
    same = budget.turn_gain(gt, gt)
    assert same["gain"] == pytest.approx(1.0) and same["error_std_deg"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="true yaw must vary"):
        budget.turn_gain(drive(np.zeros(5)), drive(np.zeros(5)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), bias=st.floats(-0.3, 0.3), dx=st.floats(-0.2, 0.2))
def test_axis_errors_find_a_pitch_bias_and_a_forward_offset(budget, seed, bias, dx):
    """Every estimated pose is the truth's turned by ``bias`` degrees of pitch (on the left,
    so that R_est R_true^T is that pitch) and moved ``dx`` metres forward: the means give
    both back, every spread is 0 and every other axis is 0."""
    gt = trajectory(seed)
    est = [np.eye(4)]
    tilt = euler_to_matrix(torch.tensor([0.0, np.radians(bias), 0.0],
                                        dtype=torch.float64)).numpy()
    for i in range(len(gt) - 1):
        r = rel(gt, i).copy()
        r[:3, :3] = tilt @ r[:3, :3]
        r[0, 3] += dx
        est.append(est[-1] @ r)
    a = budget.axis_errors(np.asarray(est), gt)
    assert a["p"]["mean_deg"] == pytest.approx(bias, abs=1e-9)
    assert a["X"]["mean_m"] == pytest.approx(dx, abs=1e-9)
    for c in "rpy":
        assert a[c]["std_deg"] == pytest.approx(0.0, abs=1e-7)
    for c in "XYZ":
        assert a[c]["std_m"] == pytest.approx(0.0, abs=1e-9)
    assert a["r"]["mean_deg"] == pytest.approx(0.0, abs=1e-9)
    assert a["y"]["mean_deg"] == pytest.approx(0.0, abs=1e-9)
    assert a["Y"]["mean_m"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="same length"):
        budget.axis_errors(gt[:3], gt)


def test_report_on_a_tiny_run(budget, tmp_path, capsys):
    simulate(tmp_path / "sim", seq="00", frames=6, seed=3, scene="legacy-street")
    run = train_main(None, tmp_path / "sim", ["00"], [], tmp_path / "run", device="cpu",
                     epochs=1, overrides=TINY)
    r = budget.main([str(tmp_path / "sim"), "--weights", str(run / "last.pt"), "--seqs", "00",
                     "--json", str(tmp_path / "r.json"), "--save-poses",
                     str(tmp_path / "poses")])["00"]
    assert set(r) == set(budget.VARIANTS) | {"turn", "axes"}
    axes = r.pop("axes")
    assert set(axes) == set("rpyXYZ")
    saved = np.loadtxt(tmp_path / "poses" / "00.txt")
    assert saved.shape == (6, 12)
    turn = r.pop("turn")          # the tiny street may drive straight: then no fit
    assert turn is None or set(turn) >= {"gain", "bias_deg", "residual_std_deg", "corr"}
    assert r["none"]["t_rel"] > 0
    assert all(np.isfinite(v["t_rel"]) and np.isfinite(v["r_rel"]) for v in r.values())
    assert r["rpy"]["r_rel"] == pytest.approx(0.0, abs=1e-6)   # the truth's rotations
    assert "sequence 00" in capsys.readouterr().out
