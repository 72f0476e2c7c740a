"""The network's inference forward replayed from captured CUDA graphs.

A batched forward of the default model launches about 500 kernels; with Python, the
module calls and the launches themselves, the host needs about as long to issue them as the
GPU needs to run them, and in ``Odometry.run`` that host time is shared with the thread that
prepares the next scans. A CUDA graph captured once per input shape replays the same kernels
with one launch. :class:`GraphedForward` wraps a model for that. ``Odometry`` replays
graphs for its one-pair forwards by default (``step``, where the host's launches bound the
forward), and for ``run``'s batches too with a small network (lite, whose eager batch costs
the host more than the GPU); not for the default model's batches, where they made the
pipeline slower (the graph's dense stream of kernels delays the preparing threads'
preprocessing; docs/odometry.md). Eager on the first call of
a shape (which also warms every lazy initialisation up), captured on the second, replayed
from the third on; any failure to capture falls back to eager calls for good, with a warning.

What a graph needs from the forward, and ours gives: no host synchronisation (the kernels'
data checks are off inside :func:`unpwc_svdlo.ops.unchecked`, which the capture and every
replay run under), the same shapes, and no host-side branching on tensor values.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Callable

import torch

from unpwc_svdlo import ops

__all__ = ["GraphedForward"]


def _positive_int(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"GraphedForward: {name} must be a positive int, got {v!r}")


class GraphedForward:
    """``forward(*tensors)`` of ``model`` for inference on CUDA, replayed from CUDA graphs.

    Args:
        model: the module (``UnPWCSVDLO`` or one with its call signature); called in eval
            mode without gradients (the caller's ``torch.inference_mode()``).
        max_graphs: graphs kept at once (one per input shape; the oldest is dropped).
        max_batch: the largest batch (first dimension) run from a graph; larger ones run
            eagerly (None: any).

    Calls with gradients enabled, on CPU tensors or with more than ``max_batch`` pairs run
    eagerly (always under ``ops.unchecked()``), as does every call after a failed capture. The
    output of a replay lives in the graph's own memory: it is overwritten by the next call of
    the same shape, so use (or copy) what you need from it first. A replay gives the same
    kernels, hence the same values, as the eager forward under ``ops.unchecked()``.
    """

    def __init__(self, model: torch.nn.Module, max_graphs: int = 4, max_batch: int | None = None):
        _positive_int("max_graphs", max_graphs)
        if max_batch is not None:
            _positive_int("max_batch", max_batch)
        self.model = model
        if not hasattr(model, "forward_chain"):
            self.chain = None      # a model without chains: the estimator runs pairs
        self.max_graphs = max_graphs
        self.max_batch = max_batch
        self.enabled = True
        self._seen: set = set()
        self._graphs: dict = {}    # key -> (graph, static inputs, static output)
        self.replays = 0           # for the tests and the benchmark's report
        self.captures = 0

    @staticmethod
    def _key(args):
        return tuple((tuple(a.shape), a.dtype, a.device) for a in args)

    def _eager(self, args, chain=False):
        with ops.unchecked():
            return self.model.forward_chain(*args) if chain else self.model(*args)

    def __call__(self, *args: torch.Tensor):
        return self._run(args, False)

    def chain(self, points: torch.Tensor, normals: torch.Tensor):
        """``model.forward_chain(points, normals)`` (B+1 consecutive clouds, B pairs), from a
        graph of its own per shape as the pair forward's, for the same ``max_batch`` pairs."""
        return self._run((points, normals), True)

    def _run(self, args, chain: bool):
        cuda = all(isinstance(a, torch.Tensor) and a.is_cuda for a in args) and len(args) > 0
        pairs = args[0].shape[0] - 1 if chain else args[0].shape[0]
        too_big = self.max_batch is not None and cuda and pairs > self.max_batch
        if not (self.enabled and cuda) or torch.is_grad_enabled() or too_big:
            return self._eager(args, chain)
        key = (chain,) + self._key(args)
        entry = self._graphs.get(key)
        if entry is None:
            if key not in self._seen:              # first sight: eager (and warm)
                self._seen.add(key)
                return self._eager(args, chain)
            entry = self._capture(key, args, chain)
            if entry is None:
                return self._eager(args, chain)
        graph, static_in, static_out = entry
        for s, a in zip(static_in, args):
            s.copy_(a)
        graph.replay()
        self.replays += 1
        return static_out

    def _capture(self, key, args, chain=False):
        try:
            static_in = [a.clone() for a in args]
            # torch's recipe: warm up on a side stream before capturing.
            side = torch.cuda.Stream(args[0].device)
            side.wait_stream(torch.cuda.current_stream(args[0].device))
            with torch.cuda.stream(side):
                self._eager(static_in, chain)
            torch.cuda.current_stream(args[0].device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            # thread_local: Odometry's stage thread keeps using the GPU (and synchronising)
            # on its own stream while this thread captures.
            with torch.cuda.graph(graph, capture_error_mode="thread_local"):
                static_out = self._eager(static_in, chain)
        except Exception as err:   # noqa: BLE001  (any failure: eager from now on)
            self.enabled = False
            self._graphs.clear()
            warnings.warn(f"GraphedForward: capturing a CUDA graph failed ({type(err).__name__}: "
                          f"{err}); the network runs eagerly from now on", stacklevel=3)
            return None
        if len(self._graphs) >= self.max_graphs:
            self._graphs.pop(next(iter(self._graphs)))
        self._graphs[key] = (graph, static_in, static_out)
        self.captures += 1
        return self._graphs[key]


def graphed_or_eager(model: torch.nn.Module, device: torch.device, enabled: bool | None,
                     autocast: torch.dtype | None = None) -> Callable:
    """The forward ``Odometry`` calls, always under ``ops.unchecked()``: on CUDA a
    :class:`GraphedForward` for every batch size when ``enabled`` is True, for batches of one
    pair when it is None (``step`` and the hybrid mode), none when False. ``autocast``: a
    dtype to run the eager forward under ``torch.autocast`` (the CPU's bfloat16)."""
    if enabled is not False and device.type == "cuda" and autocast is None:
        return GraphedForward(model, max_batch=None if enabled else 1)

    def scope():
        return torch.autocast(device.type, dtype=autocast) if autocast is not None \
            else contextlib.nullcontext()

    def eager(*args):
        with ops.unchecked(), scope():
            return model(*args)
    if hasattr(model, "forward_chain"):
        def chain(points, normals):
            with ops.unchecked(), scope():
                return model.forward_chain(points, normals)
        eager.chain = chain
    if device.type == "cpu" and hasattr(model, "encode") and hasattr(model, "decode"):
        # One pair at a time (the default model's batches on the CPU, step): the estimator
        # keeps each frame's encoding for the next pair (Estimator.estimate). On CUDA the
        # batches are chains and one-pair forwards replay graphs, so this stays off there.
        def encode(points, normals):
            with ops.unchecked(), scope():
                return model.encode(points, normals)

        def decode(src, tgt):
            with ops.unchecked(), scope():
                return model.decode(src, tgt)
        eager.encode, eager.decode = encode, decode
        # What a kept encoding was made with: the parameters' storage and in-place versions
        # (adapt's steps and load_state_dict change them).
        eager.weights_key = lambda: tuple((p.data_ptr(), p._version) for p in model.parameters())
    return eager
