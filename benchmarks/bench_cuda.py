"""Times every unpwc_svdlo op on CUDA against the torch-native version a user would write.

    python benchmarks/bench_cuda.py [--json out.json] [--quick]

Peers, each measured in the same run on the same card: the naive FPS loop and torch-fps
(Triton; only when importable), cdist+topk knn (with its peak extra memory), torch.unique +
index_add voxel mean, cdist+topk+eigh normals, torch.linalg.lstsq and pinv for the
point-to-plane solve, and the device-to-device copy bandwidth that sets p2pl's memory floor.
Times are medians over CUDA-event-timed repetitions after warm-up.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scan import street_scan  # noqa: E402

from unpwc_svdlo import build_info, ops  # noqa: E402
from unpwc_svdlo.ops import kernel_variant as variant  # noqa: E402

DEV = "cuda"


def timed(fn, reps: int, warmup: int = 2) -> float:
    """Median milliseconds of fn() over reps, CUDA events around each call."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(reps):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def device_ms(fn, reps: int = 10) -> float:
    """Milliseconds of GPU work per fn() call: the durations of its kernels, memsets and
    copies summed (torch.profiler, the way nsys reports kernel time), over reps calls. The
    host's share of a call (Python, the dispatcher, launches, the wait for a data-dependent
    check) is left out: timed() includes it."""
    fn()
    torch.cuda.synchronize()
    acts = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(reps):
            fn()
        torch.cuda.synchronize()
    us = sum(e.time_range.elapsed_us() for e in prof.events()
             if e.device_type == torch.autograd.DeviceType.CUDA)
    return us / reps / 1e3


def peak_extra_mb(fn) -> float:
    """Peak memory allocated during fn() beyond what was allocated before it, in MB."""
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    out = fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - base
    del out
    return peak / 1e6


def copy_bandwidth() -> float:
    """Device-to-device copy bandwidth in GB/s (bytes read plus bytes written)."""
    n = 1 << 28  # 1 GiB of float32
    a = torch.empty(n, device=DEV)
    a.uniform_()
    b = torch.empty_like(a)
    ms = timed(lambda: b.copy_(a), reps=20)
    return 2 * a.numel() * 4 / (ms * 1e-3) / 1e9


# ---------------------------------------------------------------- torch-native peers
def naive_fps(points: torch.Tensor, m: int) -> torch.Tensor:
    b, n, _ = points.shape
    idx = torch.zeros((b, m), dtype=torch.int64, device=points.device)
    mind = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    last = torch.zeros(b, dtype=torch.int64, device=points.device)
    rows = torch.arange(b, device=points.device)
    for s in range(1, m):
        d = ((points - points[rows, last][:, None, :]) ** 2).sum(-1)
        mind = torch.minimum(mind, d)
        last = torch.argmax(mind, dim=1)
        idx[:, s] = last
    return idx


def cdist_topk(q: torch.Tensor, r: torch.Tensor, k: int):
    d = torch.cdist(q, r).square()
    return d.topk(k, dim=-1, largest=False)


def torch_voxel_mean(points: torch.Tensor, size: float):
    cells = torch.floor(points[:, :3] / size).to(torch.int64)
    _, inverse, counts = torch.unique(cells, dim=0, return_inverse=True, return_counts=True)
    sums = torch.zeros((counts.shape[0], points.shape[1]), dtype=torch.float64,
                       device=points.device)
    sums.index_add_(0, inverse, points.to(torch.float64))
    return (sums / counts[:, None]).to(points.dtype), counts, inverse


_EIGH_CHUNKED: list = []  # set once batched eigh has failed on the full batch


def torch_normals(points: torch.Tensor, k: int) -> torch.Tensor:
    _, idx = cdist_topk(points, points, k)
    b = torch.arange(points.shape[0], device=points.device)[:, None, None]
    nb = points[b, idx].double()
    c = nb - nb.mean(2, keepdim=True)
    cov = c.transpose(-1, -2) @ c
    normals = None
    if not _EIGH_CHUNKED:
        try:
            normals = torch.linalg.eigh(cov).eigenvectors[..., 0]
        except RuntimeError:  # cusolver's batched eigh failed on 81920 matrices (seen, H200)
            _EIGH_CHUNKED.append(True)
    if normals is None:
        normals = torch.cat([torch.linalg.eigh(part).eigenvectors[..., 0]
                             for part in cov.reshape(-1, 3, 3).split(8192)]).reshape(cov.shape[:-1])
    flip = (normals * points.double()).sum(-1, keepdim=True) > 0
    return torch.where(flip, -normals, normals).to(points.dtype)


def p2pl_rows(src, tgt, nrm):
    a = torch.cat([torch.cross(src, nrm, dim=-1), nrm], dim=-1)
    b = (nrm * (tgt - src)).sum(-1, keepdim=True)
    return a, b


def torch_lstsq(src, tgt, nrm):
    a, b = p2pl_rows(src, tgt, nrm)
    return torch.linalg.lstsq(a, b).solution[..., 0]


def torch_pinv(src, tgt, nrm):
    a, b = p2pl_rows(src, tgt, nrm)
    return (torch.linalg.pinv(a) @ b)[..., 0]


# ---------------------------------------------------------------- the benchmark
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    reps = 5 if args.quick else 20
    torch.manual_seed(0)
    card = torch.cuda.get_device_name()
    rows: list[dict] = []

    def add(op, case, ours_ms, peer, peer_ms, target=None, **extra):
        row = {"op": op, "case": case, "ours_ms": ours_ms, "peer": peer, "peer_ms": peer_ms,
               "speedup": peer_ms / ours_ms if peer_ms else None, "target": target, **extra}
        rows.append(row)
        sp = f"{row['speedup']:.1f}x" if row["speedup"] else "-"
        print(f"  {op:22s} {case:28s} ours {ours_ms:9.3f} ms  {peer:22s} "
              f"{peer_ms if peer_ms is not None else float('nan'):9.3f} ms  {sp:>8s}", flush=True)

    bw = copy_bandwidth()
    print(f"card: {card}; copy bandwidth {bw:.0f} GB/s; build {build_info()}", flush=True)

    # FPS 8192 -> 2048, batch 1 and 10.
    try:
        import torch_fps
    except ImportError:
        torch_fps = None
    for b in (1, 10):
        pts = torch.randn(b, 8192, 3, device=DEV) * torch.tensor([30.0, 30.0, 2.0], device=DEV)
        ours = timed(lambda: ops.farthest_point_sample(pts, 2048), reps)
        naive = timed(lambda: naive_fps(pts, 2048), 3, warmup=1)
        add("farthest_point_sample", f"8192->2048 B={b}", ours, "naive loop", naive, "20x")
        want = ops.farthest_point_sample(pts, 2048)
        # Both float32 kernels by name, the default's included, for the record (pruned2: 8
        # warps; pruned: 32 warps, what devices without pruned2's shared memory run).
        for kind in ("pruned2", "pruned"):
            with variant("fps_cuda", kind):
                same = torch.equal(ops.farthest_point_sample(pts, 2048), want)
                add("farthest_point_sample", f"8192->2048 B={b}", ours, f"ours, {kind} kernel",
                    timed(lambda: ops.farthest_point_sample(pts, 2048), reps), same_indices=same)
        if torch_fps is not None:
            mask = torch.ones(b, 8192, dtype=torch.bool, device=DEV)
            start = torch.zeros(b, dtype=torch.long, device=DEV)
            tf = lambda: torch_fps.farthest_point_sampling(  # noqa: E731
                pts, mask, 2048, start_idx=start, random_start=False, validate=False)
            same = torch.equal(tf(), ops.farthest_point_sample(pts, 2048))
            add("farthest_point_sample", f"8192->2048 B={b}", ours, "torch-fps (Triton)",
                timed(tf, reps), "3x", same_indices=same)
        else:
            print("  torch-fps not importable: no Triton FPS peer in this run", flush=True)

    # knn k=16, 8192 x 8192, batch 10: time and peak extra memory.
    q = torch.randn(10, 8192, 3, device=DEV) * 20
    r = torch.randn(10, 8192, 3, device=DEV) * 20
    ours = timed(lambda: ops.knn(q, r, 16), reps)
    peer = timed(lambda: cdist_topk(q, r, 16), reps)
    mem_ours, mem_peer = peak_extra_mb(lambda: ops.knn(q, r, 16)), peak_extra_mb(
        lambda: cdist_topk(q, r, 16))
    same = float((ops.knn(q, r, 16)[1] == cdist_topk(q, r, 16).indices).float().mean())
    add("knn", "k=16 8192x8192 B=10", ours, "cdist+topk", peer, "5x, mem < 1/10",
        ours_peak_mb=mem_ours, peer_peak_mb=mem_peer, idx_agreement=same)
    print(f"    peak extra memory: ours {mem_ours:.1f} MB, cdist+topk {mem_peer:.1f} MB "
          f"(outputs {10 * 8192 * 16 * 12 / 1e6:.1f} MB)", flush=True)
    q1, r1 = q[:1].contiguous(), r[:1].contiguous()
    add("knn", "k=16 8192x8192 B=1", timed(lambda: ops.knn(q1, r1, 16), reps), "cdist+topk",
        timed(lambda: cdist_topk(q1, r1, 16), reps))
    # At the network's sizes, k=16 and 32 over 8192 points, 32 clouds (16 frame pairs), in
    # random order and sorted along x (the order decides how many tiles the scan skips),
    # against cdist+topk.
    q32 = torch.randn(32, 8192, 3, device=DEV) * torch.tensor([30.0, 30.0, 2.0], device=DEV)
    order = q32[..., 0].argsort(-1)
    sorted32 = torch.gather(q32, 1, order[..., None].expand(-1, -1, 3)).contiguous()
    for label, cloud in (("random order", q32), ("sorted along x", sorted32)):
        for k in (16, 32):
            ours = timed(lambda: ops.knn(cloud, cloud, k), reps)
            peer = timed(lambda: cdist_topk(cloud, cloud, k), reps)
            agree = float((ops.knn(cloud, cloud, k)[1] == cdist_topk(cloud, cloud, k).indices)
                          .float().mean())
            add("knn", f"k={k} 8192x8192 B=32, {label}", ours, "cdist+topk", peer,
                idx_agreement=agree)
    # group at the network's largest gathers (16 pairs, 8192 points, k=32 neighbourhoods):
    # 131 channels (element path), 32 (16-byte packs), 3 (positions), against advanced
    # indexing, with the bytes it moves per ms (output written plus output-sized reads).
    nb = ops.knn(sorted32[:16], sorted32[:16], 32)[1]
    for c in (131, 32, 3):
        feats = torch.randn(16, 8192, c, device=DEV)
        clouds = torch.arange(16, device=DEV)[:, None, None]
        ours = timed(lambda: ops.group(feats, nb), reps)
        peer = timed(lambda: feats[clouds, nb], reps)
        same = bool(torch.equal(ops.group(feats, nb), feats[clouds, nb]))
        gbs = 2 * nb.numel() * c * 4 / ours / 1e6
        add("group", f"(16, 8192, 32, {c}) float32", ours, "advanced indexing", peer,
            same_bits=same, gb_per_s=round(gbs, 1))
    del nb, feats

    # voxel_mean on a 120k-point scan at 0.3 m.
    scan = torch.from_numpy(street_scan()).to(DEV)
    ours = timed(lambda: ops.voxel_mean(scan, 0.3), reps * 5)
    peer = timed(lambda: torch_voxel_mean(scan, 0.3), reps * 5)
    add("voxel_mean", f"{scan.shape[0]} pts, 0.3 m", ours, "unique+index_add", peer, "3x")

    # estimate_normals k=16, 8192 points, batch 10.
    pts = torch.randn(10, 8192, 3, device=DEV) * torch.tensor([30.0, 30.0, 2.0], device=DEV)
    ours = timed(lambda: ops.estimate_normals(pts, 16), reps)
    peer = timed(lambda: torch_normals(pts, 16), max(3, reps // 4))
    add("estimate_normals", "k=16 8192 B=10", ours,
        "cdist+topk+eigh" + (" (chunked)" if _EIGH_CHUNKED else ""), peer, "5x")

    # p2pl_solve, 1000 systems of 8192 rows: against lstsq, pinv and the bandwidth floor.
    B, N = 1000, 8192
    src = torch.randn(B, N, 3, device=DEV) * 10
    tgt = src + 0.05 * torch.randn_like(src)
    nrm = torch.nn.functional.normalize(torch.randn_like(src), dim=-1)
    ours = timed(lambda: ops.p2pl_solve(src, tgt, nrm), reps)
    floor_ms = 3 * src.numel() * 4 / (bw * 1e9) * 1e3
    add("p2pl_solve", "1000 x 8192 rows", ours, "torch.linalg.lstsq",
        timed(lambda: torch_lstsq(src, tgt, nrm), 3, warmup=1), "20x, <= 2x floor",
        floor_ms=floor_ms, over_floor=ours / floor_ms)
    add("p2pl_solve", "1000 x 8192 rows", ours, "torch.linalg.pinv",
        timed(lambda: torch_pinv(src, tgt, nrm), 3, warmup=1))
    add("p2pl_solve", "1000 x 8192 rows", ours, "bandwidth floor", floor_ms)

    w = torch.rand(B, N, device=DEV) + 0.1
    ours_w = timed(lambda: ops.p2pl_solve(src, tgt, nrm, w), reps)
    add("p2pl_solve", "weighted 1000 x 8192", ours_w, "bandwidth floor",
        floor_ms * 10 / 9)
    for rows_n in (64, 2048):  # few rows: the per-system eigen-solve and launch latency
        sn, tn, nn = (t[:, :rows_n].contiguous() for t in (src, tgt, nrm))
        ours_n = timed(lambda: ops.p2pl_solve(sn, tn, nn), reps)
        add("p2pl_solve", f"1000 x {rows_n} rows", ours_n, "bandwidth floor",
            floor_ms * rows_n / N)
    s1, t1, n1 = (t[:1].contiguous() for t in (src, tgt, nrm))
    ours_1 = timed(lambda: ops.p2pl_solve(s1, t1, n1), reps)
    add("p2pl_solve", "1 x 8192 rows", ours_1, "torch.linalg.lstsq",
        timed(lambda: torch_lstsq(s1, t1, n1), reps))
    sg, tg, ng = (t.clone().requires_grad_() for t in (src, tgt, nrm))
    x, _ = ops.p2pl_solve(sg, tg, ng)
    gx = torch.randn_like(x)
    back = timed(lambda: torch.autograd.grad(ops.p2pl_solve(sg, tg, ng)[0], (sg, tg, ng), gx),
                 reps)
    add("p2pl_solve", "fwd+bwd 1000 x 8192", back, "bandwidth floor (fwd+bwd)",
        floor_ms * 3)
    # The same calls' GPU time alone (device_ms), last: after torch.profiler has run, calls
    # in the same process take longer, so nothing is timed after it. The bandwidth floor is
    # compared with this GPU time; the 1-system row shows the host's fixed share of a call.
    dev = device_ms(lambda: ops.p2pl_solve(src, tgt, nrm))
    add("p2pl_solve", "1000 x 8192, device time", dev, "bandwidth floor", floor_ms,
        "<= 2x floor", floor_ms=floor_ms, over_floor=dev / floor_ms)
    add("p2pl_solve", "1 x 8192, device time", device_ms(lambda: ops.p2pl_solve(s1, t1, n1)),
        "the whole call (timed)", ours_1)

    print(f"\n{card}, copy bandwidth {bw:.0f} GB/s")
    print(f"{'op':22s} {'case':28s} {'ours ms':>9s} {'peer':>26s} {'peer ms':>10s} {'ratio':>7s}")
    for row in rows:
        sp = f"{row['speedup']:.1f}x" if row["speedup"] else "-"
        pm = f"{row['peer_ms']:.3f}" if row["peer_ms"] is not None else "-"
        print(f"{row['op']:22s} {row['case']:28s} {row['ours_ms']:9.3f} {row['peer']:>26s} "
              f"{pm:>10s} {sp:>7s}")
    if args.json:
        args.json.write_text(json.dumps({"card": card, "copy_bandwidth_gbs": bw,
                                         "build": build_info(), "torch": torch.__version__,
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
