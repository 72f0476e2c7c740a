"""The network's speed: forward latency at batch 1 and training throughput at batch 10.

    python benchmarks/bench_model.py [--device cpu|cuda] [--json out.json] [--quick]

Rows: the default model (PointPWC sizes) and the 'lite' configuration, on simulated street
frames through the real preprocessing. The peer, measured in the same run on the same
machine, is the same network with its kernels replaced by what a user would write in plain
torch (cdist + topk neighbours, index gathers, a device-side FPS loop, lstsq for the 6x6
system). On CUDA the peak memory of a batch-10 training step is reported too (the issue's
limit: 20 GB). Times are medians over repetitions after warm-up.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_kernels import cpu_model  # noqa: E402

import unpwc_svdlo.model.heads as heads_mod  # noqa: E402
import unpwc_svdlo.model.layers as layers_mod  # noqa: E402
import unpwc_svdlo.model.network as network_mod  # noqa: E402
from unpwc_svdlo import build_info, ops  # noqa: E402
from unpwc_svdlo.data.preprocess import PreprocessConfig, prepare_for_loss, preprocess  # noqa
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence  # noqa: E402
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO, count_parameters  # noqa: E402
from unpwc_svdlo.train.loss import loss_normals, pad_clouds, unsupervised_loss  # noqa: E402


class TorchOps:
    """Plain-torch stand-ins for the kernels the network calls (the peer)."""

    @staticmethod
    def knn(query, ref, k):
        d = torch.cdist(query, ref).square()
        d, idx = torch.topk(d, k, dim=2, largest=False, sorted=True)
        return d, idx

    @staticmethod
    def group(features, idx):
        b = torch.arange(features.shape[0], device=features.device)[:, None, None]
        return features[b, idx]

    @staticmethod
    def farthest_point_sample(points, m):
        b, n, _ = points.shape
        idx = torch.zeros(b, m, dtype=torch.int64, device=points.device)
        mind = torch.full((b, n), float("inf"), device=points.device)
        rows = torch.arange(b, device=points.device)
        last = torch.zeros(b, dtype=torch.int64, device=points.device)
        for j in range(1, m):
            d = (points - points[rows, last][:, None]).square().sum(-1)
            mind = torch.minimum(mind, d)
            last = mind.argmax(1)
            idx[:, j] = last
        return idx

    @staticmethod
    def p2pl_solve(src, tgt, normals, weights=None, rtol=None):
        a = torch.cat([torch.cross(src, normals, dim=-1), normals], -1)
        rhs = ((tgt - src) * normals).sum(-1, keepdim=True)
        x = torch.linalg.lstsq(a.cpu() if a.is_cuda else a, rhs.cpu() if a.is_cuda else rhs
                               ).solution.to(a.device)[..., 0]
        return x, torch.linalg.eigvalsh(a.transpose(1, 2) @ a)


@contextlib.contextmanager
def torch_ops():
    saved = [(m, m.ops) for m in (layers_mod, heads_mod, network_mod)]
    for m, _ in saved:
        m.ops = TorchOps
    try:
        yield
    finally:
        for m, o in saved:
            m.ops = o


def frames(n: int, c0: int, device):
    scans, _, _ = simulate_sequence(SimConfig(frames=n, seed=3, scene="legacy-street"))
    pc = PreprocessConfig(num_points=c0)
    net = [preprocess(torch.from_numpy(s).to(device), pc) for s in scans]
    loss = [prepare_for_loss(torch.from_numpy(s).to(device), pc) for s in scans]
    return net, loss, [loss_normals(c) for c in loss]


def pair_batch(net, b: int):
    """The first b frame pairs of preprocessed frames ``net`` (as ``frames`` returns them)
    stacked into the network's inputs (src_pts, src_nrm, tgt_pts, tgt_nrm)."""
    src = [torch.stack([net[i][j] for i in range(b)]) for j in (0, 1)]
    tgt = [torch.stack([net[i + 1][j] for i in range(b)]) for j in (0, 1)]
    return src[0], src[1], tgt[0], tgt[1]


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def median_ms(fn, device, reps: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def bench(name: str, cfg: ModelConfig, device, data, reps: int, peer: bool, batch: int):
    net, loss, lnrm = data
    model = UnPWCSVDLO(cfg).to(device)
    rows = []
    fwd_args = (net[0][0][None], net[0][1][None], net[1][0][None], net[1][1][None])

    def forward():
        with torch.inference_mode():
            model.eval()(*fwd_args)
    ours = median_ms(forward, device, reps)
    row = dict(model=name, params=count_parameters(model), what="forward, batch 1",
               ours_ms=round(ours, 2))
    if peer:
        with torch_ops():
            theirs = median_ms(forward, device, max(1, reps // 3))
        row.update(torch_ms=round(theirs, 2), speedup=round(theirs / ours, 2))
    rows.append(row)

    b = min(batch, len(net) - 1)
    args = pair_batch(net, b)
    ls, lmask = pad_clouds(loss[:b])
    lt, ln, _ = pad_clouds(loss[1:b + 1], lnrm[1:b + 1])
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step():
        model.train()
        out = model(*args)
        res = unsupervised_loss(out.rotations, out.translations, out.levels, ls, lt, ln, lmask)
        opt.zero_grad(set_to_none=True)
        res.total.backward()
        opt.step()
    if device.type == "cuda":
        step()
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    ms = median_ms(step, device, max(2, reps // 2))
    row = dict(model=name, params=count_parameters(model), what=f"train step, batch {b}",
               ours_ms=round(ms, 1), pairs_per_s=round(b / ms * 1e3, 2))
    if device.type == "cuda":
        row["peak_gb"] = round(torch.cuda.max_memory_allocated() / 1e9, 2)
    rows.append(row)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path)
    p.add_argument("--quick", action="store_true", help="lite model only, fewer repetitions")
    p.add_argument("--batch", type=int, default=10)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not (torch.cuda.is_available() and build_info()["cuda"]):
        sys.exit("bench_model: --device cuda needs a GPU and a build with CUDA kernels")
    machine = torch.cuda.get_device_name() if device.type == "cuda" else cpu_model()
    threads = torch.get_num_threads()
    configs = [("lite", ModelConfig.lite())]
    if not args.quick:
        configs.append(("default", ModelConfig()))
    rows = []
    for name, cfg in configs:
        data = frames(args.batch + 1, cfg.num_points[0], device)
        reps = 3 if args.quick or (device.type == "cpu" and name == "default") else 10
        peer = not (device.type == "cpu" and name == "default")
        rows += bench(name, cfg, device, data, reps, peer, args.batch)
        for r in rows[-2:]:
            print(json.dumps(r), flush=True)
    print(f"\n{machine}, {threads} threads, torch {torch.__version__}\n")
    print("| model | params | what | ours (ms) | plain torch (ms) | speedup | pairs/s | peak GB |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['model']} | {r['params'] / 1e6:.2f} M | {r['what']} | {r['ours_ms']} | "
              f"{r.get('torch_ms', '')} | {r.get('speedup', '')} | {r.get('pairs_per_s', '')} | "
              f"{r.get('peak_gb', '')} |")
    if args.json:
        args.json.write_text(json.dumps(dict(machine=machine, threads=threads, rows=rows),
                                        indent=1))


if __name__ == "__main__":
    main()
