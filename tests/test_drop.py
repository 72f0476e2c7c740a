"""ops.drop_lowest (the preprocessing's U-drop) against a stable sort, on CPU and CUDA."""

import pytest
import torch
from hypothesis import given, strategies as st

from unpwc_svdlo import ops
from unpwc_svdlo.ops import _reference as ref

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]


@st.composite
def scans(draw):
    n = draw(st.integers(1, 300))
    c = draw(st.integers(3, 5))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    pts = torch.randn(n, c, generator=g, dtype=dtype) * draw(st.sampled_from([1.0, 1e4]))
    ties = draw(st.sampled_from(["none", "small ints", "signed zeros"]))
    if ties == "small ints":      # heavy ties in z, the stable-order case
        pts[:, 2] = torch.randint(0, 3, (n,), generator=g).to(dtype)
    elif ties == "signed zeros":  # -0 == +0: one tie class, however the bits differ
        pts[:, 2] = torch.tensor([-0.0, 0.0, -1e-30, 1e-30], dtype=dtype)[
            torch.randint(0, 4, (n,), generator=g)]
    return pts, draw(st.integers(0, n - 1))


@pytest.mark.parametrize("device", DEVICES)
@given(case=scans())
def test_drop_lowest_is_a_stable_sort_dropping_its_head(device, case):
    pts, drop = case
    out = ops.drop_lowest(pts.to(device), drop)
    assert out.shape == (pts.shape[0] - drop, 3) and out.dtype == pts.dtype
    assert torch.equal(out.cpu(), ref.drop_lowest(pts, drop))


@pytest.mark.parametrize("device", DEVICES)
@given(case=scans())
def test_the_sorting_path_is_the_same_selection(device, case):
    """The path off the CPU (two sorts, no wait for the device), run on each device."""
    pts, drop = case
    out = ops._drop_lowest_sorted(pts[:, :3].to(device), drop)
    assert torch.equal(out.cpu(), ref.drop_lowest(pts, drop))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_drop_lowest_scan_sized(dtype):
    """A scan's size: the radix selection's buckets hold many values each."""
    g = torch.Generator().manual_seed(4)
    pts = torch.randn(120000, 4, generator=g, dtype=dtype) * 20
    pts[::7, 2] = 0.5   # a large tie class at a common value
    for drop in (1, 60000, 119999):
        want = ref.drop_lowest(pts, drop)
        assert torch.equal(ops.drop_lowest(pts, drop), want)
        assert torch.equal(ops._drop_lowest_sorted(pts[:, :3], drop), want)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_drop_lowest_extreme_range(dtype):
    """z spanning (almost) the whole finite range: the selection's buckets stay finite."""
    big = torch.finfo(dtype).max
    pts = torch.zeros(9, 3, dtype=dtype)
    pts[:, 2] = torch.tensor([big, -big, 0.0, -0.0, 1.0, -1.0, big / 2, -big, 3.0], dtype=dtype)
    for drop in range(9):
        assert torch.equal(ops.drop_lowest(pts, drop), ref.drop_lowest(pts, drop))


def test_drop_lowest_ties_drop_the_lower_index_first():
    pts = torch.tensor([[0., 0, 1], [1, 0, 1], [2, 0, 0], [3, 0, 1], [4, 0, 2]])
    assert ops.drop_lowest(pts, 2)[:, 0].tolist() == [1.0, 3.0, 4.0]
    assert ops.drop_lowest(pts, 0)[:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert ops.drop_lowest(pts, 4)[:, 0].tolist() == [4.0]


@pytest.mark.parametrize("device", DEVICES)
def test_drop_lowest_bad_input(device):
    good = torch.zeros(4, 3, device=device)
    with pytest.raises(ValueError, match="drop must be in"):
        ops.drop_lowest(good, 4)
    with pytest.raises(ValueError, match="drop must be in"):
        ops.drop_lowest(good, -1)
    with pytest.raises(TypeError, match="drop must be an int"):
        ops.drop_lowest(good, 1.5)
    with pytest.raises(TypeError, match="float32 or float64"):
        ops.drop_lowest(good.half(), 1)
    with pytest.raises(ValueError, match="shape"):
        ops.drop_lowest(torch.zeros(4, 2, device=device), 1)
    with pytest.raises(ValueError, match="empty"):
        ops.drop_lowest(torch.zeros(0, 3, device=device), 0)
    for bad in (float("nan"), float("inf")):
        x = good.clone()
        x[2, 0] = bad
        with pytest.raises(ValueError, match="non-finite"):
            ops.drop_lowest(x, 1)


def test_drop_lowest_kernel_checks_its_arguments():
    """Direct torch.ops calls (no Python wrapper) get errors too, never a crash."""
    k = torch.ops.unpwc_svdlo.drop_lowest
    with pytest.raises(ValueError, match="drop must be in"):
        k(torch.zeros(3, 3), 3)
    with pytest.raises(ValueError, match="shape"):
        k(torch.zeros(3), 0)
    with pytest.raises(TypeError, match="float32 or float64"):
        k(torch.zeros(3, 3, dtype=torch.int64), 0)
