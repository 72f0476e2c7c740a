"""Every motion and pose is a rigid transform to float64 precision, however many frames
compose it: the projection helpers on 10,000 frames, and ``Odometry`` in both modes."""

import numpy as np
import pytest
import torch

from unpwc_svdlo import Odometry
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.geometry import accumulate, compose, euler_to_matrix, nearest_rigid, to_matrix
from unpwc_svdlo.model import ModelConfig

from stand_ins import GroundTruthStandIn

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)
FRAMES = 10_000


def rigidity(poses) -> tuple[float, float]:
    """max |RᵀR - I| and max |det R - 1| over (..., 4, 4) poses."""
    r = np.asarray(poses, dtype=np.float64)[..., :3, :3]
    gram = np.swapaxes(r, -1, -2) @ r
    return float(np.abs(gram - np.eye(3)).max()), float(np.abs(np.linalg.det(r) - 1).max())


def float32_motions(k, seed=0) -> torch.Tensor:
    """(k, 4, 4) point motions as the network gives them: rotations built in float32 from
    small angles (orthonormal only to float32 precision), metre-sized translations."""
    rng = np.random.default_rng(seed)
    angles = torch.from_numpy(rng.normal(0.0, 0.02, (k, 3))).float()
    shifts = torch.from_numpy(rng.normal(0.0, 1.0, (k, 3)) + [1.0, 0.0, 0.0]).float()
    return to_matrix(euler_to_matrix(angles), shifts).double()


def test_nearest_rigid():
    r = np.eye(4)
    r[:3, :3] = euler_to_matrix(torch.tensor([0.3, -0.2, 1.1], dtype=torch.float64)).numpy()
    r[:3, 3] = [1.0, -2.0, 0.5]
    np.testing.assert_allclose(nearest_rigid(r), r, rtol=0, atol=1e-14)   # a rotation stays
    off = r.copy()
    off[:3, :3] *= 1.0 + 1e-4                                           # not a rotation
    off[:3, :3] += 1e-5 * np.arange(9).reshape(3, 3)
    off[3] = [1e-3, 0.0, 0.0, 1.0]
    fixed = nearest_rigid(off)
    assert max(rigidity(fixed)) < 1e-14
    np.testing.assert_allclose(fixed[:3, :3], r[:3, :3], atol=1e-4)
    np.testing.assert_array_equal(fixed[:3, 3], off[:3, 3])
    np.testing.assert_array_equal(fixed[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(off[3], [1e-3, 0, 0, 1])               # input untouched
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])                              # det -1: a rotation
    assert np.linalg.det(nearest_rigid(mirror)[:3, :3]) == pytest.approx(1.0, abs=1e-14)
    batch = np.stack([off, np.full((4, 4), np.nan), r])                  # NaN passes through
    out = nearest_rigid(batch)
    assert np.isnan(out[1]).all() and np.allclose(out[[0, 2]], [fixed, nearest_rigid(r)])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        nearest_rigid(np.eye(3))


def test_ten_thousand_composed_frames_stay_rigid():
    motions = float32_motions(FRAMES)
    inverse = torch.linalg.inv(motions).numpy()
    raw = np.eye(4)                          # the plain float64 product drifts
    for m in inverse:
        raw = raw @ m
    assert rigidity(raw)[0] > 1e-6
    pose, poses = np.eye(4), []
    for m in inverse:                        # the way Odometry composes its poses
        pose = compose(pose, nearest_rigid(m))
        poses.append(pose)
    gram, det = rigidity(np.stack(poses))
    assert gram < 1e-12 and det < 1e-12
    acc = accumulate(motions.float())        # the network's float32 matrices as given
    assert acc.dtype == torch.float64 and acc.shape == (FRAMES + 1, 4, 4)
    gram, det = rigidity(acc.numpy())
    assert gram < 1e-12 and det < 1e-12
    np.testing.assert_allclose(acc.numpy()[1:], np.stack(poses), atol=1e-6)
    # Where the motions are exact rotations, projecting changes nothing but rounding.
    exact = accumulate(to_matrix(euler_to_matrix(torch.full((50, 3), 0.01,
                                                            dtype=torch.float64)),
                                 torch.ones(50, 3, dtype=torch.float64)))
    plain = [np.eye(4)]
    for m in torch.linalg.inv(to_matrix(euler_to_matrix(torch.full((50, 3), 0.01,
                                                                   dtype=torch.float64)),
                                        torch.ones(50, 3, dtype=torch.float64))).numpy():
        plain.append(plain[-1] @ m)
    np.testing.assert_allclose(exact.numpy(), np.stack(plain), rtol=0, atol=1e-12)


def test_accumulate_keeps_non_finite_motions_non_finite():
    motions = float32_motions(4)
    motions[2] = float("nan")
    poses = accumulate(motions).numpy()
    assert np.isfinite(poses[:3]).all() and np.isnan(poses[3:]).all()


# Rotations made slightly non-orthonormal (scaled and sheared by about 1e-4), as a float32
# network may give them.
SKEW = np.eye(4)
SKEW[:3, :3] += 1e-4 * np.array([[1.0, 0.5, 0.0], [0.0, -1.0, 0.3], [0.2, 0.0, 2.0]])


@pytest.fixture(scope="module")
def street():
    scans, poses, _ = simulate_sequence(SimConfig(frames=5, seed=0, scene="legacy-street"))
    return scans, poses


@pytest.mark.parametrize("refine", [None, "p2pl"])
def test_odometry_poses_are_rigid_in_both_modes(street, refine):
    scans, poses = street
    odo = Odometry(TINY, model=GroundTruthStandIn(scans, poses, perturb=SKEW), preprocess=PRE, device="cpu",
                   refine=refine)
    traj = odo.run(scans, progress=False)
    gram, det = rigidity(traj.poses)
    assert gram < 1e-12 and det < 1e-12
    np.testing.assert_allclose(traj.poses[:, :3, 3], poses[:, :3, 3], atol=0.05)
    odo.reset()                                  # stepping, and a skipped frame's guess
    stepped = [odo.step(s) for s in scans[:3]]
    with pytest.warns(UserWarning, match="frame 3 skipped"):
        stepped.append(odo.step(np.zeros((0, 4), np.float32)))
    assert max(rigidity(np.stack(stepped))) < 1e-12
    assert max(rigidity(odo.estimator.velocity)) < 1e-12


def test_run_writes_rigid_cam0_poses_whatever_the_calibration(tmp_path):
    """``unpwc-svdlo run``'s KITTI file (cam0 frame, ``Tr @ P @ inv(Tr)``) holds rotations
    even where the calibration's Tr is orthonormal only to a few digits."""
    import re

    from typer.testing import CliRunner

    from unpwc_svdlo.cli import app
    from unpwc_svdlo.data import read_kitti_poses, simulate
    from unpwc_svdlo.model import UnPWCSVDLO

    folder = simulate(tmp_path / "root", seq="00", frames=4, seed=2, scene="legacy-street")
    calib = (folder / "calib.txt").read_text()
    tr = np.array(re.search(r"^Tr: (.*)$", calib, re.M)[1].split(), dtype=np.float64)
    tr[[1, 6]] *= [1.0 + 1e-4, 1.0 - 1e-4]           # a rotation block that is not quite one
    (folder / "calib.txt").write_text(re.sub(r"^Tr: .*$", "Tr: " + " ".join(
        f"{v:.12e}" for v in tr), calib, flags=re.M))
    torch.manual_seed(0)
    torch.save({"config": {"model": TINY.to_dict()}, "model": UnPWCSVDLO(TINY).state_dict()},
               tmp_path / "w.pt")
    r = CliRunner().invoke(app, ["run", "--data", str(tmp_path / "root"), "--seq", "00",
                                 "--out", str(tmp_path / "out"), "--weights",
                                 str(tmp_path / "w.pt"), "--device", "cpu", "--no-progress"])
    assert r.exit_code == 0, r.output
    gram, det = rigidity(read_kitti_poses(tmp_path / "out" / "00.txt"))
    assert gram < 1e-8 and det < 1e-8                # the text format's 10 digits
