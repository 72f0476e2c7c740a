"""Where the network's inference time goes: a torch.profiler table of one batched forward.

    python benchmarks/profile_model.py [--device cuda] [--models default,lite] [--batch 16]
                                       [--json out.json] [--top 25]

For each model (the shipped weights): the median forward time of a batch of frame pairs
(the batch ``Odometry.run`` sends on CUDA; on CUDA also with the kernels' data checks off,
as one chain of consecutive clouds (``forward_chain``, each cloud encoded once, as
``Odometry.run`` sends its batches) and replayed from a CUDA graph), then one profiled
forward with the ops ranked by their own device time (self CUDA time on a GPU, self CPU
time on the CPU), and the same forward with TF32 matmuls and under bf16 autocast timed
beside it, each with its largest pose difference from float32 (whether reduced precision
is a road to issue 6's 200 frames/s; nothing here changes what ``Odometry`` runs). A diagnosis tool, not a claim:
speed claims live in bench_odometry.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_model import frames, median_ms, pair_batch, sync  # noqa: E402

from unpwc_svdlo import build_info, ops  # noqa: E402
from unpwc_svdlo.model.graphed import GraphedForward  # noqa: E402
from unpwc_svdlo.odometry import Odometry  # noqa: E402


def max_dT(a, b) -> float:
    """The largest translation difference (m) between two network outputs."""
    return float((a.T.double() - b.T.double()).abs().max())


def profile_one(name: str, device, batch: int, reps: int, top: int) -> dict:
    odo = Odometry.from_pretrained(device=device, name=name)
    model = odo.model
    net = frames(batch + 1, odo.config.num_points[0], device)[0]
    args = pair_batch(net, batch)
    chain = [torch.stack([f[j] for f in net[:batch + 1]]) for j in (0, 1)]

    def forward():
        with torch.inference_mode():
            return model(*args)
    fp32_ms = median_ms(forward, device, reps, warmup=2)
    ref = forward()   # the float32 poses the reduced-precision runs are compared with
    extra = {}
    if device.type == "cuda":
        # What Odometry runs: the kernels' data checks off (no synchronisation per op), then
        # the same forward replayed from a CUDA graph (model/graphed.py).
        def forward_unchecked():
            with torch.inference_mode(), ops.unchecked():
                return model(*args)
        graphed = GraphedForward(model)

        def forward_graphed():
            with torch.inference_mode():
                return graphed(*args)
        extra["unchecked_ms"] = round(median_ms(forward_unchecked, device, reps, warmup=2), 2)

        def chain_unchecked():   # the same pairs as one chain of batch + 1 clouds
            with torch.inference_mode(), ops.unchecked():
                return model.forward_chain(*chain)
        extra["chain_unchecked_ms"] = round(median_ms(chain_unchecked, device, reps,
                                                      warmup=2), 2)
        extra["chain_max_dT_m"] = max_dT(ref, chain_unchecked())
        extra["graphed_ms"] = round(median_ms(forward_graphed, device, reps, warmup=3), 2)
        extra["graphed_max_dT_m"] = max_dT(ref, forward_graphed())
        extra["graph_replays"] = graphed.replays
    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts) as prof:
        forward()
        sync(device)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    table = prof.key_averages().table(sort_by=key, row_limit=top)
    rows = []
    for ev in sorted(prof.key_averages(), key=lambda e: getattr(e, key, 0.0), reverse=True)[:top]:
        rows.append(dict(op=ev.key, calls=ev.count,
                         self_device_us=round(float(getattr(ev, "self_device_time_total",
                                                            getattr(ev, key, 0.0))), 1),
                         self_cpu_us=round(float(ev.self_cpu_time_total), 1)))
    row = dict(model=name, batch=int(args[0].shape[0]), fp32_ms=round(fp32_ms, 2),
               ms_per_pair=round(fp32_ms / args[0].shape[0], 3), top=rows, **extra)
    if device.type == "cuda":   # TF32 matmuls (torch's default is full float32 for matmul)
        before = torch.backends.cuda.matmul.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = True
        try:
            row["tf32_ms"] = round(median_ms(forward, device, reps, warmup=2), 2)
            row["tf32_max_dT_m"] = max_dT(ref, forward())
        finally:
            torch.backends.cuda.matmul.allow_tf32 = before
    try:   # bf16 autocast: its time and how far its poses move
        def forward_bf16():
            with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16):
                return model(*args)
        row["bf16_ms"] = round(median_ms(forward_bf16, device, reps, warmup=2), 2)
        low = forward_bf16()
        row["bf16_max_dT_m"] = max_dT(ref, low)
        row["bf16_max_dR"] = float((ref.R.double() - low.R.double()).abs().max())
    except Exception as err:   # noqa: BLE001  (a diagnosis: report why it failed, go on)
        row["bf16_error"] = f"{type(err).__name__}: {err}"[:300]
    print(f"== {name}: batch {row['batch']}, {row['fp32_ms']} ms a forward "
          f"({row['ms_per_pair']} ms a pair); unchecked {row.get('unchecked_ms')}; as a chain "
          f"{row.get('chain_unchecked_ms')}; graphed "
          f"{row.get('graphed_ms')}; tf32 {row.get('tf32_ms')}; bf16 autocast "
          f"{row.get('bf16_ms', row.get('bf16_error'))}")
    print(table)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--models", default="default,lite")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    device = torch.device(a.device)
    if a.batch < 1 or a.reps < 1 or a.top < 1:
        ap.error("--batch, --reps and --top must be positive")
    name = torch.cuda.get_device_name() if device.type == "cuda" else "cpu"
    print(f"{name}, torch {torch.__version__}, {build_info()}")
    out = dict(device=name, torch=torch.__version__,
               rows=[profile_one(m, device, a.batch, a.reps, a.top)
                     for m in a.models.split(",")])
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
