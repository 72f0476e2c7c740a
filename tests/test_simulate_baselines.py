"""The legacy street simulator (the shipped weights' training data) and the ICP baselines on
it; the current simulator's tests are in test_simulate.py."""

import numpy as np
import pytest
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data import KittiSequence
from unpwc_svdlo.data.simulate import SimConfig, simulate, simulate_sequence
from unpwc_svdlo.eval import kitti_metrics
from unpwc_svdlo.eval.baselines import run_icp_odometry
from unpwc_svdlo.geometry import kabsch


def test_simulator_is_deterministic_and_lidar_like():
    cfg = SimConfig(frames=3, seed=4, azimuth_steps=500, scene="legacy-street")
    a_scans, a_poses, a_t = simulate_sequence(cfg)
    b_scans, b_poses, _ = simulate_sequence(cfg)
    for a, b in zip(a_scans, b_scans):
        assert np.array_equal(a, b)
    assert np.array_equal(a_poses, b_poses)
    scan = a_scans[1]
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and 20_000 < len(scan) <= 64 * 500
    rng = np.linalg.norm(scan[:, :3], axis=1)
    assert rng.max() < 120.5 and np.all((scan[:, 3] >= 0) & (scan[:, 3] <= 1))
    np.testing.assert_allclose(a_poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(a_t, [0.0, 0.1, 0.2])
    speed = np.linalg.norm(np.diff(a_poses[:, :3, 3], axis=0), axis=1) / 0.1
    assert np.all((speed > 4.5) & (speed < 15.5))
    # The ground lies 1.73 m below the sensor.
    assert abs(np.percentile(scan[:, 2], 5) + 1.73) < 0.2


def test_simulated_kitti_layout_reads_back(tmp_path):
    cfg_kw = dict(frames=4, seed=1, azimuth_steps=300, scene="legacy-street")
    folder = simulate(tmp_path, "07", **cfg_kw)
    assert (folder / "velodyne" / "000003.bin").is_file()
    scans, poses, stamps = simulate_sequence(SimConfig(**cfg_kw))
    seq = KittiSequence(tmp_path, "07")
    assert len(seq) == 4
    np.testing.assert_array_equal(seq[2], scans[2])
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)      # lidar frame, through Tr
    np.testing.assert_allclose(seq.timestamps, stamps, atol=1e-6)


def _translation_constraint(scan):
    """Smallest / largest eigenvalue of sum n n^T (the translational block of the
    point-to-plane normal equations): near 0 where some translation is unobservable."""
    pts = torch.from_numpy(scan[:, :3].copy())
    c, _, _ = ops.voxel_mean(pts, 0.3)
    n = ops.estimate_normals(c[None].contiguous(), 16)[0].double()
    ev = torch.linalg.eigvalsh(n.T @ n)
    return float(ev[0] / ev[-1])


def test_tunnel_constrains_translation_less_than_a_street():
    street = simulate_sequence(SimConfig(frames=2, seed=3, azimuth_steps=500,
                                         scene="legacy-street"))[0][1]
    tunnel = simulate_sequence(SimConfig(frames=2, seed=3, azimuth_steps=500,
                                         scene="legacy-tunnel"))[0][1]
    # Measured (seed 3): street 9.4e-4, tunnel 1.2e-4: the tunnel's walls, ceiling and floor
    # leave the motion along its axis almost unobserved.
    assert _translation_constraint(tunnel) < 0.3 * _translation_constraint(street)


def test_kabsch_recovers_a_rigid_motion():
    g = torch.Generator().manual_seed(0)
    src = torch.randn(2, 100, 3, generator=g, dtype=torch.float64)
    q, _ = torch.linalg.qr(torch.randn(2, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.det(q))[:, None, None]
    t = torch.randn(2, 3, generator=g, dtype=torch.float64)
    r_est, t_est = kabsch(src, src @ q.transpose(1, 2) + t[:, None])
    torch.testing.assert_close(r_est, q)
    torch.testing.assert_close(t_est, t)


@pytest.mark.parametrize("method", ["po2pl"])
def test_icp_po2pl_tracks_a_simulated_street(method):
    # About 120 m at 5-15 m/s; the stated bound: t_rel under 1 % (0.18 % measured on a
    # 150-frame street at full resolution, docs/results.md).
    scans, gt, _ = simulate_sequence(SimConfig(frames=120, seed=2, azimuth_steps=1000,
                                                 scene="legacy-street"))
    est, seconds = run_icp_odometry(scans, method)
    m = kitti_metrics(gt, est)
    assert est.shape == gt.shape and len(seconds) == len(scans)
    assert m["t_rel"] < 1.0 and m["r_rel"] < 1.0, m


def test_gicp_baseline_through_small_gicp():
    pytest.importorskip("small_gicp", reason="small_gicp is an optional extra")
    scans, gt, _ = simulate_sequence(SimConfig(frames=40, seed=2, azimuth_steps=1000,
                                                 scene="legacy-street"))
    est, _ = run_icp_odometry(scans, "gicp")
    m = kitti_metrics(gt, est)
    assert m["t_rel"] < 2.0 and m["r_rel"] < 2.0, m


def test_kiss_icp_sparse_configuration_registers_the_first_downsampling(monkeypatch):
    """``run_kiss_icp(sparse=True)`` registers the frame's voxel/2 downsampling (what the map
    takes) instead of KISS-ICP's coarser second one; the default registers fewer points."""
    pytest.importorskip("kiss_icp")
    from kiss_icp.voxelization import voxel_down_sample

    from unpwc_svdlo.eval.baselines import run_kiss_icp
    scans = simulate_sequence(SimConfig(frames=3, seed=2, scene="urban", sensor="vlp16",
                                        azimuth_steps=400))[0]
    from kiss_icp.kiss_icp import KissICP
    seen = {}
    real = KissICP.register_frame

    def spy(self, frame, stamps):
        out = real(self, frame, stamps)
        seen.setdefault(type(self).__name__ != "KissICP", []).append(len(out[1]))
        return out
    monkeypatch.setattr(KissICP, "register_frame", spy)
    dense, _ = run_kiss_icp(iter(scans), threads=1)
    sparse, _ = run_kiss_icp(iter(scans), threads=1, sparse=True)
    assert dense.shape == sparse.shape == (3, 4, 4) and np.isfinite(sparse).all()
    half = [len(voxel_down_sample(s[:, :3].astype(np.float64), 0.5)) for s in scans]
    assert seen[True] == half                                # voxel 1.0 m / 2
    assert all(d < h for d, h in zip(seen[False], half))
