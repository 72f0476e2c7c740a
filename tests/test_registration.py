"""Scan registration: the radius index against a brute-force search, and ICP recovering a
known motion on the CPU and on CUDA."""

import functools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from unpwc_svdlo import build_info, ops
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.geometry import euler_to_matrix
from unpwc_svdlo.registration import IcpConfig, RadiusIndex, icp


def brute_nearest(query, cloud, radius):
    """The naive reference: every pair's squared distance, the smallest under radius**2."""
    d2 = (query[:, None, :].double() - cloud[None].double()).square().sum(-1)
    best, idx = d2.min(1)
    inside = best < radius ** 2
    return torch.where(inside, best, torch.inf), inside, idx


CUDA = pytest.mark.skipif(not (torch.cuda.is_available() and build_info()["cuda"]),
                          reason="needs a CUDA GPU and a build with CUDA kernels")
DEVICES = ["cpu", pytest.param("cuda", marks=[pytest.mark.cuda, CUDA])]


@pytest.mark.parametrize("device", DEVICES)
@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 60), m=st.integers(1, 80), seed=st.integers(0, 2**31 - 1),
       radius=st.sampled_from([0.05, 0.3, 1.0, 2.5]), spread=st.sampled_from([0.5, 3.0, 40.0]),
       grid=st.booleans())
def test_radius_index_finds_the_brute_force_nearest(device, n, m, seed, radius, spread, grid):
    """Exact: the same nearest point wherever one lies within the radius (ties: the same
    distance), inf and index 0 elsewhere; integer grids put points on cell borders and make
    exact ties."""
    g = torch.Generator().manual_seed(seed)
    cloud = (torch.rand(m, 3, generator=g) * 2 - 1) * spread
    query = (torch.rand(n, 3, generator=g) * 2 - 1) * spread * 1.2
    if grid:
        cloud, query = cloud.round() * radius, query.round() * radius / 2
    d2, idx = (t.cpu() for t in RadiusIndex(cloud.to(device), radius).nearest(query.to(device)))
    ref, inside, ref_idx = brute_nearest(query, cloud, radius)
    assert d2.shape == (n,) and idx.dtype == torch.long
    # A point at the radius to float rounding may land on either side of the test.
    edge = (ref - radius ** 2).abs() < 1e-5 * max(1.0, radius ** 2)
    np.testing.assert_array_equal(torch.isfinite(d2)[~edge], inside[~edge])
    found = torch.isfinite(d2) & inside
    torch.testing.assert_close(d2[found].double(), ref[found], rtol=1e-5, atol=1e-6)
    picked = (query[found].double() - cloud[idx[found]].double()).square().sum(-1)
    torch.testing.assert_close(picked, ref[found], rtol=1e-5, atol=1e-6)
    assert (idx[~torch.isfinite(d2)] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 200), m=st.integers(1, 300), seed=st.integers(0, 2**31 - 1),
       radius=st.sampled_from([0.1, 0.5, 1.0]), dtype=st.sampled_from([torch.float32,
                                                                        torch.float64]),
       dup=st.booleans())
def test_radius_index_is_knn_with_the_distance_test_bit_for_bit(device, n, m, seed, radius,
                                                                dtype, dup):
    """knn's nearest (the same distance formula, ties to the lower index) where it is
    closer than the radius, +inf and index 0 elsewhere: the same bits, in float32 and
    float64; duplicated points make exact ties."""
    g = torch.Generator().manual_seed(seed)
    cloud = ((torch.rand(m, 3, generator=g) * 2 - 1) * 4).to(dtype)
    if dup:
        cloud = torch.cat([cloud, cloud[: m // 2]])
    query = ((torch.rand(n, 3, generator=g) * 2 - 1) * 5).to(dtype)
    d2, idx = (t.cpu() for t in RadiusIndex(cloud.to(device), radius).nearest(query.to(device)))
    kd, kn = ops.knn(query[None], cloud[None], 1)
    kd, kn = kd[0, :, 0], kn[0, :, 0]
    inside = kd < radius ** 2
    # Within an ulp of a cell border the cell may differ from the exact one; only a point at
    # the radius itself can be missed that way, so compare away from it.
    clear = (kd - radius ** 2).abs() > 1e-5
    assert d2.dtype == dtype
    assert torch.equal(d2[clear], torch.where(inside, kd, torch.inf)[clear])
    assert torch.equal(idx[clear], torch.where(inside, kn, 0)[clear])


def test_radius_index_one_cell_and_bad_input():
    cloud = torch.zeros(50, 3)                    # one cell holding every point
    index = RadiusIndex(cloud, 1.0)
    d2, idx = index.nearest(torch.full((10, 3), 0.5))
    torch.testing.assert_close(d2, torch.full((10,), 0.75))
    assert (idx == 0).all()                        # every point ties: the lowest index
    assert index.nearest(torch.zeros(0, 3))[0].shape == (0,)
    far = index.nearest(torch.tensor([[1e30, 0, 0], [float("nan"), 0, 0]]))
    assert torch.isinf(far[0]).all() and (far[1] == 0).all()
    with pytest.raises(ValueError, match="points must be"):
        RadiusIndex(torch.zeros(0, 3), 1.0)
    with pytest.raises(TypeError, match="float32 or float64"):
        RadiusIndex(torch.zeros(4, 3, dtype=torch.long), 1.0)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="radius"):
            RadiusIndex(cloud, bad)
    op = torch.ops.unpwc_svdlo.radius_nearest
    args = [torch.zeros(3, 3), index.sorted_points, index.keys, index.order, index.origin,
            index.dims, 1.0]
    for pos, bad, what in ((0, torch.zeros(3, 2), "query must have shape"),
                           (2, index.keys[:5], "keys and order must have shape"),
                           (4, torch.zeros(2), "origin and dims must have shape"),
                           (6, -1.0, "radius must be a positive")):
        with pytest.raises(ValueError, match=what):
            op(*(args[:pos] + [bad] + args[pos + 1:]))
    with pytest.raises(TypeError, match="query is Double but points is Float"):
        op(*([torch.zeros(3, 3, dtype=torch.float64)] + args[1:]))


@functools.lru_cache(maxsize=1)
def moved_pair():
    scans, _, _ = simulate_sequence(SimConfig(frames=2, seed=3, scene="legacy-street"))
    tgt = ops.voxel_mean(torch.from_numpy(scans[0][:, :3]).contiguous(), 0.3)[0]
    truth = np.eye(4)
    truth[:3, :3] = euler_to_matrix(torch.tensor([0.01, -0.005, 0.03],
                                                 dtype=torch.float64)).numpy()
    truth[:3, 3] = [0.0, -0.2, 0.05]      # along the street point-to-plane is blind
    inv = np.linalg.inv(truth)
    src = (tgt.double() @ torch.from_numpy(inv[:3, :3]).T + torch.from_numpy(inv[:3, 3]))
    return src.float(), tgt, truth


def close_to_truth(got, truth):
    """Rotation to 5e-4; translation to 1.5 cm (a street leaves point-to-plane nearly blind
    along its axis)."""
    np.testing.assert_allclose(got[:3, :3], truth[:3, :3], atol=5e-4)
    np.testing.assert_allclose(got[:3, 3], truth[:3, 3], atol=1.5e-2)


def test_icp_recovers_a_known_motion_on_the_cpu():
    src, tgt, truth = moved_pair()
    got = icp(src, tgt, np.eye(4), "po2pl", IcpConfig(max_correspondence=1.0))
    close_to_truth(got, truth)
    method = "po2pl"
    with pytest.raises(ValueError, match="one device"):
        icp(src, tgt.double().float().to("meta"), np.eye(4), method, IcpConfig())



def test_icp_kernel_resists_outliers_and_checks_its_scale():
    """A quarter of the source points replaced by points 0.2-0.6 m off the surface, shifted
    along one side (inside the 1 m correspondence radius, so the distance test keeps them):
    the Geman-McClure kernel still recovers the motion, and beats the unweighted solve."""
    src, tgt, truth = moved_pair()
    g = torch.Generator().manual_seed(0)
    bad = torch.randperm(src.shape[0], generator=g)[: src.shape[0] // 4]
    off = torch.tensor([0.0, 0.0, 1.0]) * (0.2 + 0.4 * torch.rand(bad.shape[0], 1, generator=g))
    noisy = src.clone()
    noisy[bad] += off
    cfg = IcpConfig(max_correspondence=1.0, max_iterations=30)
    plain = icp(noisy, tgt, np.eye(4), "po2pl", cfg)
    robust = icp(noisy, tgt, np.eye(4), "po2pl", IcpConfig(max_correspondence=1.0,
                                                           max_iterations=30, kernel=0.1))
    close_to_truth(robust, truth)
    err = lambda p: np.abs(p[:3, 3] - truth[:3, 3]).max()
    assert err(robust) < err(plain)
    for bad_scale in (0.0, -1.0):
        with pytest.raises(ValueError, match="kernel"):
            IcpConfig(kernel=bad_scale)

@pytest.mark.cuda
@CUDA
@pytest.mark.parametrize("method", ["po2pl", "po2po"])
def test_icp_on_cuda_uses_the_radius_index_and_matches_the_cpu(method):
    src, tgt, truth = moved_pair()
    cfg = IcpConfig(max_correspondence=1.0, max_iterations=20)
    cpu = icp(src, tgt, np.eye(4), method, cfg)
    gpu = icp(src.cuda(), tgt.cuda(), np.eye(4), method, cfg)
    if method == "po2pl":      # point-to-point converges slowly in yaw: the CPU's answer
        close_to_truth(gpu, truth)
    np.testing.assert_allclose(gpu, cpu, atol=1e-4)
    d2, idx = RadiusIndex(tgt.cuda(), 1.0).nearest(src.cuda())
    ref, nn = ops.knn(src[None], tgt[None], 1)
    inside = ref[0, :, 0] < 1.0
    assert torch.isfinite(d2).cpu().sum() >= inside.sum() - 5
    same = (idx.cpu() == nn[0, :, 0]) | ~inside
    assert same.float().mean() > 0.999
