"""The Odometry API: types, conventions, degeneracy, bad frames, hybrid mode, weights."""

import gc
import itertools
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from unpwc_svdlo import Odometry, Trajectory, ops
from unpwc_svdlo import odometry as odometry_module
from unpwc_svdlo.data import open_sequence, read_kitti_poses, read_tum_poses, simulate
from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.geometry import euler_to_matrix
from unpwc_svdlo.localmap import LocalMap, RefineConfig
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.runners import DEFAULT_WORKERS, StagedRunner

from stand_ins import GroundTruthStandIn

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)


@pytest.fixture(scope="module")
def street():
    scans, poses, stamps = simulate_sequence(SimConfig(frames=8, seed=0, scene="legacy-street"))
    return scans, poses, stamps


@pytest.fixture(scope="module")
def tunnel():
    scans, poses, _ = simulate_sequence(SimConfig(frames=4, seed=0, scene="legacy-tunnel"))
    return scans, poses


def tiny_model(seed=0, **overrides):
    torch.manual_seed(seed)
    return UnPWCSVDLO(ModelConfig(**{**TINY.to_dict(), **overrides}))


def make_odo(model=None, config=TINY, refine=None, **kw):
    """The network alone unless ``refine`` says otherwise (the library's default is the
    hybrid mode)."""
    return Odometry(config, model=model if model is not None else tiny_model(),
                    preprocess=PRE, device="cpu", refine=refine, **kw)


def rigid(yaw_deg, t):
    m = np.eye(4)
    m[:3, :3] = euler_to_matrix(torch.tensor([0.0, 0.0, np.radians(yaw_deg)],
                                             dtype=torch.float64)).numpy()
    m[:3, 3] = t
    return m


def relative_errors(est, gt):
    """Per-frame (translation m, rotation deg) errors of the frame-to-frame motions."""
    out = []
    for k in range(1, len(gt)):
        d = np.linalg.inv(np.linalg.inv(gt[k - 1]) @ gt[k]) @ (np.linalg.inv(est[k - 1]) @ est[k])
        cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)
        out.append((np.linalg.norm(d[:3, 3]), np.degrees(np.arccos(cos))))
    return np.array(out)


# -- types, shapes, conventions ------------------------------------------------------------

def test_import_stays_light():
    code = ("import sys, unpwc_svdlo; assert 'unpwc_svdlo.odometry' not in sys.modules; "
            "assert 'unpwc_svdlo.model.network' not in sys.modules; "
            "from unpwc_svdlo import Odometry; assert Odometry.__module__ == "
            "'unpwc_svdlo.odometry'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_numpy_in_numpy_out_first_frame_identity(street):
    scans = street[0][:3]
    odo = make_odo()
    first = odo.step(scans[0])
    assert isinstance(first, np.ndarray) and first.dtype == np.float64 and first.shape == (4, 4)
    np.testing.assert_array_equal(first, np.eye(4))
    assert np.isnan(odo.info.score) and not odo.info.skipped
    second = odo.step(scans[1][:, :3])                    # (N, 3) scans work too
    assert second.shape == (4, 4) and np.all(np.isfinite(second))
    assert np.isfinite(odo.info.score) and odo.info.runtime > 0
    traj = odo.run(scans, progress=False)
    assert isinstance(traj, Trajectory) and len(traj) == 3
    assert isinstance(traj.poses, np.ndarray) and traj.poses.shape == (3, 4, 4)
    for name in ("timestamps", "runtime", "score", "degenerate", "skipped"):
        assert getattr(traj, name).shape == (3,)
    np.testing.assert_array_equal(traj.timestamps, [0.0, 1.0, 2.0])   # no stamps: indices
    assert traj.skipped_frames == []


def test_torch_in_torch_out(street):
    scans = [torch.from_numpy(s) for s in street[0][:3]]
    odo = make_odo()
    pose = odo.step(scans[0])
    assert isinstance(pose, torch.Tensor) and pose.dtype == torch.float64
    assert torch.equal(pose, torch.eye(4, dtype=torch.float64))
    pose[0, 0] = 2.0        # an ordinary tensor (not an inference-mode one), not our state
    second = odo.step(scans[1])
    np.testing.assert_allclose(second.numpy(), make_odo().run([s.numpy() for s in scans[:2]],
                                                              progress=False).poses[1])
    traj = odo.run(scans, progress=False)
    assert isinstance(traj.poses, torch.Tensor) and traj.poses.shape == (3, 4, 4)
    assert torch.isfinite(traj.poses).all()
    np.testing.assert_allclose(traj.poses[1].numpy(),
                               make_odo().run([s.numpy() for s in scans], progress=False).poses[1])


def test_step_and_run_agree(street):
    scans, _, stamps = street
    traj = make_odo().run(scans[:5], progress=True, timestamps=stamps[:5])
    odo = make_odo()
    stepped = np.stack([odo.step(s) for s in scans[:5]])
    np.testing.assert_allclose(stepped, traj.poses, atol=1e-9)
    np.testing.assert_array_equal(traj.timestamps, stamps[:5])
    with pytest.raises(ValueError, match="timestamps"):
        make_odo().run(scans[:3], progress=False, timestamps=[0.0, 1.0])
    with pytest.raises(ValueError, match="no frames"):
        make_odo().run([], progress=False)


@pytest.mark.parametrize("batch", [3, 8])
def test_batched_run_equals_frame_by_frame(street, batch):
    """run() sends chunks of pairs through the network at once; the trajectory, the skips
    and the scores are those of frame-by-frame stepping, bad frames and a non-finite network
    output (which changes the reference frame of the pair after it) included."""
    scans, poses, _ = street
    frames = bad_sequence(scans)
    with pytest.warns(UserWarning, match="skipped"):
        one = make_odo(batch_size=1).run(frames, progress=False)
    with pytest.warns(UserWarning, match="skipped"):
        many = make_odo(batch_size=batch).run(frames, progress=False)
    np.testing.assert_allclose(many.poses, one.poses, atol=1e-5)
    np.testing.assert_array_equal(many.skipped, one.skipped)
    np.testing.assert_allclose(many.score, one.score, rtol=1e-4)
    stand_in = GroundTruthStandIn(scans, poses, nan_pairs={(2, 3)})
    with pytest.warns(UserWarning, match="skipped"):
        traj = make_odo(model=stand_in, batch_size=batch).run(scans, progress=False)
    assert traj.skipped_frames == [3] and (2, 4) in stand_in.pairs
    np.testing.assert_allclose(traj.poses[[0, 1, 2, 4, 5, 6, 7]], poses[[0, 1, 2, 4, 5, 6, 7]],
                               atol=1e-4)
    with pytest.raises(ValueError, match="batch_size"):
        make_odo(batch_size=0)


def test_run_keeps_every_pose_as_its_buffer_grows(street, monkeypatch):
    """run's poses go into one array that doubles when full: with room for 2 the
    trajectory (and a partial one, when the iterable raises) is the one it gives with room
    to spare, and the ground truth's."""
    from unpwc_svdlo import odometry
    scans, poses, _ = street
    full = make_odo(model=GroundTruthStandIn(scans, poses)).run(scans, progress=False)
    monkeypatch.setattr(odometry._PoseBuffer, "CAPACITY", 2)
    small = make_odo(model=GroundTruthStandIn(scans, poses)).run(scans, progress=False)
    np.testing.assert_array_equal(small.poses, full.poses)
    np.testing.assert_allclose(small.poses, poses, atol=1e-4)

    def five_then_gone():
        yield from scans[:5]
        raise KeyError("the sensor is gone")

    odo = make_odo(model=GroundTruthStandIn(scans, poses))
    with pytest.raises(KeyError, match="the sensor is gone"):
        odo.run(five_then_gone(), progress=False)
    np.testing.assert_array_equal(odo.partial_trajectory.poses, full.poses[:5])


def test_default_batch_size_by_device_and_network():
    """batch_size=None: 16 pairs on CUDA; on the CPU 8 for a network of at most 4096
    level-0 points (lite, whose batched ops fill the cores better), 1 for larger ones."""
    from unpwc_svdlo.odometry import CPU_BATCH, default_batch_size
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert default_batch_size(ModelConfig.lite(), cpu) == CPU_BATCH == 8
    assert default_batch_size(ModelConfig(), cpu) == 1
    assert default_batch_size(ModelConfig(), cuda) == default_batch_size(ModelConfig.lite(),
                                                                         cuda) == 16
    assert make_odo().batch_size == 8 and make_odo(batch_size=2).batch_size == 2
    big = dict(TINY.to_dict(), num_points=[4160, 64, 32, 16])
    with pytest.warns(UserWarning, match="randomly initialised"):
        assert Odometry(ModelConfig(**big), device="cpu", refine=None).batch_size == 1


def test_default_cuda_graphs_by_device_and_network():
    """cuda_graphs=None: on CUDA graphs for every batch (True) for a network of at most
    4096 level-0 points (lite), for one-pair forwards only (None) for larger ones (the
    default model); nothing on the CPU."""
    from unpwc_svdlo.odometry import default_cuda_graphs
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert default_cuda_graphs(ModelConfig.lite(), cuda) is True
    assert default_cuda_graphs(ModelConfig(), cuda) is None
    assert default_cuda_graphs(ModelConfig.lite(), cpu) is None
    assert default_cuda_graphs(ModelConfig(num_points=(4096, 1024, 256, 64)), "cuda") is True
    assert default_cuda_graphs(ModelConfig(num_points=(4160, 1024, 256, 64)), "cuda") is None


def test_default_preparing_threads_by_forward_and_device():
    """StagedRunner(workers=None): 3 preparing threads where the batches replay from CUDA
    graphs (a GraphedForward for every batch size, enabled, on CUDA) without post-steps,
    else 2; a given count wins everywhere."""
    from types import SimpleNamespace

    from unpwc_svdlo.model.graphed import GraphedForward
    from unpwc_svdlo.runners import GRAPHED_WORKERS, default_workers
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    every, one_pair = GraphedForward(tiny_model()), GraphedForward(tiny_model(), max_batch=1)
    est = lambda fwd, dev, post=(): SimpleNamespace(forward=fwd, device=dev,  # noqa: E731
                                                    post_steps=post)
    assert (GRAPHED_WORKERS, DEFAULT_WORKERS) == (3, 2)
    assert default_workers(est(every, cuda)) == GRAPHED_WORKERS
    assert default_workers(est(every, cuda, [print])) == DEFAULT_WORKERS   # the hybrid mode
    for fwd, dev in ((one_pair, cuda), (tiny_model(), cuda), (every, cpu)):
        assert default_workers(est(fwd, dev)) == DEFAULT_WORKERS
    every.enabled = False                 # a failed capture: eager from then on
    assert default_workers(est(every, cuda)) == DEFAULT_WORKERS
    assert StagedRunner().workers is None and StagedRunner(workers=1).workers == 1
    odo = make_odo()
    assert StagedRunner().workers_for(odo.estimator) == DEFAULT_WORKERS
    assert StagedRunner(workers=4).workers_for(odo.estimator) == 4


def test_ground_truth_motion_gives_ground_truth_trajectory(street):
    scans, poses, _ = street
    stand_in = GroundTruthStandIn(scans, poses)
    # The stand-in honours the network's contract: (R, T) carries frame-k points onto frame
    # k+1, and its inverse does not (point-to-plane gaps on the dense clouds).
    out = stand_in(stand_in.clouds[0][None], None, stand_in.clouds[1][None], None)
    src, tgt = (ops.voxel_mean(torch.from_numpy(s[:, :3]), 0.2)[0] for s in scans[:2])
    normals = ops.estimate_normals(tgt[None], 10)[0]
    m = torch.eye(4)
    m[:3, :3], m[:3, 3] = out.R[0], out.T[0]

    def gap(t):
        moved = src @ t[:3, :3].T + t[:3, 3]
        nn = ops.knn(moved[None], tgt[None], 1)[1][0, :, 0]
        return ((moved - tgt[nn]) * normals[nn]).sum(1).abs().median()
    assert gap(m) < 0.01 < 0.015 < gap(torch.linalg.inv(m))
    traj = make_odo(model=GroundTruthStandIn(scans, poses)).run(scans, progress=False)
    np.testing.assert_allclose(traj.poses, poses, atol=1e-4)
    assert not traj.skipped.any()


# -- degeneracy ------------------------------------------------------------------------------

def test_degeneracy_tunnel_raises_street_does_not(street, tunnel):
    # The eigenvalues depend on geometry only, so an untrained network suffices.
    odo = make_odo()
    open_street = odo.run(street[0], progress=False)
    tube = odo.run(tunnel[0], progress=False)
    assert np.isnan(open_street.score[0]) and not open_street.degenerate[0]
    assert np.all(open_street.score[1:] < odometry_module.DEGENERACY_THRESHOLD)
    assert not open_street.degenerate.any()
    assert np.all(tube.score[1:] > odometry_module.DEGENERACY_THRESHOLD)
    assert tube.degenerate[1:].all()
    # Heads without eigenvalues: the same score from the same geometry.
    geo = make_odo(model=GroundTruthStandIn(tunnel[0], tunnel[1])).run(tunnel[0], progress=False)
    assert geo.degenerate[1:].all()
    geo = make_odo(model=GroundTruthStandIn(*street[:2])).run(street[0], progress=False)
    assert not geo.degenerate.any()


def test_degeneracy_score():
    assert odometry_module.degeneracy_score(torch.tensor([1.0, 2, 3, 4, 5, 6]), 100) == \
        pytest.approx(2.0)
    assert odometry_module.degeneracy_score(torch.zeros(6), 100) == pytest.approx(12.0)


# -- bad frames ------------------------------------------------------------------------------

def bad_sequence(scans):
    """Frames 0-1 good, 2 empty, 3 all NaN, 4 too few points, 5 good, 6 good, 7 half NaN."""
    nan = np.full((1000, 4), np.nan, dtype=np.float32)
    half = scans[7].copy()
    half[::2, :3] = np.nan
    return [scans[0], scans[1], np.zeros((0, 4), np.float32), nan, scans[4][:10], scans[5],
            scans[6], half]


def test_bad_frames_skip(street):
    scans, poses, _ = street
    frames = bad_sequence(scans)
    stand_in = GroundTruthStandIn(scans[:7] + [frames[7][np.isfinite(frames[7][:, 0])]],
                                  poses)
    odo = make_odo(model=stand_in)
    with pytest.warns(UserWarning, match="skipped") as record:
        traj = odo.run(frames, progress=False)
    assert len(record) == 3
    np.testing.assert_array_equal(traj.skipped, [0, 0, 1, 1, 1, 0, 0, 0])
    assert traj.skipped_frames == [2, 3, 4]
    assert "empty" in traj.reasons[2] and "NaN" in traj.reasons[3]
    assert "min_points" in traj.reasons[4]
    assert np.isfinite(traj.poses).all()
    assert np.isnan(traj.score[2:5]).all()
    # The frame after the gap is registered to the last good one: exact again.
    assert (1, 5) in stand_in.pairs
    np.testing.assert_allclose(traj.poses[[0, 1, 5, 6, 7]], poses[[0, 1, 5, 6, 7]], atol=1e-4)
    # Skipped frames get the constant-velocity guess: close on a smooth drive.
    cv = traj.poses[1] @ (np.linalg.inv(poses[0]) @ poses[1])
    np.testing.assert_allclose(traj.poses[2], cv, atol=1e-9)
    assert np.linalg.norm(traj.poses[4][:3, 3] - poses[4][:3, 3]) < 0.5


def test_bad_first_frame_and_non_finite_network(street):
    scans, poses, _ = street
    stand_in = GroundTruthStandIn(scans, poses, nan_pairs={(2, 3)})
    with pytest.warns(UserWarning, match="skipped"):
        traj = make_odo(model=stand_in).run([np.zeros((0, 3), np.float32)] + scans[1:5],
                                            progress=False)
    assert traj.skipped_frames == [0, 3] and "not finite" in traj.reasons[3]
    np.testing.assert_array_equal(traj.poses[0], np.eye(4))
    np.testing.assert_array_equal(traj.poses[1], np.eye(4))    # the new reference frame
    assert np.isfinite(traj.poses).all()


@pytest.mark.parametrize("frame, match", [
    (np.zeros((0, 4), np.float32), "frame 1: empty scan"),
    (np.full((500, 4), np.nan, np.float32), "frame 1: no finite points"),
    (np.ones((10, 3), np.float32), "frame 1: 10 finite points, fewer than min_points=64"),
    (np.zeros((5000, 3), np.float32), "frame 1: .*occupied voxels"),
])
def test_bad_frames_raise(street, frame, match):
    odo = make_odo(bad_frames="raise")
    odo.step(street[0][0])
    with pytest.raises(ValueError, match=match):
        odo.step(frame)


@pytest.mark.parametrize("policy", ["skip", "raise"])
@pytest.mark.parametrize("scan, error, match", [
    ([[0.0, 0.0, 0.0]], TypeError, "numpy array or a torch tensor"),
    (np.zeros((100, 3), np.int32), TypeError, "floating-point"),
    (torch.zeros(100, 3, dtype=torch.bool), TypeError, "floating-point"),
    (np.zeros((100, 2), np.float32), ValueError, r"shape \(N, 3\) or \(N, 4\)"),
    (np.zeros((2, 100, 4), np.float32), ValueError, r"shape \(N, 3\) or \(N, 4\)"),
])
def test_wrong_types_and_shapes_always_raise(policy, scan, error, match):
    odo = make_odo(bad_frames=policy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(error, match=match):
            odo.step(scan)


def test_constructor_options_checked():
    with pytest.raises(ValueError, match="refine"):
        make_odo(refine="icp")
    with pytest.raises(ValueError, match="bad_frames"):
        make_odo(bad_frames="ignore")
    with pytest.raises(ValueError, match="num_points"):
        Odometry(TINY, model=tiny_model(), preprocess=PreprocessConfig(), device="cpu")
    with pytest.raises(TypeError, match="ModelConfig"):
        Odometry({"head": "mlp"}, model=tiny_model(), device="cpu")
    with pytest.warns(UserWarning, match="randomly initialised"):
        Odometry(TINY, preprocess=PRE, device="cpu")


# -- devices ---------------------------------------------------------------------------------

def test_devices(monkeypatch):
    assert odometry_module.resolve_device("cpu") == torch.device("cpu")
    assert odometry_module.resolve_device(torch.device("cpu")) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert odometry_module.resolve_device("auto") == torch.device("cpu")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        odometry_module.resolve_device("cuda")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        Odometry(TINY, model=tiny_model(), preprocess=PRE, device="cuda:0")
    with pytest.raises(ValueError, match="unknown device"):
        odometry_module.resolve_device("tpu-ish")
    with pytest.raises(TypeError, match="device"):
        odometry_module.resolve_device(0)


# -- the pipelined run -----------------------------------------------------------------------

def prefetch_threads():
    return [t for t in threading.enumerate() if t.name.startswith("odometry-")]


def same_trajectory(a, b):
    """Bit for bit: poses, scores, flags, skips and their reasons."""
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.score, b.score)          # NaN where NaN
    np.testing.assert_array_equal(a.degenerate, b.degenerate)
    np.testing.assert_array_equal(a.skipped, b.skipped)
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    assert a.reasons == b.reasons


class pipelined:
    """An Odometry whose run takes the staged runner (reading and preparing ahead: the CUDA
    pipeline's layout, driven on the CPU) when ``ahead``, with each batch queued before the
    one before is read back (CUDA's default) when ``ahead`` is "queued", else the CPU
    default (reading ahead); ``prefetch=0`` is the serial runner either way."""

    def __init__(self, ahead, **kw):
        self.odo, self.ahead = make_odo(**kw), ahead

    def run(self, frames, prefetch=None, **kw):
        if self.ahead == "queued" and prefetch != 0:
            return self.odo.run(frames, runner=StagedRunner(prefetch, queue_ahead=True), **kw)
        runner = "staged" if self.ahead and prefetch != 0 else None
        return self.odo.run(frames, prefetch=prefetch, runner=runner, **kw)

    def __getattr__(self, name):
        return getattr(self.odo, name)


@pytest.mark.parametrize("ahead", [None, True, "queued"])
def test_pipelined_run_equals_stepping_bit_for_bit(street, ahead):
    scans, _, stamps = street
    odo, stepped, scores = make_odo(), [], []
    for s in scans[:6]:
        stepped.append(odo.step(s))
        scores.append(odo.info.score)
    traj = pipelined(ahead).run(scans[:6], progress=False, timestamps=stamps[:6])
    np.testing.assert_array_equal(traj.poses, np.stack(stepped))
    np.testing.assert_array_equal(traj.score, scores)
    assert np.all(np.isfinite(traj.runtime)) and np.all(traj.runtime > 0)
    # Batched: the pipeline changes nothing against the same batches without it.
    serial = make_odo(batch_size=3).run(scans, progress=False, prefetch=0)
    for depth in (None, 1):
        same_trajectory(pipelined(ahead, batch_size=3).run(scans, progress=False,
                                                            prefetch=depth), serial)


@pytest.mark.parametrize("ahead", [None, True, "queued"])
@pytest.mark.parametrize("batch", [1, 3])
def test_pipelined_bad_frames_as_before(street, ahead, batch):
    """Bad frames in the middle: the same skips, reasons, warnings and constant-velocity
    poses with and without prefetching (and a non-finite network output on frame 3)."""
    scans, poses, _ = street
    frames = bad_sequence(scans)
    runs = []
    for depth in (0, None):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            traj = pipelined(ahead, batch_size=batch).run(frames, progress=False,
                                                          prefetch=depth)
        runs.append((traj, [str(w.message) for w in caught]))
    (serial, said), (piped, said_piped) = runs
    same_trajectory(piped, serial)
    assert said_piped == said and len(said) == 3 and serial.skipped_frames == [2, 3, 4]
    stand_in = lambda: GroundTruthStandIn(scans, poses, nan_pairs={(2, 3)})   # noqa: E731
    with pytest.warns(UserWarning, match="frame 3 skipped"):
        one = pipelined(ahead, model=stand_in(), batch_size=batch).run(scans, progress=False)
    with pytest.warns(UserWarning, match="frame 3 skipped"):
        two = make_odo(model=stand_in(), batch_size=batch).run(scans, progress=False,
                                                               prefetch=0)
    same_trajectory(one, two)
    assert one.skipped_frames == [3]
    odo = pipelined(ahead, bad_frames="raise", batch_size=batch)
    with pytest.raises(ValueError, match="frame 2: empty scan"):
        odo.run(frames, progress=False)
    assert odo.info.index == 1 and prefetch_threads() == []


def test_pipelined_run_takes_generators(street):
    scans = street[0][:5]
    ref = make_odo().run(scans, progress=False, prefetch=0)
    same_trajectory(make_odo().run((s for s in scans), progress=True), ref)
    same_trajectory(pipelined(True, batch_size=2).run(iter(scans), progress=False),
                    make_odo(batch_size=2).run(scans, progress=False, prefetch=0))
    torch_in = make_odo().run((torch.from_numpy(s) for s in scans), progress=False)
    assert isinstance(torch_in.poses, torch.Tensor)
    np.testing.assert_array_equal(torch_in.poses.numpy(), ref.poses)
    with pytest.raises(ValueError, match="no frames"):
        make_odo().run(iter([]), progress=False)
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="prefetch"):
            make_odo().run(scans, progress=False, prefetch=bad)


class SensorGone(Exception):
    pass


def read_frame_four():
    raise SensorGone("the sensor went away at frame 4")


@pytest.mark.parametrize("prefetch, ahead", [(0, None), (None, None), (None, True), (1, True),
                                             (None, "queued"), (1, "queued")])
@pytest.mark.parametrize("batch", [1, 3])
def test_run_raises_what_the_iterable_raises_at_its_frame(street, prefetch, ahead, batch):
    scans = street[0]

    def frames():
        yield from scans[:4]
        read_frame_four()

    odo = pipelined(ahead, batch_size=batch)
    with pytest.raises(SensorGone, match="frame 4") as info:
        odo.run(frames(), progress=False, prefetch=prefetch)
    assert info.type is SensorGone
    names = [entry.name for entry in info.traceback]
    assert "read_frame_four" in names and "frames" in names   # the original traceback
    assert odo.info.index == 3          # the frames before it were processed first
    # A wrong scan type mid-stream: its TypeError at its frame, as step gives it.
    odo = pipelined(ahead, batch_size=batch)
    with pytest.raises(TypeError, match="numpy array or a torch tensor"):
        odo.run(scans[:2] + [[0.0, 0.0, 0.0]] + scans[2:], progress=False, prefetch=prefetch)
    assert odo.info.index == 1
    with pytest.raises(SensorGone):     # at the very first frame
        pipelined(ahead).run((read_frame_four() for _ in range(3)), progress=False,
                             prefetch=prefetch)
    assert prefetch_threads() == []


class FailingModel(torch.nn.Module):
    """A network that raises an ``error`` (a class) on its ``after``-th call (and sleeps a
    little before, so that the reading thread gets ahead)."""

    def __init__(self, error, after=2, sleep=0.0):
        super().__init__()
        self.inner, self.error, self.after, self.sleep, self.calls = tiny_model(), error, \
            after, sleep, 0

    def forward(self, *args):
        self.calls += 1
        if self.calls >= self.after:
            raise self.error("the network failed")
        time.sleep(self.sleep)
        return self.inner(*args)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
@pytest.mark.parametrize("ahead", [None, True, "queued"])
def test_early_stop_leaves_no_thread(street, error, ahead):
    scans = street[0]
    closed = []

    def endless():                     # a live sensor: never ends by itself
        try:
            for s in itertools.cycle(scans):
                yield s
        finally:
            closed.append(True)

    before = threading.active_count()
    odo = pipelined(ahead, model=FailingModel(error, sleep=0.02), batch_size=2)
    with pytest.raises(error):
        odo.run(endless(), progress=False)
    assert prefetch_threads() == [] and threading.active_count() == before
    gc.collect()                       # the exception's frames held it; no thread does
    assert closed == [True]            # the generator was closed (its finally ran)


def test_run_reads_ahead_boundedly(street):
    """The reader runs ahead of the network, but never more than the queues hold."""
    scans = street[0]
    pulled, ahead_seen = [0], []

    class Watch(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = tiny_model()

        def forward(self, *args):
            time.sleep(0.02)
            ahead_seen.append(pulled[0] - (odo.estimator.index + 1))
            return self.inner(*args)

    def frames(n):
        for i in range(n):
            pulled[0] += 1
            yield scans[i % len(scans)]

    w = DEFAULT_WORKERS      # the staged runner's preparing threads, each with one in hand
    # One pair a network call: the bounds count frames in the queues, not a batch's.
    for stage, bound in ((None, 2 + 1), (True, 2 + w * max(1, 2 // w) + w + 1)):
        pulled[0], ahead_seen[:] = 0, []
        odo = pipelined(stage, model=Watch(), batch_size=1)
        odo.run(frames(10), progress=False, prefetch=2)
        assert max(ahead_seen) <= bound and max(ahead_seen) >= 2
        pulled[0], ahead_seen[:] = 0, []
        odo = make_odo(model=Watch(), batch_size=1)
        odo.run(frames(3), progress=False, prefetch=0)
        assert max(ahead_seen) == 0


@pytest.mark.cuda
def test_pipelined_run_on_cuda_equals_serial(street):
    """On CUDA the stage thread copies and preprocesses on a side stream: the same
    trajectory as without the pipeline, bit for bit, for numpy and CUDA-tensor scans, bad
    frames included, with a small queue (memory reused across the two streams) and with
    the hybrid mode; and an early stop leaves no thread."""
    scans = street[0]
    frames = bad_sequence(scans) + scans[1:] + scans[::-1]      # 23 frames
    cuda = lambda **kw: Odometry(TINY, model=tiny_model(), preprocess=PRE,  # noqa: E731
                                 device="cuda", **{"refine": None, **kw})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for kw, data in (({"batch_size": 4}, frames), ({"batch_size": 1}, frames),
                         ({"batch_size": 4}, [torch.from_numpy(s).cuda() for s in frames]),
                         ({"refine": "p2pl"}, scans)):
            serial, again = (cuda(**kw).run(data, progress=False, prefetch=0) for _ in "12")
            for depth in (None, 1):
                piped = cuda(**kw).run(data, progress=False, prefetch=depth)
                if isinstance(serial.poses, torch.Tensor):
                    assert piped.poses.is_cuda
                    for t in (piped, serial, again):
                        t.poses = t.poses.cpu()
                if np.array_equal(serial.poses, again.poses):
                    same_trajectory(piped, serial)
                else:    # kernels that vary run to run: bit for bit means nothing here
                    np.testing.assert_allclose(piped.poses, serial.poses, atol=1e-5)
                    np.testing.assert_array_equal(piped.skipped, serial.skipped)
    odo = Odometry(TINY, model=FailingModel(RuntimeError), preprocess=PRE, device="cuda")
    with pytest.raises(RuntimeError):
        odo.run(itertools.cycle(scans), progress=False)
    assert prefetch_threads() == []


def test_prefetcher_order_errors_and_close():
    from unpwc_svdlo._prefetch import Prefetcher

    assert list(Prefetcher(range(500), 3)) == list(range(500))
    assert list(Prefetcher(range(500), 2, stage=lambda x: 2 * x)) == list(range(0, 1000, 2))

    def broken_stage(x):
        if x == 7:
            raise KeyError(x)
        return x

    got = []
    with pytest.raises(KeyError):
        for x in Prefetcher(range(20), 4, stage=broken_stage):
            got.append(x)
    assert got == list(range(7))
    p = Prefetcher(itertools.count(), 2, stage=lambda x: x)
    assert [next(p) for _ in range(5)] == [0, 1, 2, 3, 4]
    p.close()
    assert not p.alive() and list(p) == []
    with pytest.raises(TypeError):
        Prefetcher(42, 2)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 40), workers=st.integers(1, 4), depth=st.integers(1, 6),
       fail=st.one_of(st.none(), st.integers(0, 40)), where=st.sampled_from(["stage", "read"]),
       seed=st.integers(0, 2**16))
def test_prefetcher_with_stage_workers_keeps_order_and_errors(n, workers, depth, fail, where,
                                                              seed):
    """Several stage threads, each item taking its own time: the results come in the
    iterable's order, an error (of the stage or of the iterable) at its position after the
    items before it, and no thread outlives the iteration."""
    from unpwc_svdlo._prefetch import Prefetcher
    delays = np.random.default_rng(seed).uniform(0, 0.002, max(n, 1))

    def source():
        for i in range(n):
            if where == "read" and i == fail:
                raise KeyError(i)
            yield i

    def stage(i):
        time.sleep(delays[i])
        if where == "stage" and i == fail:
            raise KeyError(i)
        return (i, threading.current_thread().name)

    got, raised = [], False
    p = Prefetcher(source(), depth, stage=stage, workers=workers)
    try:
        for item in p:
            got.append(item)
    except KeyError:
        raised = True
    stop = fail if fail is not None and fail < n else n
    assert [i for i, _ in got] == list(range(stop)) and raised == (stop < n)
    names = {name for _, name in got}
    assert len(names) <= workers
    if workers > 1 and stop > workers:          # item i went to thread i % workers
        assert len(names) == workers
    p.close()
    assert not p.alive()


def test_prefetcher_workers_refused_by_name():
    from unpwc_svdlo._prefetch import Prefetcher
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be an int >= 1"):
            Prefetcher(range(3), 2, stage=lambda x: x, workers=bad)


# -- hybrid mode -----------------------------------------------------------------------------

def test_hybrid_refine_beats_a_poor_guess(street):
    scans, poses, _ = street
    poor = rigid(1.5, [0.4, -0.3, 0.1])          # every learned motion is off by this
    plain = make_odo(model=GroundTruthStandIn(scans, poses, perturb=poor))
    hybrid = make_odo(model=GroundTruthStandIn(scans, poses, perturb=poor), refine="p2pl",
                      refine_config=RefineConfig(max_frames=3))
    plain_t, hybrid_t = plain.run(scans, progress=False), hybrid.run(scans, progress=False)
    e_plain, e_hybrid = relative_errors(plain_t.poses, poses), relative_errors(hybrid_t.poses,
                                                                               poses)
    assert e_plain[:, 0].min() > 0.45 and e_plain[:, 1].min() > 1.4
    assert e_hybrid[:, 0].mean() < 0.1 and e_hybrid[:, 0].max() < 0.25
    assert e_hybrid[:, 1].max() < 0.5
    drift = lambda t: np.linalg.norm(t.poses[-1][:3, 3] - poses[-1][:3, 3])   # noqa: E731
    assert drift(hybrid_t) < 0.5 < 2.0 < drift(plain_t)
    assert len(hybrid.local_map) == 3           # bounded: the last max_frames frames


def test_hybrid_run_batches_the_network_and_equals_stepping(street):
    """The refinement goes frame by frame, the network does not have to: run() sends the
    hybrid mode's pairs through the network in batches (a batch of 4 consecutive pairs: 5
    clouds through the encoder), and the poses are those of stepping one frame at a time."""
    scans = street[0]
    sizes = []
    model = tiny_model()
    model.encoder.register_forward_hook(lambda mod, args, out: sizes.append(args[0].shape[0]))
    batched = make_odo(model=model, refine="p2pl", batch_size=4).run(scans, progress=False)
    assert max(sizes) == 5
    stepper = make_odo(refine="p2pl")
    stepped = np.stack([stepper.step(s) for s in scans])
    np.testing.assert_allclose(batched.poses, stepped, atol=1e-5)


def test_hybrid_downsampling_goes_with_the_preparation(street):
    """The map refinement begins early: its downsampled scan is made in the preparing
    threads and travels with the prepared scan, which then drops its raw points; every
    runner gives the serial trajectory bit for bit."""
    scans = street[0][:6]
    odo = make_odo(refine="p2pl", batch_size=2)
    assert odo.estimator.needs_raw is False
    with torch.inference_mode():
        prep = odo.estimator.prepare(torch.from_numpy(scans[0]))
    assert isinstance(prep.states[0], torch.Tensor) and prep.states[0].shape[1] == 3
    assert any(t is prep.states[0] for t in prep.tensors())
    ref = odo.run(scans, progress=False, runner="serial")
    for runner in ("prefetch", StagedRunner(workers=1), StagedRunner(workers=3)):
        same_trajectory(odo.run(scans, progress=False, runner=runner), ref)


class FlakyModel(torch.nn.Module):
    """The tiny network, with a non-finite pose for the pairs whose target is one of the
    scans in ``bad`` (matched by their first point), so those frames turn bad on the
    network's side."""

    def __init__(self, bad_targets):
        super().__init__()
        self.inner, self.bad = tiny_model(), bad_targets

    def forward(self, sp, sn, tp, tn):
        out = self.inner(sp, sn, tp, tn)
        for j in range(tp.shape[0]):
            if any(torch.equal(tp[j, 0], b) for b in self.bad):
                out.rotations[0] = out.rotations[0].clone()
                out.rotations[0][j] = float("nan")
        return out


@pytest.mark.parametrize("refine", [None, "p2pl"])
def test_network_thread_batches_ahead_and_changes_no_pose(street, refine):
    """StagedRunner(network_thread=True): the network's batches run a chunk ahead in their
    own thread, each chunk's first pair against the last prepared frame before it; where the
    network turns a frame bad (so the true reference differs), advance makes its own pair.
    Poses, flags and reasons are the serial runner's bit for bit, as with each batch queued
    ahead instead (queue_ahead); the default is off on the CPU and for the network alone."""
    scans = street[0]
    with torch.inference_mode():
        pre = [Odometry(TINY, model=tiny_model(), preprocess=PRE, device="cpu",
                        refine=None).estimator.prepare(torch.from_numpy(s)) for s in scans]
    bad = [pre[3].points[0], pre[4].points[0]]   # frames 3 and 4: 4 closes the chunk of 2
    model = FlakyModel(bad)
    odo = make_odo(model=model, refine=refine, batch_size=2)
    with pytest.warns(UserWarning, match="frame 3 skipped"):
        ref = odo.run(scans, progress=False, runner="serial")
    assert ref.skipped.tolist() == [0, 0, 0, 1, 1, 0, 0, 0]
    runner = StagedRunner(network_thread=True)
    assert runner.batches_ahead(odo.estimator)
    assert not StagedRunner().batches_ahead(odo.estimator)          # CPU: off by default
    # Each batch queued before the one before is read back (CUDA's default without a
    # network thread): the same chunks' references, on the calling thread.
    queued = StagedRunner(queue_ahead=True)
    assert queued.queues_ahead(odo.estimator) and not StagedRunner().queues_ahead(odo.estimator)
    assert not StagedRunner(network_thread=True, queue_ahead=True).queues_ahead(odo.estimator)
    for r in (runner, StagedRunner(workers=3, network_thread=True), queued):
        with pytest.warns(UserWarning, match="frame 3 skipped"):
            same_trajectory(odo.run(scans, progress=False, runner=r), ref)
        tl = odo.runner.timeline
        assert tl["network batch"] > 0 and tl["per-frame steps"] > 0
    with pytest.raises(ValueError, match="network_thread must be None, True or False"):
        StagedRunner(network_thread=1)
    with pytest.raises(ValueError, match="queue_ahead must be None, True or False"):
        StagedRunner(queue_ahead="yes")


def test_network_thread_raises_at_its_chunk_and_stops(street):
    """An error of the network in the batching thread comes out of run after the frames
    before its chunk, and no thread is left."""
    scans = street[0]
    calls = [0]

    class Breaks(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = tiny_model()

        def forward(self, *args):
            calls[0] += 1
            if calls[0] == 3:
                raise KeyError("the third batch")
            return self.inner(*args)

    odo = make_odo(model=Breaks(), refine="p2pl", batch_size=2)
    done = []
    with pytest.raises(KeyError, match="the third batch"):
        odo.run(scans, progress=False, runner=StagedRunner(network_thread=True),
                on_frame=lambda k, pose, info: done.append(k))
    assert done == [0, 1, 2, 3]
    assert odo.partial_trajectory is not None and len(odo.partial_trajectory.poses) == 4
    time.sleep(0.2)
    assert prefetch_threads() == []


@pytest.mark.parametrize("prefetch", [None, 1])
def test_queued_runner_raises_at_the_network_s_chunk_after_the_chunks_before(street,
                                                                           prefetch):
    """An error of the network while a batch is queued ahead comes out of run after the
    frames of the chunk before (read back first), as without queuing: the same frames
    done, the same partial trajectory."""
    scans = street[0]

    class Breaks(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner, self.calls = tiny_model(), 0

        def forward(self, *args):
            self.calls += 1
            if self.calls == 3:
                raise KeyError("the third batch")
            return self.inner(*args)

    seen = {}
    for queue in (False, True):
        odo = make_odo(model=Breaks(), batch_size=2)
        done = []
        with pytest.raises(KeyError, match="the third batch"):
            odo.run(scans, progress=False, runner=StagedRunner(prefetch, queue_ahead=queue),
                    on_frame=lambda k, pose, info: done.append(k))
        seen[queue] = (done, odo.partial_trajectory.poses)
        time.sleep(0.2)
        assert prefetch_threads() == []
    assert seen[True][0] == seen[False][0] and len(seen[True][0]) >= 3
    np.testing.assert_array_equal(seen[True][1], seen[False][1])


@pytest.mark.parametrize("reanchor", [1e9, 0.7])
def test_local_map_holds_each_frame_moved_into_the_newest_one(street, reanchor):
    """The held clouds (one tensor in an anchor frame, moved to a new anchor every
    ``REANCHOR`` metres) are each frame's own points moved directly into the newest frame's
    coordinates, to float32 rounding; the oldest frame goes once ``max_frames`` are held."""
    scans, poses, _ = street
    lmap = LocalMap(RefineConfig(max_frames=3))
    lmap.REANCHOR = reanchor
    clouds = []
    for scan, pose in zip(scans, poses):
        pts = lmap.downsample(torch.from_numpy(scan))
        lmap.add(pts, pose)
        clouds.append((pts, pose))
        inv = np.linalg.inv(pose)
        want = torch.cat([p @ torch.from_numpy(inv @ q)[:3, :3].float().T +
                          torch.from_numpy(inv @ q)[:3, 3].float() for p, q in clouds[-3:]])
        got = lmap.cloud()
        assert got.shape == want.shape and len(lmap) == min(3, len(clouds))
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4)
    lmap.clear()
    assert len(lmap) == 0 and lmap.cloud() is None and lmap.build() is None


def test_local_map_recovers_a_known_motion(street):
    scans, poses, _ = street
    lmap = LocalMap()
    first = lmap.downsample(torch.from_numpy(scans[2]))
    assert lmap.register(first, np.eye(4)) is not None and len(lmap) == 0   # empty: the guess
    lmap.add(first, poses[2])
    second = lmap.downsample(torch.from_numpy(scans[3]))
    guess = poses[3] @ rigid(-2.0, [0.5, 0.3, -0.1])
    got = lmap.register(second, guess)
    err = relative_errors(np.stack([poses[3], got]), np.stack([np.eye(4), np.eye(4)]))[0]
    before = relative_errors(np.stack([poses[3], guess]), np.stack([np.eye(4), np.eye(4)]))[0]
    assert before[0] > 0.5 and before[1] > 1.9
    # Within ICP-po2pl's own frame-to-frame error on these scans (4 cm along the road).
    assert err[0] < 0.1 and err[1] < 0.2
    assert second.shape[0] <= lmap.cfg.max_points and second.dtype == torch.float32


def _register_by_hand(lmap_cfg, scans, poses, guesses, built_at):
    """The refinement's poses when the map used for frame k is the one built, from every
    frame held, just before frame ``built_at[k]`` was registered (``icp`` called directly:
    an independent reference for LocalMap's reuse of a built map)."""
    from unpwc_svdlo.registration import icp
    lmap, maps, out = LocalMap(lmap_cfg), {}, []
    for k, (scan, pose) in enumerate(zip(scans, poses)):
        pts = lmap.downsample(torch.from_numpy(scan))
        if k and built_at[k] == k:
            maps[k] = (lmap.build(), lmap.newest_pose())
        if k:
            (centres, normals), ref = maps[built_at[k]]
            rel = icp(pts, centres, np.linalg.inv(ref) @ guesses[k], "po2pl", lmap._icp,
                      tgt_normals=normals)
            out.append(ref @ rel)
        lmap.add(pts, pose)
    return out


@pytest.mark.parametrize("every", [1, 3])
def test_a_built_map_serves_map_every_frames(street, every, monkeypatch):
    """map_every=1 builds the map for every frame (the refinement as it always was);
    map_every=3 builds it for frames 1, 4, 7 and registers the two frames after each
    against it; the poses are those of icp against the map built then."""
    scans, poses, _ = street
    cfg = RefineConfig(max_frames=4, map_every=every)
    guesses = [q @ rigid(0.3, [0.1, -0.05, 0.02]) for q in poses]
    lmap, got, builds = LocalMap(cfg), [], []
    real_build = LocalMap.build
    monkeypatch.setattr(LocalMap, "build", lambda self: builds.append(len(self)) or
                        real_build(self))
    for k, (scan, pose) in enumerate(zip(scans, poses)):
        pts = lmap.downsample(torch.from_numpy(scan))
        if k:
            got.append(lmap.register(pts, guesses[k]))
        lmap.add(pts, pose)
    monkeypatch.undo()
    built_at = [k if every == 1 else 1 + 3 * ((k - 1) // 3) for k in range(len(scans))]
    assert builds == [min(k, 4) for k in sorted(set(built_at[1:]))]
    want = _register_by_hand(cfg, scans, poses, guesses, built_at)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    lmap.clear()
    assert lmap._built is None


def test_map_every_must_be_a_positive_count():
    for bad in (0, -2):
        with pytest.raises(ValueError, match="RefineConfig: map_every must be >= 1"):
            RefineConfig(map_every=bad)


def test_icp_refuses_an_index_of_another_cloud(street):
    from unpwc_svdlo.registration import IcpConfig, RadiusIndex, icp
    scans = street[0]
    a = LocalMap().downsample(torch.from_numpy(scans[0]))
    b = LocalMap().downsample(torch.from_numpy(scans[1]))
    with pytest.raises(ValueError, match="icp: index must be a RadiusIndex of tgt"):
        icp(b, a, np.eye(4), "po2pl", IcpConfig(), index=RadiusIndex(b, 1.0))
    with pytest.raises(ValueError, match="icp: index must be a RadiusIndex of tgt"):
        icp(b, a, np.eye(4), "po2pl", IcpConfig(max_correspondence=1.0),
            index=RadiusIndex(a, 2.0))
    cfg = IcpConfig(max_correspondence=1.0)
    np.testing.assert_array_equal(icp(b, a, np.eye(4), "po2pl", cfg, index=RadiusIndex(a, 1.0)),
                                  icp(b, a, np.eye(4), "po2pl", cfg))


# -- weights ---------------------------------------------------------------------------------

def save_checkpoint(path, model, config, half=False):
    state = {k: v.half() if half and v.is_floating_point() else v
             for k, v in model.state_dict().items()}
    torch.save({"config": {"model": config.to_dict(), "train": {}}, "model": state}, path)


def test_weights_round_trip(tmp_path, street):
    scans = street[0][:3]
    model = tiny_model(seed=3)
    save_checkpoint(tmp_path / "tiny.pt", model, TINY)
    expected = make_odo(model=model).run(scans, progress=False).poses
    loaded = Odometry(weights=tmp_path / "tiny.pt", preprocess=PRE, device="cpu", refine=None)
    assert loaded.config == TINY
    np.testing.assert_allclose(loaded.run(scans, progress=False).poses, expected, atol=1e-6)
    pair = Odometry(weights=(TINY.to_dict(), model.state_dict()), preprocess=PRE, device="cpu",
                    refine=None)
    np.testing.assert_allclose(pair.run(scans, progress=False).poses, expected, atol=1e-6)
    # float16-stored weights load as float32 and give the float16-rounded model's output.
    save_checkpoint(tmp_path / "half.pt", model, TINY, half=True)
    cfg, state = odometry_module.load_weights(tmp_path / "half.pt")
    assert all(v.dtype == torch.float32 for v in state.values() if v.is_floating_point())
    rounded = tiny_model()
    rounded.load_state_dict({k: v.half().float() if v.is_floating_point() else v
                             for k, v in model.state_dict().items()})
    half = Odometry(weights=tmp_path / "half.pt", preprocess=PRE, device="cpu", refine=None)
    np.testing.assert_allclose(half.run(scans, progress=False).poses,
                               make_odo(model=rounded).run(scans, progress=False).poses,
                               atol=1e-6)
    prefixed = {"module." + k: v for k, v in model.state_dict().items()}     # saved from DDP
    ddp = Odometry(weights=(TINY, prefixed), preprocess=PRE, device="cpu", refine=None)
    np.testing.assert_allclose(ddp.run(scans, progress=False).poses, expected, atol=1e-6)
    with pytest.raises(ValueError, match="differs"):
        Odometry(ModelConfig.lite(), weights=tmp_path / "tiny.pt", device="cpu")


def test_weights_errors(tmp_path):
    """The basic cases; every kind of file that is not a checkpoint:
    tests/test_checkpoint_errors.py."""
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        odometry_module.load_weights(tmp_path / "missing.pt")
    torch.save({"something": 1}, tmp_path / "odd.pt")
    with pytest.raises(ValueError, match="not a unpwc_svdlo checkpoint.*no 'config'"):
        odometry_module.load_weights(tmp_path / "odd.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a unpwc_svdlo checkpoint"):
        odometry_module.load_weights(tmp_path / "junk.pt")
    with pytest.raises(TypeError, match="checkpoint path"):
        odometry_module.load_weights(42)


def test_from_pretrained(tmp_path, monkeypatch, street):
    monkeypatch.setattr(odometry_module, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="no shipped weights 'default'.*shipped: none"):
        Odometry.from_pretrained(device="cpu")          # neither default nor lite shipped
    save_checkpoint(tmp_path / "lite.pt", tiny_model(seed=6), TINY)
    assert Odometry.from_pretrained(device="cpu", preprocess=PRE).config == TINY  # lite
    (tmp_path / "lite.pt").unlink()
    model = tiny_model(seed=5)
    save_checkpoint(tmp_path / "default.pt", model, TINY)
    odo = Odometry.from_pretrained(device="cpu", preprocess=PRE, refine="p2pl",
                                   bad_frames="raise")
    assert odo.refine == "p2pl" and odo.bad_frames == "raise" and odo.config == TINY
    np.testing.assert_allclose(odo.run(street[0][:2], progress=False).poses,
                               make_odo(model=model, refine="p2pl").run(street[0][:2],
                                                                        progress=False).poses)
    with pytest.raises(FileNotFoundError, match="shipped: \\['default'\\]"):
        Odometry.from_pretrained(name="lite", device="cpu")
    # Both shipped: PREFERRED decides (default first now), whatever the device.
    save_checkpoint(tmp_path / "lite.pt", tiny_model(seed=6), TINY)
    assert odometry_module.PREFERRED[0] == odometry_module.pretrained_name() == "default"
    picked = Odometry.from_pretrained(device="cpu", preprocess=PRE, refine=None)
    lite = Odometry.from_pretrained(name="lite", device="cpu", preprocess=PRE, refine=None)
    poses = make_odo(model=model).run(street[0][:2], progress=False).poses
    np.testing.assert_allclose(picked.run(street[0][:2], progress=False).poses, poses)
    assert not np.allclose(lite.run(street[0][:2], progress=False).poses, poses)
    monkeypatch.setattr(odometry_module, "PREFERRED", ("lite", "default"))
    assert odometry_module.pretrained_name() == "lite"
    with pytest.raises(TypeError, match="from_pretrained"):
        Odometry.from_pretrained(weights="x.pt")


def test_default_mode_is_the_hybrid_one_and_the_network_alone_one_argument_away(
        tmp_path, monkeypatch, street):
    """Odometry(...) and from_pretrained() refine by default (DEFAULT_REFINE); refine=None
    is the network alone, and gives the network's own poses."""
    assert odometry_module.DEFAULT_REFINE == "p2pl"
    model = tiny_model(seed=5)
    odo = Odometry(TINY, model=model, preprocess=PRE, device="cpu")
    assert odo.refine == "p2pl" and odo.local_map is not None
    monkeypatch.setattr(odometry_module, "WEIGHTS_DIR", tmp_path)
    save_checkpoint(tmp_path / "default.pt", model, TINY)
    assert Odometry.from_pretrained(device="cpu", preprocess=PRE).refine == "p2pl"
    alone = Odometry.from_pretrained(device="cpu", preprocess=PRE, refine=None)
    assert alone.refine is None and alone.local_map is None
    scans = street[0][:3]
    np.testing.assert_allclose(alone.run(scans, progress=False).poses,
                               make_odo(model=model).run(scans, progress=False).poses)
    np.testing.assert_allclose(odo.run(scans, progress=False).poses,
                               make_odo(model=model, refine="p2pl").run(scans,
                                                                        progress=False).poses)


# -- files and sequences ---------------------------------------------------------------------

def test_trajectory_files_and_sequences(tmp_path):
    folder = simulate(tmp_path / "sim", seq="00", frames=3, seed=1, scene="legacy-street")
    seq = open_sequence(tmp_path / "sim", "00")
    traj = make_odo(model=GroundTruthStandIn(list(seq), seq.poses)).run(seq, progress=False)
    np.testing.assert_array_equal(traj.timestamps, seq.timestamps)
    np.testing.assert_allclose(traj.poses, seq.poses, atol=1e-4)
    traj.save_kitti(tmp_path / "est.txt")
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "est.txt"), traj.poses, atol=1e-8)
    traj.save_tum(tmp_path / "est.tum")
    stamps, tum = read_tum_poses(tmp_path / "est.tum")
    np.testing.assert_allclose(stamps, seq.timestamps)
    np.testing.assert_allclose(tum, traj.poses, atol=1e-8)
    # The cam0 frame, as KITTI's ground truth: the sequence's own pose file, with Tr as
    # calib.txt's 3x4 rows or as a 4x4 matrix.
    gt_cam = read_kitti_poses(tmp_path / "sim" / "poses" / "00.txt")
    for tr in (seq.calib["Tr"], seq.Tr):
        traj.save_kitti(tmp_path / "est_cam0.txt", frame="cam0", tr=tr)
        np.testing.assert_allclose(read_kitti_poses(tmp_path / "est_cam0.txt"), gt_cam,
                                   atol=1e-4)
    for kw, msg in [({"frame": "cam0"}, "needs tr"), ({"frame": "camera"}, "'lidar' or 'cam0'"),
                    ({"tr": seq.Tr}, "tr is for frame='cam0'"),
                    ({"frame": "cam0", "tr": np.eye(3)}, "Tr must be a finite")]:
        with pytest.raises(ValueError, match=msg):
            traj.save_kitti(tmp_path / "bad.txt", **kw)
    assert not (tmp_path / "bad.txt").exists()
    assert folder.is_dir()


# -- runners ---------------------------------------------------------------------------------

def test_every_runner_gives_the_same_trajectory_and_a_timeline(street):
    """The serial, prefetching and staged runners (by name or instance) give the same poses
    bit for bit; each keeps the seconds of its last run per stage; bad choices are refused
    by name."""
    from unpwc_svdlo.runners import TIMELINE_STAGES, PrefetchRunner, SerialRunner
    scans = street[0][:5]
    odo = make_odo(batch_size=2)
    ref = odo.run(scans, progress=False, runner="serial")
    assert isinstance(odo.runner, SerialRunner)
    for runner in ("prefetch", "staged", PrefetchRunner(1), StagedRunner(3), SerialRunner(),
                   StagedRunner(workers=1), StagedRunner(2, workers=3)):
        same_trajectory(odo.run(scans, progress=False, runner=runner), ref)
        tl = odo.runner.timeline
        assert tuple(tl) == TIMELINE_STAGES and all(v >= 0 for v in tl.values())
        assert tl["per-frame steps"] > 0 and tl["network batch"] > 0   # batches of 2 pairs
    assert odo.run(scans, progress=False, runner="staged").poses.shape == (5, 4, 4)
    assert odo.runner.timeline["preparation"] > 0
    with pytest.raises(ValueError, match="runner must be"):
        odo.run(scans, progress=False, runner="threads")
    with pytest.raises(ValueError, match="pass prefetch or a Runner instance, not both"):
        odo.run(scans, progress=False, runner=StagedRunner(), prefetch=2)
    with pytest.raises(ValueError, match="serial runner reads nothing ahead"):
        odo.run(scans, progress=False, runner="serial", prefetch=2)
    with pytest.raises(ValueError, match="depth must be None or an int >= 1"):
        PrefetchRunner(0)
    for bad in (0, 2.0, False):
        with pytest.raises(ValueError, match="workers must be None or an int >= 1"):
            StagedRunner(workers=bad)


def test_staged_workers_read_a_sequences_files_themselves(tmp_path, street):
    """With several preparing threads the staged runner reads a sequence's files in those
    threads (LazyScan), one unreadable file becoming a skipped frame at its place; the
    trajectory is the serial runner's bit for bit."""
    from unpwc_svdlo.data.base import LazyScan, UnreadableScan
    simulate(tmp_path, seq="00", frames=6, seed=2, scene="legacy-street")
    seq = open_sequence(tmp_path, "00")
    lazy = list(seq.lazy_scans())
    assert all(isinstance(x, LazyScan) for x in lazy) and len(lazy) == len(seq)
    np.testing.assert_array_equal(lazy[3].read(), seq[3])
    seq.files[4].write_bytes(b"\x00" * 10)          # not a whole number of points
    assert isinstance(lazy[4].read(), UnreadableScan)
    odo = make_odo(batch_size=2)
    with pytest.warns(UserWarning, match="frame 4 skipped"):
        ref = odo.run(seq, progress=False, runner="serial")
    seen = []
    for workers in (2, 3):
        runner = StagedRunner(workers=workers)
        source = runner._source(odo.estimator, seq)
        seen.append(type(next(iter(source))).__name__)
        with pytest.warns(UserWarning, match="frame 4 skipped"):
            same_trajectory(odo.run(seq, progress=False, runner=runner), ref)
    assert seen == ["LazyScan", "LazyScan"] and ref.skipped.tolist() == [0, 0, 0, 0, 1, 0]


def test_on_frame_sees_every_frame_as_it_is_done(street):
    scans = street[0][:4]
    seen = []
    traj = make_odo().run(scans, progress=False,
                          on_frame=lambda k, pose, info: seen.append((k, pose, info.index)))
    assert [k for k, _, _ in seen] == [0, 1, 2, 3] == [i for _, _, i in seen]
    np.testing.assert_array_equal(np.stack([p for _, p, _ in seen]), traj.poses)


def test_the_estimator_directly_gives_steps_poses(street):
    """docs/odometry.md: odo.estimator's estimate of a pair is the pose step gives frame 1,
    and it changes no state."""
    scans = street[0][:3]
    odo = make_odo()
    est = odo.estimator
    with torch.inference_mode():
        a, b = (est.prepare(torch.from_numpy(s)) for s in scans[:2])
        got = est.estimate([a], [b])[0]
    assert est.index == 0 and got.reason is None and np.isfinite(got.score)
    odo.step(scans[0])
    # the pose is the motion projected onto SE(3) once more: equal to float64 precision
    np.testing.assert_allclose(odo.step(scans[1]), got.motion, rtol=0, atol=1e-12)


def test_precision_bfloat16_runs_the_network_under_autocast_on_the_cpu(street, monkeypatch):
    """precision='bfloat16': the network's layers compute in bfloat16 (autocast), its poses
    stay float32 and near the float32 run's; bad values, CUDA and a CPU without native
    bfloat16 are told in one line (a warning for the last)."""
    from unpwc_svdlo import odometry as odo_mod
    scans = street[0][:5]
    dtypes = []
    model = tiny_model()
    model.encoder.level0.register_forward_hook(lambda m, a, out: dtypes.append(out.dtype))
    low = make_odo(model=model, precision="bfloat16")
    assert low.precision == "bfloat16" and make_odo().precision == "float32"
    traj = low.run(scans, progress=False)
    assert dtypes and set(dtypes) == {torch.bfloat16}
    ref = make_odo().run(scans, progress=False)
    assert np.isfinite(traj.poses).all()
    assert np.abs(traj.poses[:, :3, 3] - ref.poses[:, :3, 3]).max() < 0.5
    with pytest.raises(ValueError, match="precision must be one of"):
        make_odo(precision="float16")
    with pytest.raises(ValueError, match="precision='bfloat16' is for the CPU"):
        odo_mod.check_precision("bfloat16", torch.device("cuda"))
    monkeypatch.setattr(odo_mod, "native_bf16", lambda: False)
    with pytest.warns(UserWarning, match="no native bfloat16"):
        make_odo(precision="bfloat16")
