"""ops.unchecked() and GraphedForward on the CPU: the switch's scope (this thread, nested,
restored after an error), the CPU kernels checking whatever it says, and the graph wrapper's
eager path. Their CUDA behaviour: test_cuda.py and test_cuda_highlevel.py."""

import threading

import pytest
import torch

from unpwc_svdlo import Odometry, ops
from unpwc_svdlo._ext import _C
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.model.graphed import GraphedForward, graphed_or_eager


def test_unchecked_is_scoped_nested_thread_local_and_restored_after_errors():
    assert _C._data_checks()
    seen = []
    with ops.unchecked():
        assert not _C._data_checks()
        with ops.unchecked():
            assert not _C._data_checks()
        assert not _C._data_checks()
        t = threading.Thread(target=lambda: seen.append(_C._data_checks()))
        t.start()
        t.join()
    assert _C._data_checks() and seen == [True]
    with pytest.raises(RuntimeError, match="boom"):
        with ops.unchecked():
            raise RuntimeError("boom")
    assert _C._data_checks()


def test_cpu_kernels_check_inside_unchecked():
    pts = torch.randn(1, 50, 3)
    pts[0, 3] = float("nan")
    with ops.unchecked():
        with pytest.raises(ValueError, match="non-finite"):
            ops.knn(pts, pts, 4)
        with pytest.raises(ValueError, match="outside"):
            ops.group(torch.randn(1, 5, 2), torch.tensor([[[7]]]))


TINY = ModelConfig(num_points=(128, 64, 32, 16), width=0.125, conv_k=4, cost_k=4,
                   predictor_k=4, context_points=8)


def test_graphed_forward_runs_cpu_calls_eagerly():
    torch.manual_seed(0)
    model = UnPWCSVDLO(TINY).eval()
    args = [torch.randn(2, 128, 3) for _ in range(4)]
    args[1] = args[1] / args[1].norm(dim=-1, keepdim=True)
    args[3] = args[3] / args[3].norm(dim=-1, keepdim=True)
    gf = GraphedForward(model)
    with torch.inference_mode():
        want = model(*args)
        for _ in range(3):
            got = gf(*args)
            assert torch.equal(got.R, want.R) and torch.equal(got.T, want.T)
    assert (gf.captures, gf.replays) == (0, 0)
    for bad in (0, -1, True, 2.0, None):
        with pytest.raises(ValueError, match="max_graphs"):
            GraphedForward(model, max_graphs=bad)
        if bad is not None:
            with pytest.raises(ValueError, match="max_batch"):
                GraphedForward(model, max_batch=bad)
    eager = graphed_or_eager(model, torch.device("cpu"), True)
    assert not isinstance(eager, GraphedForward)
    with torch.inference_mode():
        assert torch.equal(eager(*args).T, want.T)


def test_odometry_validates_cuda_graphs():
    with pytest.raises(ValueError, match="cuda_graphs"):
        Odometry(TINY, model=UnPWCSVDLO(TINY), device="cpu", cuda_graphs="yes")
    odo = Odometry(TINY, model=UnPWCSVDLO(TINY), device="cpu", cuda_graphs=True)
    assert not isinstance(odo.forward, GraphedForward)   # CPU: no graphs to capture
