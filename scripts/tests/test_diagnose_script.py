"""scripts/diagnose_pose.py on a tiny run: its report, against the simulator's ground truth."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.train import train_main

from script_runs import TINY, load_script


@pytest.fixture(scope="module")
def script():
    return load_script("diagnose_pose")


@pytest.fixture(scope="module")
def diagnose(script):
    return script.main


@given(rv=st.lists(st.floats(-1.7, 1.7), min_size=3, max_size=3),   # |rv| < pi
       base=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_rotation_error_is_the_rotation_vector_of_the_difference(script, rv, base):
    """R_est = exp(rv) R_true gives back rv (radians in, degrees out): Rodrigues' formula."""
    from unpwc_svdlo.geometry.se3 import euler_to_matrix
    rv = np.asarray(rv)
    th = np.linalg.norm(rv)
    K = np.array([[0, -rv[2], rv[1]], [rv[2], 0, -rv[0]], [-rv[1], rv[0], 0]])
    E = np.eye(3) + (np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K if th > 0 else 0)
    R_true = euler_to_matrix(torch.tensor(base, dtype=torch.float64)).numpy()
    got = script.rotation_error_deg(E @ R_true, R_true)
    np.testing.assert_allclose(got, np.degrees(rv), atol=1e-6)


@given(axis=st.integers(0, 2), deg=st.floats(-170.0, 170.0))
def test_axis_rotation_turns_about_that_axis(script, axis, deg):
    got = script.rotation_error_deg(script.axis_rotation(axis, deg), np.eye(3))
    want = np.zeros(3)
    want[axis] = deg
    np.testing.assert_allclose(got, want, atol=1e-8)


def test_report_levels_scale_and_loss_minimum(diagnose, tmp_path, capsys):
    simulate(tmp_path / "sim", seq="00", frames=5, seed=3, scene="legacy-street")
    run = train_main(None, tmp_path / "sim", ["00"], [], tmp_path / "run", device="cpu",
                     epochs=1, overrides=TINY)
    out = tmp_path / "report.json"
    diagnose([str(tmp_path / "sim"), "--weights", str(run / "last.pt"), "--config",
              str(run / "config.json"), "--seqs", "00", "--every", "2", "--aligned",
              "--iterate", "2", "--json", str(out)])
    r = json.loads(out.read_text())["00"]
    by_pass = r["level0_forward_ratio_by_pass"]             # the first pass is level 0's answer
    assert len(by_pass) == 2 and np.isfinite(by_pass).all()
    assert by_pass[0] == pytest.approx(r["levels"]["0"]["forward_ratio_mean"], rel=1e-5)
    assert r["pairs"] == 2                                  # pairs (0, 1) and (2, 3)
    assert 0.9 < r["true_translation_norm"] < 1.1          # the simulator drives ~1 m a frame
    assert set(r["levels"]) == {"0", "1", "2", "3"}         # the with-refine head's levels
    for v in r["levels"].values():
        assert np.isfinite(v["forward_ratio_mean"]) and len(v["error_xyz_mean"]) == 3
        assert v["loss"] > 0 and v["translation_norm_aligned"] >= 0
        mean_vec = np.asarray(v["rotation_error_xyz_deg_mean"])     # mean of norms >= norm
        assert len(mean_vec) == 3 and len(v["rotation_error_xyz_deg_std"]) == 3  # of the mean
        assert v["rotation_error_deg_mean"] >= np.linalg.norm(mean_vec) - 1e-9
    # The report's curve is the loss itself: its value at scale 1 is the loss at the true
    # pose. Along the simulator's true translation it is a bowl around the truth (with two
    # pairs of a small scene its lowest grid point may sit a step or two off 1).
    curve = r["loss_by_scale"]
    assert curve["1.0"] == pytest.approx(r["loss_at_truth"], rel=1e-6)
    assert abs(r["loss_argmin_scale_mean"] - 1.0) <= 0.03
    assert min(curve.values()) >= 0.9 * r["loss_at_truth"]
    assert curve["0.9"] > 1.2 * r["loss_at_truth"] and curve["1.1"] > 1.2 * r["loss_at_truth"]
    for ax, turns in r["loss_by_turn_deg"].items():          # no turn is the true pose
        assert turns["0.0"] == pytest.approx(r["loss_at_truth"], rel=1e-5), ax
        assert len(turns) == 11 and min(turns.values()) > 0
    assert "sequence 00: 2 pairs" in capsys.readouterr().out
