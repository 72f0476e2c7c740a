"""The network, the Odometry API and the trainer on CUDA, against their CPU runs. Every test
is marked `cuda` and skips without a GPU build (the kernels themselves: test_cuda.py)."""

import json

import numpy as np
import pytest
import torch

from unpwc_svdlo import Odometry
from unpwc_svdlo import odometry as odometry_module
from unpwc_svdlo.data import PreprocessConfig
from unpwc_svdlo.data.simulate import SimConfig, simulate, simulate_sequence
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.train import load_checkpoint_weights, train_main
from unpwc_svdlo.runners import PrefetchRunner, SerialRunner, StagedRunner

pytestmark = pytest.mark.cuda

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)
TRAIN_TINY = {"model": TINY.to_dict(), "batch_size": 2, "log_interval": 1,
              "preprocess.ransac_sample": 1024}


@pytest.fixture(scope="module")
def street():
    scans, poses, _ = simulate_sequence(SimConfig(frames=6, seed=0, scene="legacy-street"))
    return scans, poses


def odometry(device, refine=None, **kw):
    """The network alone unless ``refine`` says otherwise (the library's default is the
    hybrid mode)."""
    torch.manual_seed(0)
    return Odometry(TINY, model=UnPWCSVDLO(TINY), preprocess=PRE, device=device,
                    refine=refine, **kw)


def test_odometry_on_cuda_matches_cpu(street):
    """Same weights, same scans: the CUDA trajectory is the CPU one to float rounding (the
    preprocessing picks the same points; knn/FPS ties aside), numpy in and out."""
    scans, _ = street
    cpu = odometry("cpu").run(scans, progress=False)
    gpu = odometry("cuda").run(scans, progress=False)
    assert isinstance(gpu.poses, np.ndarray) and gpu.poses.shape == (6, 4, 4)
    np.testing.assert_allclose(gpu.poses[:, :3, 3], cpu.poses[:, :3, 3], atol=2e-3)
    np.testing.assert_allclose(gpu.poses[:, :3, :3], cpu.poses[:, :3, :3], atol=2e-4)
    np.testing.assert_allclose(gpu.score, cpu.score, rtol=1e-2)


def test_cuda_batched_run_equals_stepping_and_torch_stays_on_device(street):
    scans, _ = street
    stepper = odometry("cuda")
    stepped = np.stack([stepper.step(s) for s in scans])
    batched = odometry("cuda", batch_size=4).run(scans, progress=False)
    np.testing.assert_allclose(batched.poses, stepped, atol=1e-4)
    out = odometry("cuda").step(torch.from_numpy(scans[0]).cuda())
    assert isinstance(out, torch.Tensor) and out.shape == (4, 4)


def test_cuda_run_prepares_ahead_by_default_and_equals_serial_bit_for_bit(street):
    """On CUDA, run's default runner is the staged one (pinned copy, preprocessing on a side
    stream); its trajectory is the serial runner's (everything on the calling thread) bit
    for bit, a bad frame included, and the prefetching runner's."""
    scans, _ = street
    frames = list(scans[:3]) + [np.full((50, 4), np.nan, np.float32)] + list(scans[3:])
    odo = odometry("cuda", batch_size=3)
    with pytest.warns(UserWarning):
        serial = odo.run(frames, progress=False, prefetch=0)
    assert isinstance(odo.runner, SerialRunner)
    for runner, kind in ((None, StagedRunner), ("prefetch", PrefetchRunner)):
        with pytest.warns(UserWarning):
            piped = odo.run(frames, progress=False, runner=runner)
        assert type(odo.runner) is kind
        np.testing.assert_array_equal(piped.poses, serial.poses)
        np.testing.assert_array_equal(piped.score, serial.score)
        np.testing.assert_array_equal(piped.skipped, serial.skipped)
    assert serial.skipped.tolist() == [False, False, False, True, False, False, False]


def _prepared_pairs(street, n):
    from unpwc_svdlo.data.preprocess import preprocess
    preps = [preprocess(torch.from_numpy(s).cuda(), PRE) for s in street[0][:n + 1]]
    return [torch.stack([p[j] for p in part]) for part in (preps[:n], preps[1:])
            for j in (0, 1)]


def test_graphed_forward_replays_the_eager_forward(street):
    """GraphedForward: eager on a shape's first call, captured on its second, replayed after;
    every output equals the eager forward's (the same kernels); gradients and other shapes
    run eagerly."""
    from unpwc_svdlo import ops
    from unpwc_svdlo.model.graphed import GraphedForward
    torch.manual_seed(0)
    model = UnPWCSVDLO(TINY).cuda().eval()
    a = _prepared_pairs(street, 2)
    b = [t.flip(1).contiguous() for t in a]     # the same shapes, other values
    gf = GraphedForward(model)

    def eager(args):
        with ops.unchecked():
            return model(*args)
    with torch.inference_mode():
        for i, args in enumerate((a, b, a, b)):
            got, want = gf(*args), eager(args)
            for x, y in zip([got.R, got.T, *got.flows], [want.R, want.T, *want.flows]):
                torch.testing.assert_close(x, y, atol=1e-6, rtol=0)
            assert (gf.captures, gf.replays) == (int(i >= 1), max(0, i))
        one = [t[:1].contiguous() for t in a]
        gf(*one)                                   # a new shape: eager first
        assert (gf.captures, gf.replays) == (1, 3)
    gf(*a)                                         # gradients on: eager
    assert (gf.captures, gf.replays) == (1, 3)
    with pytest.raises(ValueError, match="max_graphs"):
        GraphedForward(model, max_graphs=0)


def test_graphed_chain_replays_the_eager_chain(street):
    """GraphedForward.chain (consecutive clouds, each encoded once) is captured and replayed
    like the pair forward, under keys of its own, and gives the eager chain's values; those
    are the eager pairs' up to float rounding (cuBLAS may pick other kernels for the
    encoder's other row count: on the CPU they are equal bit for bit, tests/test_model.py);
    a model without forward_chain has no chain."""
    from unpwc_svdlo import ops
    from unpwc_svdlo.data.preprocess import preprocess
    from unpwc_svdlo.model.graphed import GraphedForward
    torch.manual_seed(0)
    model = UnPWCSVDLO(TINY).cuda().eval()
    preps = [preprocess(torch.from_numpy(s).cuda(), PRE) for s in street[0][:4]]
    p, n = (torch.stack([q[j] for q in preps]) for j in (0, 1))
    gf = GraphedForward(model)
    with torch.inference_mode():
        with ops.unchecked():
            want = model.forward_chain(p, n)
            pairs = model(p[:-1], n[:-1], p[1:], n[1:])
        for x, y in zip([want.R, want.T], [pairs.R, pairs.T]):
            assert float((x - y).abs().max()) < 1e-4, float((x - y).abs().max())
        for i in range(3):
            got = gf.chain(p, n)
            for x, y in zip([got.R, got.T, *got.flows], [want.R, want.T, *want.flows]):
                torch.testing.assert_close(x, y, atol=1e-6, rtol=0)
            assert (gf.captures, gf.replays) == (int(i >= 1), max(0, i))
        gf(p[:-1], n[:-1], p[1:], n[1:])           # the pair forward: a key of its own
        assert (gf.captures, gf.replays) == (1, 2)
    assert GraphedForward(torch.nn.Identity()).chain is None


def test_odometry_with_cuda_graphs_gives_the_eager_poses(street, monkeypatch):
    """Odometry(cuda_graphs=True) on CUDA replays graphs (batches of the same size from the
    second on); its trajectory is the eager one's; by default a small network's batches
    replay too (prepared by three threads), a larger one's do not (only its one-pair forwards, step, do); and
    cuda_graphs is validated."""
    scans, _ = street
    plain = odometry("cuda", batch_size=2, cuda_graphs=False)
    assert not hasattr(plain.forward, "replays")
    eager = plain.run(scans, progress=False)
    odo = odometry("cuda", batch_size=2, cuda_graphs=True)
    graphed = odo.run(scans, progress=False)
    assert odo.forward.replays >= 1
    np.testing.assert_allclose(graphed.poses, eager.poses, atol=1e-6)
    np.testing.assert_allclose(graphed.score, eager.score, rtol=1e-6)
    # By default a small network (TINY, like lite) replays run's batches too ...
    small = odometry("cuda", batch_size=2)
    np.testing.assert_allclose(small.run(scans, progress=False).poses, eager.poses, atol=1e-6)
    assert small.forward.replays >= 1 and small.forward.max_batch is None
    # ... with three preparing threads, where eager batches get two.
    assert StagedRunner().workers_for(small.estimator) == 3
    assert StagedRunner().workers_for(plain.estimator) == 2
    staged = small.run(scans, progress=False, runner="staged")
    np.testing.assert_allclose(staged.poses, eager.poses, atol=1e-6)
    # ... and a larger one (here: TINY counted as large) only its one-pair forwards.
    monkeypatch.setattr(odometry_module, "GRAPH_BATCH_MAX_POINTS", TINY.num_points[0] - 1)
    default = odometry("cuda", batch_size=2)
    np.testing.assert_allclose(default.run(scans, progress=False).poses, eager.poses, atol=1e-6)
    assert default.forward.replays == 0 and default.forward.max_batch == 1
    stepper = odometry("cuda")
    stepped = np.stack([stepper.step(s) for s in scans])   # batch 1 from the third pair on
    assert stepper.forward.replays >= 1
    np.testing.assert_allclose(stepped, eager.poses, atol=1e-4)
    with pytest.raises(ValueError, match="cuda_graphs"):
        odometry("cuda", cuda_graphs="yes")


def test_hybrid_refine_on_cuda_matches_cpu(street):
    scans, _ = street
    cpu = odometry("cpu", refine="p2pl").run(scans, progress=False)
    gpu = odometry("cuda", refine="p2pl").run(scans, progress=False)
    np.testing.assert_allclose(gpu.poses[:, :3, 3], cpu.poses[:, :3, 3], atol=5e-3)


def test_full_size_network_cuda_forward_matches_cpu():
    """The default configuration (8192 points) agrees across devices on a simulated pair."""
    from unpwc_svdlo.data.preprocess import preprocess
    scans, _, _ = simulate_sequence(SimConfig(frames=2, seed=1, scene="legacy-street"))
    cfg = ModelConfig()
    pre = PreprocessConfig()
    (p0, n0), (p1, n1) = (preprocess(s, pre) for s in scans)
    torch.manual_seed(0)
    model = UnPWCSVDLO(cfg).eval()
    args = [t[None] for t in (p0, n0, p1, n1)]
    with torch.no_grad():
        a = model(*args)
        b = model.cuda()(*[t.cuda() for t in args])
    torch.testing.assert_close(b.R.cpu(), a.R, atol=1e-4, rtol=0)
    torch.testing.assert_close(b.T.cpu(), a.T, atol=1e-3, rtol=0)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=5, seed=3, scene="legacy-street")
    simulate(out, seq="07", frames=4, seed=4, scene="legacy-street")
    return out


def records(run):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_unchecked_training_steps_match_checked_ones_on_cuda(root, tmp_path):
    """unchecked_kernels on CUDA: the same losses and weights as the checked run (on good
    input the kernels compute the same; the backward's atomics allow rounding)."""
    runs = {flag: train_main(None, root, ["00"], ["07"], tmp_path / f"run_{flag}",
                             device="cuda", epochs=1,
                             overrides={**TRAIN_TINY, "unchecked_kernels": flag})
            for flag in (False, True)}
    losses = {flag: [r["loss"] for r in records(run) if r["event"] == "train"]
              for flag, run in runs.items()}
    assert len(losses[True]) == 2 and np.allclose(losses[True], losses[False], rtol=1e-5)
    a, b = (torch.load(runs[f] / "last.pt", weights_only=True)["model"] for f in (False, True))
    assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a)


@pytest.mark.parametrize("amp", [False, True])
def test_trainer_on_cuda_trains_resumes_and_its_weights_load_on_cpu(root, tmp_path, amp):
    overrides = {**TRAIN_TINY, "amp": amp}
    run = train_main(None, root, ["00"], ["07"], tmp_path / "run", device="cuda", epochs=1,
                     overrides=overrides)
    start = next(r for r in records(run) if r["event"] == "start")
    assert start["device"].startswith("cuda") and start["amp"] is amp
    train_main(None, root, ["00"], ["07"], run, device="cuda", epochs=2, resume=True)
    log = records(run)
    steps = [r for r in log if r["event"] == "train"]
    assert [r["step"] for r in steps] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss"]) for r in steps)
    assert sum(r["event"] == "val" for r in log) == 2
    last = torch.load(run / "last.pt", weights_only=True, map_location="cpu")
    assert last["step"] == 4 and last["epoch"] == 2
    cfg, state = load_checkpoint_weights(run / "best.pt")
    model = UnPWCSVDLO(cfg)
    model.load_state_dict(state)
    assert all(torch.isfinite(p).all() for p in model.parameters())
