"""Several network passes a pair (unpwc_svdlo.model.passes) on the real network."""

import numpy as np
import pytest
import torch

from unpwc_svdlo.data.preprocess import PreprocessConfig
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.model.passes import finite_or_identity, iterate_passes, network_passes
from unpwc_svdlo.train.pairs import PreprocessedSequence
from unpwc_svdlo.train.validate import estimate_trajectory

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)


class _Seq:
    def __init__(self, scans, poses):
        self.scans, self.poses = scans, poses

    def __len__(self):
        return len(self.scans)

    def __getitem__(self, i):
        return self.scans[i]


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = UnPWCSVDLO(TINY).eval()
    scans, poses, _ = simulate_sequence(SimConfig(frames=4, seed=2, scene="legacy-street"))
    seq = PreprocessedSequence("s", _Seq(scans, poses), PreprocessConfig(num_points=256),
                               with_loss=False)
    return model, seq


@torch.no_grad()
def test_passes_equal_the_network_called_by_hand(setup):
    model, seq = setup
    args = (seq.points[:2], seq.normals[:2], seq.points[1:3], seq.normals[1:3])
    out = model(*args)
    R1, T1, last = network_passes(model, *args, passes=1)
    assert torch.equal(R1, out.R.double()) and torch.equal(T1, out.T.double())
    assert torch.equal(last.T, out.T)
    # pass 2 by hand: the source moved by pass 1, its answer composed onto pass 1's
    again = model((seq.points[:2].double() @ R1.transpose(1, 2) + T1[:, None]).float(),
                  (seq.normals[:2].double() @ R1.transpose(1, 2)).float(), *args[2:])
    R2, T2, _ = network_passes(model, *args, passes=2)
    torch.testing.assert_close(R2, again.R.double() @ R1)
    torch.testing.assert_close(T2, (again.R.double() @ T1[..., None])[..., 0] + again.T.double())
    steps = list(iterate_passes(model, *args, passes=3))
    assert len(steps) == 3
    torch.testing.assert_close(steps[1][0], R2)
    torch.testing.assert_close(steps[1][1], T2)


@torch.no_grad()
def test_estimate_trajectory_chains_the_composed_poses(setup):
    model, seq = setup
    one = estimate_trajectory(model, seq, 2, torch.device("cpu"))
    assert np.array_equal(one, estimate_trajectory(model, seq, 2, torch.device("cpu"), passes=1))
    two = estimate_trajectory(model, seq, 2, torch.device("cpu"), passes=2)
    want = [np.eye(4)]
    for k in range(len(seq) - 1):
        R, T, _ = network_passes(model, seq.points[k:k + 1], seq.normals[k:k + 1],
                                 seq.points[k + 1:k + 2], seq.normals[k + 1:k + 2], passes=2)
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = R[0].float().double().numpy(), T[0].float().double().numpy()
        want.append(want[-1] @ np.linalg.inv(m))
    np.testing.assert_allclose(two, np.stack(want), atol=1e-4)
    assert not np.allclose(one, two, atol=1e-6)      # the second pass did change something


def test_bad_passes_and_non_finite_rows():
    with pytest.raises(ValueError, match="passes must be a positive int"):
        next(iterate_passes(None, None, None, None, None, 0))
    R = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    T = torch.tensor([[1.0, 2.0, 3.0], [float("nan"), 0.0, 0.0]], dtype=torch.float64)
    Rs, Ts = finite_or_identity(R, T)
    assert torch.equal(Rs, R) and Ts[0].tolist() == [1.0, 2.0, 3.0] and Ts[1].tolist() == [0, 0, 0]


# -- Odometry(passes=N) ---------------------------------------------------------------------

def _odometry(passes=None, **kw):
    import warnings

    from unpwc_svdlo import Odometry
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        extra = {} if passes is None else {"passes": passes}
        kw.setdefault("refine", None)        # the network alone unless a test asks
        return Odometry(TINY, model=UnPWCSVDLO(TINY), preprocess=PreprocessConfig(num_points=256),
                        device="cpu", **extra, **kw)


def _by_hand(model, scans, passes):
    """Poses chained from network_passes on each pair of preprocessed scans: the motion
    inverted and projected onto SE(3), as docs/odometry.md states."""
    from unpwc_svdlo.data.preprocess import preprocess
    from unpwc_svdlo.geometry import compose, nearest_rigid
    clouds = [preprocess(torch.from_numpy(s[:, :3]).contiguous(),
                         PreprocessConfig(num_points=256)) for s in scans]
    poses = [np.eye(4)]
    with torch.no_grad():
        for (sp, sn), (tp, tn) in zip(clouds, clouds[1:]):
            R, T, _ = network_passes(model, sp[None], sn[None], tp[None], tn[None], passes)
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = R[0].numpy(), T[0].numpy()
            poses.append(compose(poses[-1], nearest_rigid(np.linalg.inv(m))))
    return np.stack(poses)


@pytest.fixture(scope="module")
def drive():
    scans, poses, _ = simulate_sequence(SimConfig(frames=5, seed=1, scene="legacy-street"))
    return scans


def test_odometry_one_pass_is_the_plain_network_bit_for_bit(drive):
    default, one = _odometry(), _odometry(passes=1)
    assert default.passes == 1
    a = default.run(drive, progress=False).poses
    b = one.run(drive, progress=False).poses
    assert np.array_equal(a, b)
    np.testing.assert_allclose(a, _by_hand(one.model, drive, 1), atol=1e-9)


@pytest.mark.parametrize("passes", [2, 3])
def test_odometry_passes_compose_the_network_again(drive, passes):
    odo = _odometry(passes=passes)
    got = np.stack([odo.step(s) for s in drive])
    np.testing.assert_allclose(got, _by_hand(odo.model, drive, passes), atol=1e-6)
    assert not np.allclose(got, _by_hand(odo.model, drive, 1), atol=1e-5)
    batched = _odometry(passes=passes, batch_size=3).run(drive, progress=False)
    np.testing.assert_allclose(batched.poses, got, atol=1e-9)
    assert np.isfinite(batched.score[1:]).all()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_odometry_passes_checked(bad):
    with pytest.raises(ValueError, match="Odometry: passes must be a positive int"):
        _odometry(passes=bad)


# -- validation runs the code Odometry runs -------------------------------------------------

@pytest.mark.parametrize("batch, passes", [(1, 1), (3, 1), (2, 2)])
def test_validation_trajectory_is_odometrys_bit_for_bit(setup, batch, passes):
    """estimate_trajectory (the training loop's validation, scripts/eval_sim.py) gives the
    poses Odometry(refine=None) gives on the same scans with the same batch size."""
    model, seq = setup
    scans, _, _ = simulate_sequence(SimConfig(frames=4, seed=2, scene="legacy-street"))
    odo = _odometry(passes, batch_size=batch)
    odo.model.load_state_dict(model.state_dict())
    want = odo.run(scans, progress=False, prefetch=0).poses
    got = estimate_trajectory(model, seq, batch, torch.device("cpu"), passes=passes)
    np.testing.assert_array_equal(got, want)


def test_validation_guesses_through_a_pair_the_network_cannot_estimate(setup):
    """A non-finite network output is a skipped frame with the constant-velocity guess, as
    in Odometry, counted in the validation figures instead of making them NaN."""
    _, seq = setup

    def frame(cloud):
        return next(i for i in range(len(seq)) if torch.equal(cloud, seq.points[i]))

    class NaNInto2(torch.nn.Module):
        """Points move +1 m in x a frame (the sensor -1 m); no answer for the pair into 2."""

        def forward(self, sp, sn, tp, tn):
            b = sp.shape[0]
            gap = [frame(tp[j]) - frame(sp[j]) for j in range(b)]
            T = torch.tensor([[float(g), 0.0, 0.0] for g in gap])
            T[[frame(tp[j]) == 2 for j in range(b)], 0] = float("nan")
            return type("Out", (), {"R": torch.eye(3).repeat(b, 1, 1), "T": T,
                                    "eigvals": torch.ones(b, 6)})()

    for batch in (1, 3):
        poses, skipped = estimate_trajectory(NaNInto2(), seq, batch, torch.device("cpu"),
                                             with_skipped=True)
        assert skipped == [2]
        # frame 2 is the constant-velocity guess; frame 3 is measured against frame 1
        np.testing.assert_allclose(poses[:, 0, 3], [0, -1, -2, -3], atol=1e-12)


def _shared_and_apart(drive, passes, batch_size):
    """The drive with a bad frame 3, run with the encodings shared and with the pairs encoded
    apart: ``(scans, (shared run, apart run), (cloud counts of each encoder call, each
    way))``, after checking that the two give the same poses, flags and scores bit for
    bit."""
    scans = list(drive) + [drive[2].copy()]
    scans[3] = np.full_like(scans[3], np.nan)          # a bad frame: the pairs skip it
    runs, sizes = [], []
    for shared in (True, False):
        odo = _odometry(passes=passes, batch_size=batch_size)
        odo.estimator.shared_encoder = shared
        sizes.append([])
        hook = odo.model.encoder.register_forward_hook(
            lambda mod, args, out, s=sizes[-1]: s.append(args[0].shape[0]))
        with pytest.warns(UserWarning, match="frame 3"):
            runs.append(odo.run(scans, progress=False, prefetch=0))
        hook.remove()
    on, off = runs
    assert np.array_equal(on.poses, off.poses) and on.skipped.tolist() == off.skipped.tolist()
    assert np.array_equal(on.score, off.score, equal_nan=True) and on.skipped[3]
    return scans, runs, sizes


@pytest.mark.parametrize("passes", [1, 2])
def test_shared_encoder_gives_the_poses_of_separate_pairs(drive, passes):
    """A batch of consecutive pairs goes through the encoder as one chain (each cloud once:
    batch + 1 clouds where separate pairs take 2 * batch); the poses, scores and flags are
    those of the pairs encoded apart, bit for bit, with a bad frame among them too."""
    scans, (on, off), sizes = _shared_and_apart(drive, passes, batch_size=3)
    # Chunks of 3 frames: [0 1 2] -> pairs (0,1), (1,2); [3 4 5] -> (2,4), (4,5); the later
    # passes run on moved sources, as separate pairs.
    assert sizes[0][0] == 3 and sizes[1][0] == 4
    assert sum(sizes[0]) < sum(sizes[1])


@pytest.mark.parametrize("passes", [1, 2])
def test_one_pair_at_a_time_encodes_each_frame_once(drive, passes):
    """One pair at a time on the CPU (batch 1, the default model's run there, and step),
    each frame's encoding is kept for the next pair: every good frame goes through the
    encoder once for the first pass (the later passes run on moved sources), and the poses,
    scores and flags are those of the pairs encoded apart, bit for bit, with a bad frame
    among them too."""
    scans, (on, _), calls = _shared_and_apart(drive, passes, batch_size=1)
    pairs = 4                                  # (0,1) (1,2) (2,4) (4,5)
    # Kept: five good frames encoded once each; a later pass encodes its pair's two clouds.
    assert sorted(calls[0]) == [1] * 5 + [2] * (pairs * (passes - 1))
    assert calls[1] == [2] * (pairs * passes)             # apart: both clouds, every pass
    stepper = _odometry(passes=passes)
    with pytest.warns(UserWarning, match="frame 3"):
        stepped = np.stack([stepper.step(s) for s in scans])
    assert np.array_equal(stepped, on.poses)


def test_a_kept_encoding_is_not_used_after_the_weights_change(drive):
    """Weights changed in place between two frames (as adapt's steps or load_state_dict
    change them): the next pair encodes its source again with the new weights, giving
    the pose of the pairs encoded apart."""
    poses = []
    for shared in (True, False):
        odo = _odometry()
        odo.estimator.shared_encoder = shared
        got = [odo.step(drive[0]), odo.step(drive[1])]
        with torch.no_grad():
            for p in odo.model.parameters():
                p.mul_(1.01)
        got += [odo.step(s) for s in drive[2:]]
        poses.append(np.stack(got))
    assert np.array_equal(poses[0], poses[1])
    fresh = _odometry()
    assert not np.array_equal(poses[0][2:], np.stack([fresh.step(s) for s in drive])[2:])
