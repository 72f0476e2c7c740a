"""Deskewing (unpwc_svdlo.data.deskew) against an independent reference (the matrix
exponential of each point's twist) and the simulator's motion-compensated scans, and the
Odometry option that applies it before preprocessing."""

import types
import warnings

import numpy as np
import pytest
import torch
from scipy.linalg import logm

from unpwc_svdlo import Odometry
from unpwc_svdlo import estimator as estimator_module
from unpwc_svdlo.data.deskew import deskew, sweep_times
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.eval import baselines
from unpwc_svdlo.geometry import nearest_rigid, se3_log
from unpwc_svdlo.model import ModelConfig

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)
SIM = dict(frames=5, seed=3, scene="urban", sensor="hdl64", azimuth_steps=256)  # 10 m/s


@pytest.fixture(scope="module")
def sweeps():
    """The same drive raw (columns fired across the sweep) and motion-compensated."""
    raw, poses, _ = simulate_sequence(SimConfig(**SIM))
    comp, poses_c, _ = simulate_sequence(SimConfig(motion_compensated=True, **SIM))
    assert np.array_equal(poses, poses_c)
    return raw, comp, poses


def hat(xi):
    m = torch.zeros(xi.shape[:-1] + (4, 4), dtype=torch.float64)
    w, v = xi[..., :3], xi[..., 3:]
    m[..., 0, 1], m[..., 0, 2], m[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    m[..., 1, 0], m[..., 2, 0], m[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    m[..., :3, 3] = v
    return m


def scipy_twist(m: np.ndarray) -> torch.Tensor:
    """[w, v] of a rigid transform by scipy's matrix logarithm."""
    log = torch.from_numpy(np.real(logm(m)))
    return torch.cat([torch.stack([log[2, 1], log[0, 2], log[1, 0]]), log[:3, 3]])


def reference(points: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Each point moved by expm((s - 0.5) hat(log(motion))), one matrix exponential a point,
    with the twist from scipy's matrix logarithm."""
    xi = scipy_twist(motion)
    s = torch.from_numpy(sweep_times(points.astype(np.float64))) - 0.5
    m = torch.linalg.matrix_exp(hat(s[:, None] * xi))
    p = torch.from_numpy(points[:, :3].astype(np.float64))
    return (m[:, :3, :3] @ p[..., None])[..., 0].numpy() + m[:, :3, 3].numpy()


def motion(yaw_deg, t, pitch_deg=0.0):
    from unpwc_svdlo.geometry import euler_to_matrix
    m = np.eye(4)
    m[:3, :3] = euler_to_matrix(torch.tensor([0.0, np.radians(pitch_deg), np.radians(yaw_deg)],
                                             dtype=torch.float64)).numpy()
    m[:3, 3] = t
    return m


def test_sweep_times_follow_the_clockwise_sweep():
    pts = np.array([[-1.0, 1e-9, 0], [0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, -1e-9, 0]])
    np.testing.assert_allclose(sweep_times(pts), [0.0, 0.25, 0.5, 0.75, 1.0], atol=1e-8)
    t = sweep_times(torch.from_numpy(pts).float())
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_allclose(t.numpy(), sweep_times(pts), atol=1e-6)
    assert baselines.sweep_times is sweep_times      # the KISS-ICP baseline uses the same


@pytest.mark.parametrize("m", [motion(2.0, [1.2, -0.1, 0.05], 0.3), motion(0.001, [0.8, 0, 0]),
                               motion(40.0, [3.0, 1.0, -0.5], 5.0), motion(0.0, [1.0, 0, 0])])
def test_deskew_equals_the_matrix_exponential_per_point(m):
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-60, 60, (2000, 3)), rng.uniform(0, 1, 2000)]
    out = deskew(torch.from_numpy(pts), m).numpy()
    np.testing.assert_allclose(out[:, :3], reference(pts, m), atol=1e-9)
    np.testing.assert_array_equal(out[:, 3], pts[:, 3])          # intensity kept
    out32 = deskew(torch.from_numpy(pts).float(), m)
    assert out32.dtype == torch.float32
    np.testing.assert_allclose(out32[:, :3].numpy(), reference(pts, m), atol=1e-4)
    np.testing.assert_allclose(se3_log(m).numpy(), scipy_twist(m).numpy(), atol=1e-9)


def test_identity_motion_leaves_the_points_as_they_are():
    pts = torch.randn(100, 4)
    assert torch.equal(deskew(pts, np.eye(4)), pts)
    with pytest.raises(ValueError, match="shape"):
        deskew(torch.zeros(5, 2), np.eye(4))


def test_true_motion_turns_raw_scans_into_the_compensated_ones(sweeps):
    """The convention pinned against the simulator: a raw scan deskewed with its frame's
    true sensor motion inv(pose_{k-1}) @ pose_k is the motion-compensated scan to about a
    centimetre on average, 20x closer than the raw scan (the rest: the suspension's pitch,
    roll and heave change within the sweep, which no constant velocity follows); the
    inverse motion doubles the distortion instead."""
    raw, comp, poses = sweeps
    for k in range(1, len(raw)):
        m = np.linalg.inv(poses[k - 1]) @ poses[k]
        dist = lambda pts: np.linalg.norm(pts[:, :3] - comp[k][:, :3], axis=1)  # noqa: E731
        err = dist(deskew(torch.from_numpy(raw[k]), m).numpy())
        before = dist(raw[k])
        wrong = dist(deskew(torch.from_numpy(raw[k]), np.linalg.inv(m)).numpy())
        assert before.mean() > 0.2                           # 10 m/s: a metre a sweep
        assert err.mean() < 0.015 and np.median(err) < 0.01
        assert err.mean() < before.mean() / 15
        assert wrong.mean() > 1.8 * before.mean()


class MotionStandIn(torch.nn.Module):
    """Returns the true point motion inv(P_{k+1}) @ P_k of the n-th pair it is called on
    (frames go through one pair at a time), in UnPWCSVDLO's convention."""

    def __init__(self, poses):
        super().__init__()
        self.poses, self.calls = poses, 0

    def forward(self, sp, sn, tp, tn):
        ms = []
        for _ in range(sp.shape[0]):
            k = self.calls
            self.calls += 1
            ms.append(torch.from_numpy(np.linalg.inv(self.poses[k + 1]) @ self.poses[k]).float())
        m = torch.stack(ms)
        return types.SimpleNamespace(R=m[:, :3, :3], T=m[:, :3, 3], eigvals=None)


def recording(monkeypatch):
    seen = []
    real = estimator_module.preprocess

    def record(pts, cfg):
        seen.append(pts.clone())
        return real(pts, cfg)
    monkeypatch.setattr(estimator_module, "preprocess", record)
    return seen


def test_odometry_deskews_each_scan_with_the_motion_before_it(sweeps, monkeypatch):
    raw, comp, poses = sweeps
    seen = recording(monkeypatch)
    odo = Odometry(TINY, model=MotionStandIn(poses), preprocess=PRE, device="cpu", deskew=True,
                   refine=None)
    for scan in raw:
        odo.step(scan)
    assert len(seen) == len(raw)
    for k in (0, 1):                   # no motion known yet: the scans as they came
        np.testing.assert_array_equal(seen[k].numpy(), raw[k][:, :3])
    for k in range(2, len(raw)):
        velocity = nearest_rigid(np.linalg.inv(poses[k - 2]) @ poses[k - 1])
        np.testing.assert_allclose(seen[k].numpy(), reference(raw[k], velocity), atol=2e-4)
        err = np.linalg.norm(seen[k].numpy() - comp[k][:, :3], axis=1)
        before = np.linalg.norm(raw[k][:, :3] - comp[k][:, :3], axis=1)
        assert err.mean() < before.mean() / 5          # the constant-velocity guess's error


def test_deskew_off_is_the_scans_as_they_came(sweeps, monkeypatch):
    raw, _, poses = sweeps
    seen = recording(monkeypatch)
    odo = Odometry(TINY, model=MotionStandIn(poses), preprocess=PRE, device="cpu", refine=None)
    for scan in raw:
        odo.step(scan)
    for k in range(len(raw)):
        np.testing.assert_array_equal(seen[k].numpy(), raw[k][:, :3])


@pytest.mark.parametrize("runner", ["serial", "prefetch", "staged"])
def test_run_with_deskew_equals_stepping(sweeps, runner):
    """run() forms the pairs one at a time when deskewing (each scan waits for the motion
    before it), whatever the batch size and the pipeline: the same poses as step()."""
    raw, _, poses = sweeps
    odo = Odometry(TINY, model=MotionStandIn(poses), preprocess=PRE, device="cpu", deskew=True,
                   refine=None)
    want = [odo.step(s) for s in raw]
    odo = Odometry(TINY, model=MotionStandIn(poses), preprocess=PRE, device="cpu", deskew=True,
                   batch_size=4, refine=None)
    traj = odo.run(raw, progress=False, runner=runner)
    np.testing.assert_array_equal(traj.poses, np.stack(want))


def test_hybrid_mode_maps_the_deskewed_points(sweeps, monkeypatch):
    raw, _, poses = sweeps
    seen = recording(monkeypatch)
    odo = Odometry(TINY, model=MotionStandIn(poses), preprocess=PRE, device="cpu", deskew=True,
                   refine="p2pl")
    mapped = []
    real = odo.local_map.downsample
    odo.local_map.downsample = lambda pts: (mapped.append(pts.clone()), real(pts))[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for scan in raw:
            odo.step(scan)
    assert len(mapped) == len(seen) == len(raw)
    for a, b in zip(mapped, seen):
        assert torch.equal(a, b)
    assert not np.array_equal(mapped[-1].numpy(), raw[-1][:, :3])


def test_deskew_option_checked():
    with pytest.raises(ValueError, match="deskew must be True or False"):
        Odometry(TINY, model=MotionStandIn(None), preprocess=PRE, device="cpu", deskew="yes")


def test_refinement_deskews_its_points_only_when_asked(sweeps):
    """``RefineConfig(deskew=True)``: the scan joins the map deskewed with the motion from
    the map's newest frame to its pose, which brings its voxel means nearer to the
    simulator's motion-compensated scan than the raw ones; without it the map takes the
    downsampled scan as it is."""
    from unpwc_svdlo.localmap import MapRefinement, RefineConfig
    raw, comp, poses = sweeps
    near = {}
    for on in (False, True):
        step = MapRefinement(RefineConfig(deskew=on))
        s0 = step.begin(torch.from_numpy(raw[0]))
        step.commit(s0, poses[0])
        assert torch.equal(step.map.cloud(), s0)        # nothing to deskew against yet
        s1 = step.begin(torch.from_numpy(raw[1]))
        step.commit(s1, poses[1])
        newest = step.map.cloud()[-len(s1):]
        want = deskew(s1, np.linalg.inv(poses[0]) @ poses[1]) if on else s1
        torch.testing.assert_close(newest, want, atol=1e-4, rtol=0)
        ref = torch.from_numpy(comp[1][:, :3])
        near[on] = torch.cdist(newest[newest.norm(dim=1) < 30], ref).min(1).values.mean()
    assert near[True] < 0.8 * near[False]


def test_refinement_deskew_registers_twice_and_keeps_a_true_pose(sweeps, monkeypatch):
    """With a map, a refined pose comes from two registrations (the second with the scan
    deskewed by the first one's motion); from the true pose, against a map of true poses,
    it stays near it."""
    from unpwc_svdlo.localmap import LocalMap, MapRefinement, RefineConfig
    raw, _, poses = sweeps
    calls = []
    real = LocalMap.register
    monkeypatch.setattr(LocalMap, "register",
                        lambda self, pts, guess: (calls.append(guess), real(self, pts, guess))[1])
    step = MapRefinement(RefineConfig(deskew=True))
    for k in range(4):
        state = step.begin(torch.from_numpy(raw[k]))
        if k:
            pose = step.refine(state, poses[k])
            assert np.linalg.norm(pose[:3, 3] - poses[k][:3, 3]) < 0.2
        step.commit(state, poses[k])
    assert len(calls) == 6


def test_refinement_deskew_option_checked():
    from unpwc_svdlo.localmap import RefineConfig
    with pytest.raises(ValueError, match="deskew must be True or False"):
        RefineConfig(deskew=1)
    with pytest.raises(ValueError, match="ask for one of them"):
        Odometry(TINY, model=MotionStandIn(None), preprocess=PRE, device="cpu", deskew=True,
                 refine="p2pl", refine_config=RefineConfig(deskew=True))


@pytest.mark.cuda
def test_deskew_and_refinement_deskew_on_cuda_match_the_cpu(sweeps):
    """Deskewing runs as torch ops on the scan's device: on CUDA the points match the CPU's
    to float32 rounding, and the hybrid mode's deskewing refinement gives the CPU's poses
    (to 5 mm, the hybrid mode's CUDA tolerance) from a guess 0.3 m and 1 deg off."""
    from unpwc_svdlo.localmap import MapRefinement, RefineConfig
    raw, _, poses = sweeps
    m = np.linalg.inv(poses[0]) @ poses[1]
    pts = torch.from_numpy(raw[1][:, :3])
    torch.testing.assert_close(deskew(pts.cuda(), m).cpu(), deskew(pts, m), atol=1e-4, rtol=0)
    out = {}
    for device in ("cpu", "cuda"):
        step = MapRefinement(RefineConfig(deskew=True))
        got = []
        for k in range(4):
            state = step.begin(torch.from_numpy(raw[k]).to(device))
            pose = poses[k]
            if k:
                guess = poses[k] @ motion(1.0, [0.3, 0.0, 0.0])
                pose = step.refine(state, guess)
                got.append(pose)
            step.commit(state, pose)
        out[device] = np.stack(got)
    np.testing.assert_allclose(out["cuda"][:, :3, 3], out["cpu"][:, :3, 3], atol=5e-3)
    np.testing.assert_allclose(out["cuda"][:, :3, :3], out["cpu"][:, :3, :3], atol=5e-4)
