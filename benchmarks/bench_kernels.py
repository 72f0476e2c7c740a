"""Kernel benchmarks: every op against its pure-torch reference and against the peers a user
would otherwise reach for (Open3D, small_gicp, pykdtree, scipy's cKDTree, fpsample, kiss-icp,
torch.linalg), at the paper's sizes, all in one run.

    python benchmarks/bench_kernels.py                # CPU, prints a table, writes JSON
    python benchmarks/bench_kernels.py --quick        # fewer repeats
    python benchmarks/bench_kernels.py --device cuda  # the CUDA kernels (bench_cuda.py)

Peers that are not installed are skipped (``pip install '.[bench]'`` brings them). Times are
medians of wall-clock repeats after a warm-up; ratios are peer time / our time measured in
the same run. This is not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scan import street_scan  # noqa: E402

import unpwc_svdlo  # noqa: E402
from unpwc_svdlo import ops  # noqa: E402
from unpwc_svdlo.ops import _reference as ref  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def optional(name):
    try:
        return __import__(name, fromlist=["_"])
    except Exception:  # noqa: BLE001 - a peer that fails to import is simply absent
        return None


class Bench:
    def __init__(self, repeat: int):
        self.repeat = repeat
        self.rows: list[dict] = []

    def time(self, op: str, case: str, impl: str, fn, repeat: int | None = None) -> float:
        # Warm-up, the same for every implementation: at least one call and 0.1 s, so that the
        # first op of the run (voxel_mean) is not timed while the thread pool and the CPU's
        # clock are still waking up.
        t_end = time.perf_counter() + 0.1
        fn()
        while time.perf_counter() < t_end:
            fn()
        ts = []
        for _ in range(repeat or self.repeat):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        ms = statistics.median(ts) * 1e3
        self.rows.append({"op": op, "case": case, "impl": impl, "ms": ms})
        print(f"  {op:18s} {case:28s} {impl:28s} {ms:10.3f} ms", flush=True)
        return ms

    def get(self, op, case, impl):
        for r in self.rows:
            if (r["op"], r["case"], r["impl"]) == (op, case, impl):
                return r["ms"]
        return None


def lidar_clouds(b: int, n: int, seed: int = 0) -> torch.Tensor:
    """b clouds of n points, voxelised street scans (as the network sees them)."""
    out = []
    for i in range(b):
        scan = torch.from_numpy(street_scan(seed=seed + i))
        centres, _, _ = ops.voxel_mean(scan[:, :3].contiguous(), 0.3)
        pick = torch.randperm(centres.shape[0], generator=torch.Generator().manual_seed(i))
        reps = -(-n // centres.shape[0])
        out.append(centres[pick.repeat(reps)[:n]])
    return torch.stack(out).contiguous()


def bench_voxel(bn: Bench, o3d, kiss):
    scan = torch.from_numpy(street_scan())
    case = f"scan {scan.shape[0]}x4, 0.3 m"
    bn.time("voxel_mean", case, "ours", lambda: ops.voxel_mean(scan, 0.3))
    bn.time("voxel_mean", case, "torch unique+index_add", lambda: ref.voxel_mean(scan, 0.3))
    xyz = scan[:, :3].numpy().astype(np.float64)
    if o3d is not None:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        bn.time("voxel_mean", case, "open3d voxel_down_sample", lambda: pc.voxel_down_sample(0.3))
    if kiss is not None:
        from kiss_icp.voxelization import voxel_down_sample

        bn.time("voxel_mean", case, "kiss-icp voxel_down_sample",
                lambda: voxel_down_sample(xyz, 0.3))


def bench_fps(bn: Bench, o3d, fpsample, quick: bool):
    big = lidar_clouds(10, 8192)
    for b, n, m in [(1, 8192, 2048), (10, 8192, 2048), (10, 2048, 512), (10, 512, 256)]:
        pts = big[:b, :n].contiguous() if n == 8192 else \
            torch.stack([c[ops.farthest_point_sample(c[None], n)[0]] for c in big[:b]])
        case = f"{n}->{m}, batch {b}"
        bn.time("fps", case, "ours", lambda: ops.farthest_point_sample(pts, m))
        if n == 8192 and b == 1 and not quick:
            bn.time("fps", case, "naive loop (reference)",
                    lambda: ref.farthest_point_sample(pts, m), repeat=1)
        arrays = [p.numpy() for p in pts]
        if o3d is not None:
            pcs = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a.astype(np.float64)))
                   for a in arrays]
            bn.time("fps", case, "open3d farthest_point_down",
                    lambda: [pc.farthest_point_down_sample(m) for pc in pcs], repeat=3)
        if fpsample is not None:
            bn.time("fps", case, "fpsample bucket kdline h=7",
                    lambda: [fpsample.bucket_fps_kdline_sampling(a, m, h=7) for a in arrays],
                    repeat=3)


def bench_knn(bn: Bench, small_gicp, scipy_spatial, pykdtree, quick: bool):
    threads = torch.get_num_threads()
    big = lidar_clouds(10, 8192, seed=20)
    for b, m, k in [(1, 8192, 16), (10, 8192, 16), (10, 8192, 32), (10, 2048, 16)]:
        ref_pts = big[:b]
        query = ref_pts if m == 8192 else ref_pts[:, :m].contiguous()
        case = f"{m}x8192 k={k}, batch {b}"
        bn.time("knn", case, "ours (tree build incl.)", lambda: ops.knn(query, ref_pts, k))
        if b == 1 and not quick:
            def cdist_topk():
                d = torch.cdist(query, ref_pts)
                return d.topk(k, dim=-1, largest=False)
            bn.time("knn", case, "torch cdist+topk", cdist_topk, repeat=3)
        qs = [q.numpy().astype(np.float64) for q in query]
        rs = [r.numpy().astype(np.float64) for r in ref_pts]
        if small_gicp is not None:
            def sg():
                for q, r in zip(qs, rs):
                    small_gicp.KdTree(r, num_threads=threads).batch_knn_search(
                        q, k, num_threads=threads)
            bn.time("knn", case, f"small_gicp KdTree ({threads} thr)", sg, repeat=3)
        if scipy_spatial is not None:
            bn.time("knn", case, f"scipy cKDTree ({threads} workers)",
                    lambda: [scipy_spatial.cKDTree(r).query(q, k, workers=threads)
                             for q, r in zip(qs, rs)], repeat=3)
        if pykdtree is not None:
            qf = [q.astype(np.float32) for q in qs]
            rf = [r.astype(np.float32) for r in rs]
            bn.time("knn", case, "pykdtree",
                    lambda: [pykdtree.KDTree(r).query(q, k) for q, r in zip(qf, rf)], repeat=3)


def bench_group(bn: Bench):
    feats = torch.randn(10, 8192, 64, requires_grad=True)
    idx = torch.randint(0, 8192, (10, 2048, 16))
    grad = torch.randn(10, 2048, 16, 64)
    case = "(10,8192,64) by (10,2048,16)"
    bn.time("group", case, "ours forward", lambda: ops.group(feats, idx))
    bn.time("group", case, "torch indexing forward", lambda: ref.group(feats, idx))
    out = ops.group(feats, idx)
    bn.time("group", case, "ours backward",
            lambda: torch.autograd.grad(out, feats, grad, retain_graph=True))
    rout = ref.group(feats, idx)
    bn.time("group", case, "torch indexing backward",
            lambda: torch.autograd.grad(rout, feats, grad, retain_graph=True))


def bench_normals(bn: Bench, small_gicp, o3d, quick: bool):
    threads = torch.get_num_threads()
    big = lidar_clouds(10, 8192, seed=40)
    for b in (1, 10):
        pts = big[:b]
        case = f"8192 k=16, batch {b}"
        bn.time("estimate_normals", case, "ours", lambda: ops.estimate_normals(pts, 16))
        if b == 1 and not quick:
            bn.time("estimate_normals", case, "torch (cdist+topk+eigh)",
                    lambda: ref.estimate_normals(pts, 16), repeat=3)
        arrays = [p.numpy().astype(np.float64) for p in pts]
        if small_gicp is not None:
            def sg():
                for a in arrays:
                    pc = small_gicp.PointCloud(a)
                    tree = small_gicp.KdTree(pc, num_threads=threads)
                    small_gicp.estimate_normals(pc, tree, num_neighbors=16, num_threads=threads)
            bn.time("estimate_normals", case, f"small_gicp ({threads} thr)", sg)
        if o3d is not None:
            def o3d_normals():
                for a in arrays:
                    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
                    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
            bn.time("estimate_normals", case, "open3d estimate_normals", o3d_normals)


def bench_p2pl(bn: Bench):
    g = torch.Generator().manual_seed(0)
    b, n = 100, 8192
    src = torch.randn(b, n, 3, generator=g) * 10
    tgt = src + 0.05 * torch.randn(b, n, 3, generator=g)
    nrm = torch.nn.functional.normalize(torch.randn(b, n, 3, generator=g), dim=-1)
    case = f"{b} systems x {n} rows"
    bn.time("p2pl_solve", case, "ours forward", lambda: ops.p2pl_solve(src, tgt, nrm))
    args = [t.clone().requires_grad_() for t in (src, tgt, nrm)]
    x, _ = ops.p2pl_solve(*args)
    gx = torch.ones_like(x)
    bn.time("p2pl_solve", case, "ours backward",
            lambda: torch.autograd.grad(x, args, gx, retain_graph=True))
    a, rhs = ref.p2pl_system(src, tgt, nrm)
    bn.time("p2pl_solve", case, "torch.linalg.lstsq (A given)",
            lambda: torch.linalg.lstsq(a, rhs[..., None]))
    bn.time("p2pl_solve", case, "torch.linalg.pinv (A given)",
            lambda: torch.linalg.pinv(a) @ rhs[..., None], repeat=3)

    def torch_ops():
        aa, bb = ref.p2pl_system(src, tgt, nrm)
        h = aa.transpose(1, 2) @ aa
        return torch.linalg.solve(h, (aa.transpose(1, 2) @ bb[..., None]))
    bn.time("p2pl_solve", case, "torch ops (build A, normal eq.)", torch_ops)
    bn.time("p2pl_solve", case, "one read pass of the inputs",
            lambda: (src.sum(), tgt.sum(), nrm.sum()))


TARGETS = [
    # (label, op, case, ours impl, peer impl or None, required ratio peer/ours)
    ("voxel_mean >= 2x Open3D", "voxel_mean", None, "ours", "open3d voxel_down_sample", 2.0),
    ("fps b10 >= 4x Open3D", "fps", "8192->2048, batch 10", "ours",
     "open3d farthest_point_down", 4.0),
    ("fps b10 faster than fpsample", "fps", "8192->2048, batch 10", "ours",
     "fpsample bucket kdline h=7", 1.0),
    ("knn b10 >= 1.5x small_gicp", "knn", "8192x8192 k=16, batch 10", "ours (tree build incl.)",
     "small_gicp KdTree", 1.5),
    ("normals >= 1.5x small_gicp", "estimate_normals", "8192 k=16, batch 1", "ours",
     "small_gicp", 1.5),
    ("p2pl >= 5x lstsq", "p2pl_solve", None, "ours forward", "torch.linalg.lstsq (A given)", 5.0),
    ("p2pl >= 10x torch ops", "p2pl_solve", None, "ours forward",
     "torch ops (build A, normal eq.)", 10.0),
    ("p2pl within 3x of a read pass", "p2pl_solve", None, "ours forward",
     "one read pass of the inputs", 1 / 3),
    ("p2pl backward <= 3x forward", "p2pl_solve", None, "ours backward", "ours forward", 1 / 3),
]


def check_targets(bn: Bench) -> list[dict]:
    out = []
    for label, op, case, ours, peer, need in TARGETS:
        def find(impl):
            for r in bn.rows:
                if r["op"] == op and (case is None or r["case"] == case) and \
                        r["impl"].startswith(impl):
                    return r["ms"]
            return None
        t_ours, t_peer = find(ours), find(peer)
        if t_ours is None or t_peer is None:
            continue
        ratio = t_peer / t_ours
        out.append({"target": label, "ratio": ratio, "needed": need, "met": ratio >= need})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="fewer repeats, skip slow references")
    ap.add_argument("--json", type=Path, default=None, help="where to write the results")
    ap.add_argument("--only", nargs="*", default=None,
                    help="ops to run (voxel fps knn group normals p2pl)")
    args = ap.parse_args(argv)
    if args.device == "cuda":
        import bench_cuda  # the CUDA kernels' benchmark (its own argument parser)

        sys.argv = [sys.argv[0]] + (["--json", str(args.json)] if args.json else []) + \
            (["--quick"] if args.quick else [])
        bench_cuda.main()
        return 0

    bn = Bench(3 if args.quick else args.repeat)
    o3d, small_gicp, fpsample = optional("open3d"), optional("small_gicp"), optional("fpsample")
    scipy_spatial, kiss = optional("scipy.spatial"), optional("kiss_icp")
    pk = optional("pykdtree.kdtree")
    machine = {"cpu": cpu_model(), "threads": torch.get_num_threads(), "cores": os.cpu_count(),
               "torch": torch.__version__, "unpwc_svdlo": unpwc_svdlo.__version__,
               "peers": {n: m is not None for n, m in [("open3d", o3d), ("small_gicp", small_gicp),
                                                        ("fpsample", fpsample),
                                                        ("scipy", scipy_spatial),
                                                        ("kiss_icp", kiss), ("pykdtree", pk)]}}
    print(f"# {machine['cpu']}, {machine['threads']} torch threads, torch {torch.__version__}")
    want = set(args.only or ["voxel", "fps", "knn", "group", "normals", "p2pl"])
    if "voxel" in want:
        bench_voxel(bn, o3d, kiss)
    if "fps" in want:
        bench_fps(bn, o3d, fpsample, args.quick)
    if "knn" in want:
        bench_knn(bn, small_gicp, scipy_spatial, pk, args.quick)
    if "group" in want:
        bench_group(bn)
    if "normals" in want:
        bench_normals(bn, small_gicp, o3d, args.quick)
    if "p2pl" in want:
        bench_p2pl(bn)

    targets = check_targets(bn)
    print("\n# targets (ratio = peer time / ours, same run)")
    for t in targets:
        print(f"  {'MET ' if t['met'] else 'MISS'} {t['target']:34s} ratio {t['ratio']:7.2f} "
              f"(needed {t['needed']:.2f})")
    out = args.json or Path(__file__).resolve().parent / "results" / "bench_kernels_cpu.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "rows": bn.rows, "targets": targets},
                              indent=1))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
