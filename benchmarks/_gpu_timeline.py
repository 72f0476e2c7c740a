"""What the GPU did under a torch.profiler run, for the benchmarks' diagnosis options: how
long it ran at least one kernel (the union of the kernels' spans), per stream, and which
kernels took the most of it. A diagnosis, not a speed: the profiler slows the host down."""

from __future__ import annotations

import math
from collections import defaultdict

import torch

__all__ = ["activities", "kernel_summary", "union_s"]


def activities() -> list:
    return [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]


def union_s(spans) -> float:
    """Seconds covered by the union of (start, end) spans given in microseconds."""
    total, end = 0.0, -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total * 1e-6


def kernel_summary(prof, top: int = 8) -> dict:
    """The GPU kernels of a finished ``torch.profiler.profile``: their count, busy seconds
    (union of spans), summed seconds, first-to-last span, per stream, and the ``top``
    kernel names by summed time; and the host's CUDA runtime calls (launches, copies,
    synchronisations) by summed seconds, with the threads that made them."""
    events = prof.events()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    calls, threads = defaultdict(float), defaultdict(set)
    for e in events:
        if e.device_type == torch.autograd.DeviceType.CPU and e.name.startswith("cuda"):
            calls[e.name] += (e.time_range.end - e.time_range.start) * 1e-6
            threads[e.name].add(e.thread)
    spans = [(e.time_range.start, e.time_range.end) for e in kernels]
    streams, names = defaultdict(list), defaultdict(float)
    for e, sp in zip(kernels, spans):
        streams[e.device_resource_id].append(sp)
        names[e.name[:80]] += (sp[1] - sp[0]) * 1e-6
    first = min((a for a, _ in spans), default=0.0)
    last = max((b for _, b in spans), default=0.0)
    return {"kernels": len(kernels), "gpu_busy_s": round(union_s(spans), 3),
            "gpu_span_s": round((last - first) * 1e-6, 3),
            "kernel_time_s": round(sum(b - a for a, b in spans) * 1e-6, 3),
            "streams": {str(k): {"kernels": len(v), "busy_s": round(union_s(v), 3)}
                        for k, v in sorted(streams.items(), key=lambda kv: -len(kv[1]))},
            "top_kernels_s": {k: round(v, 4) for k, v in
                              sorted(names.items(), key=lambda kv: -kv[1])[:top]},
            "runtime_calls_s": {k: {"s": round(v, 4), "threads": len(threads[k])} for k, v in
                                sorted(calls.items(), key=lambda kv: -kv[1])[:top]}}
