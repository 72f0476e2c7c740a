"""How :meth:`Odometry.run <unpwc_svdlo.Odometry.run>` feeds scans to the estimator.

A runner reads the scans, has them prepared (:meth:`Estimator.prepare
<unpwc_svdlo.estimator.Estimator.prepare>`), sends chunks of pairs through the network in
one batch (:meth:`~unpwc_svdlo.estimator.Estimator.lookahead`) and advances the trajectory
frame by frame (:meth:`~unpwc_svdlo.estimator.Estimator.advance`). The three differ only in
where the reading and the preparation happen; the poses are the same with every runner:

- :class:`SerialRunner`: everything on the calling thread, nothing read ahead (for an
  iterable that must not run ahead, say one that depends on the poses);
- :class:`PrefetchRunner`: a background thread reads ``depth`` scans ahead; the calling
  thread prepares them (on the CPU a second preparing thread would compete with the network
  for the cores);
- :class:`StagedRunner`: a background thread reads and ``workers`` more prepare
  (:func:`default_workers`: 3 where the batches replay from CUDA graphs, outside the
  hybrid mode, else 2); on CUDA
  in the hybrid mode one more runs the network batches a chunk ahead of the frames'
  refinement (``network_thread``), on a stream of its own; each preparing thread runs on a
  side stream of its own (pinned host memory, a
  non-blocking copy, the preprocessing, an event the network's stream waits for) while the
  network works. With several workers a sequence's files are read by the preparing
  threads (:meth:`ScanList.lazy_scans <unpwc_svdlo.data.base.ScanList.lazy_scans>`), so
  reading is as parallel as the preparation.

Every runner keeps a :attr:`Runner.timeline`: the seconds the last run spent in each stage,
measured on the calling thread (the stage thread's preparation as it reports it; with a
network thread, the network batches and the waits for frames are that thread's).
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from abc import ABC, abstractmethod

import numpy as np
import torch

from unpwc_svdlo._prefetch import Prefetcher
from unpwc_svdlo.data.base import LazyScan, Sequence, UnreadableScan
from unpwc_svdlo.estimator import Estimator, PreparedScan
from unpwc_svdlo.frames import BadFrame, as_tensor
from unpwc_svdlo.model.graphed import GraphedForward

__all__ = ["DEFAULT_WORKERS", "GRAPHED_WORKERS", "PrefetchRunner", "Runner", "SerialRunner",
           "StagedRunner", "TIMELINE_STAGES", "default_workers", "make_runner"]

# The preparing stream runs at a higher priority than the network's: its host syncs wait
# for its own small kernels, which then need not queue behind a batch of the network's.
_PREP_STREAM_PRIORITY = -1

# The stages of Runner.timeline, in a frame's order.
TIMELINE_STAGES = ("waiting for frames", "preparation", "stage events", "network batch",
                   "per-frame steps")


class _Frame:
    """One scan on its way through a run: how to return its pose (``kind``: "numpy" or a
    torch.device) and either its ``tensor`` or its preparation ``prep`` (a
    :class:`PreparedScan` or the :class:`BadFrame`), the CUDA event after which ``prep`` is
    ready (None on the CPU) and the ``seconds`` the preparation took; or the ``error`` that
    ``as_tensor`` raised for it (wrong type or shape), raised again at its frame."""

    __slots__ = ("kind", "tensor", "prep", "event", "seconds", "error")

    def __init__(self, kind=None, tensor=None, prep=None, event=None, seconds=0.0,
                 error=None):
        self.kind, self.tensor, self.prep, self.event, self.seconds, self.error = \
            kind, tensor, prep, event, seconds, error


def unreadable_frame(scan: UnreadableScan, bad_frames: str) -> _Frame:
    """A scan file its reader refused: a bad frame with the reader's reason, or with
    ``bad_frames="raise"`` the reader's own error, raised at its frame."""
    if bad_frames == "raise":
        return _Frame(error=scan.error)
    return _Frame("numpy", prep=BadFrame(scan.reason))


class Runner(ABC):
    """The interface: :meth:`steps` runs an estimator over scans. Subclasses choose the
    feed (:meth:`_open`)."""

    #: read-ahead depth; None: twice the chunk, at least 2
    depth: int | None = None

    def __init__(self):
        self.timeline: dict[str, float] = {}

    @abstractmethod
    def _open(self, est: Estimator, source, depth: int):
        """An iterator of scans or :class:`_Frame` s, and a function that closes it."""

    def _source(self, est: Estimator, frames):
        """What the feed iterates: a :class:`~unpwc_svdlo.data.Sequence`'s scans (a file
        its reader refuses as an :class:`UnreadableScan`), else ``frames`` itself."""
        return frames.scans(unreadable="mark") if isinstance(frames, Sequence) else frames

    def chunk_size(self, est: Estimator, batch_size: int) -> int:
        """Frames a network batch takes: ``batch_size``, or 1 for a sequential estimator."""
        return 1 if est.sequential else batch_size

    def read_ahead(self, est: Estimator, batch_size: int) -> int:
        """How many scans a run reads ahead: :attr:`depth`, else twice the chunk, at least 2."""
        return max(2, 2 * self.chunk_size(est, batch_size)) if self.depth is None \
            else self.depth

    def steps(self, est: Estimator, source, batch_size: int = 1):
        """Run ``est`` (from its current state) over the scans of ``source``: yields
        ``(pose (4, 4) float64 numpy, FrameInfo, kind)`` per frame, ``kind`` being "numpy"
        or the scan's torch.device. What the iterable raises, or a scan of the wrong type or
        shape, is raised at its frame, after the frames before it."""
        self.timeline = dict.fromkeys(TIMELINE_STAGES, 0.0)
        size = self.chunk_size(est, batch_size)
        feed, close = self._open(est, self._source(est, source), self.read_ahead(est, batch_size))
        batches = self._batches(est, self._chunks(est, feed, size))
        try:
            for chunk, error, batch in batches:
                if chunk:
                    yield from self._advance(est, chunk, *batch)
                if error is not None:
                    raise error
        finally:
            close()           # the feed first: a thread batching ahead waits on it
            batches.close()

    def _batches(self, est: Estimator, chunks):
        """``(frames, error, (preps, ahead, shared seconds))`` for each chunk, its network
        batch run on the calling thread as the chunk comes (against the estimator's last
        good frame); a runner may run them ahead (:class:`StagedRunner`)."""
        for chunk, error in chunks:
            yield chunk, error, (self._batch(est, chunk, None) if chunk else None)

    def _batch(self, est: Estimator, frames: list, prev, tl: dict | None = None,
               defer: bool = False):
        """One chunk's network pairs in one batch, the first against ``prev`` (None: the
        estimator's last good frame): ``(preps, ahead, seconds a frame)``; its seconds are
        added to ``tl`` (default the timeline). With ``defer``, ``ahead`` is a function
        returning it (:meth:`Estimator.lookahead`'s), the batch queued on the device."""
        tl = self.timeline if tl is None else tl
        t0 = time.perf_counter()
        preps, ahead = [f.prep for f in frames], [None] * len(frames)
        with torch.inference_mode():
            _adopt(est.device, frames)            # what the stage thread prepared ahead
            t1 = time.perf_counter()
            tl["stage events"] += t1 - t0
            if len(frames) > 1:
                # Frames not prepared ahead are prepared here (an unreadable file's frame
                # comes with its bad-frame reason).
                preps = [est.try_prepare(f.tensor) if p is None else p
                         for f, p in zip(frames, preps)]
                t2 = time.perf_counter()
                tl["preparation"] += t2 - t1
                ahead = est.lookahead(preps, prev, defer=defer)
                tl["network batch"] += time.perf_counter() - t2
            elif defer:
                nothing = ahead
                ahead = lambda: nothing    # noqa: E731  (no pairs: nothing queued)
        return preps, ahead, (time.perf_counter() - t0) / len(frames)

    def _advance(self, est: Estimator, frames: list, preps, ahead, shared: float):
        """The frames of a chunk in order. Each frame's runtime: its own step, plus its share
        of the chunk's batch (and of the preparation done there), plus the seconds its
        preparation took in a preparing thread."""
        tl = self.timeline
        for f, prep, hit in zip(frames, preps, ahead):
            tl["preparation"] += f.seconds
            t0 = time.perf_counter()
            with torch.inference_mode():
                info = est.advance(est.try_prepare(f.tensor) if prep is None else prep, hit)
            seconds = time.perf_counter() - t0
            tl["per-frame steps"] += seconds
            info.runtime = seconds + shared + f.seconds
            yield est.pose, info, f.kind

    def _chunks(self, est: Estimator, it, size: int):
        """``(frames, error)`` chunks of ``size`` from ``it``. ``error`` is an exception of
        the iterable, or the wrong type or shape of a scan, at the frame after ``frames``:
        that chunk is cut there and is the last one."""
        chunk, error = [], None
        tl = self.timeline
        while error is None:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                break
            except Exception as err:   # noqa: BLE001  (raised after the frames before)
                error = err
                break
            finally:
                tl["waiting for frames"] += time.perf_counter() - t0
            if isinstance(item, LazyScan):
                item = item.read()
            if isinstance(item, UnreadableScan):
                item = unreadable_frame(item, est.bad_frames)
            elif not isinstance(item, _Frame):
                try:
                    tensor, kind = as_tensor(item)
                    item = _Frame(kind, tensor=tensor)
                except (TypeError, ValueError) as err:
                    item = _Frame(error=err)
            error = item.error
            if error is None:
                chunk.append(item)
                if len(chunk) == size:
                    yield chunk, None
                    chunk = []
        if chunk or error is not None:
            yield chunk, error

def _adopt(device: torch.device, frames) -> None:
    """Make this thread's stream wait for the stage's work on ``frames`` and mark their
    tensors as used on it, so that the caching allocator gives their memory back to the
    side stream only after the network is done with them."""
    main = None
    for f in frames:
        if f.event is None:
            continue
        if main is None:
            main = torch.cuda.current_stream(device)
        main.wait_event(f.event)
        if isinstance(f.prep, PreparedScan):
            for t in f.prep.tensors():
                t.record_stream(main)


class SerialRunner(Runner):
    """Reading, preparation and the network on the calling thread, nothing read ahead."""

    def _open(self, est, source, depth):
        return iter(source), lambda: None


class PrefetchRunner(Runner):
    """A background thread reads ``depth`` scans ahead (None: twice the chunk, at least
    2); the calling thread prepares them."""

    def __init__(self, depth: int | None = None):
        super().__init__()
        self.depth = _check_depth(depth)

    def _open(self, est, source, depth):
        feed = Prefetcher(source, depth, name="odometry-prefetch")
        return feed, feed.close


class StagedRunner(PrefetchRunner):
    """A background thread reads, ``workers`` more prepare (on CUDA each on a side stream
    of its own, see the module's docstring); with more than one worker a sequence's files
    are read by the preparing threads. A deskewing estimator prepares each scan only once
    the frame before it is done, so it runs as :class:`PrefetchRunner` does."""

    def __init__(self, depth: int | None = None, workers: int | None = None,
                 network_thread: bool | None = None, queue_ahead: bool | None = None):
        super().__init__(depth)
        if queue_ahead is not None and not isinstance(queue_ahead, bool):
            raise ValueError(f"StagedRunner: queue_ahead must be None, True or False, got "
                             f"{queue_ahead!r}")
        self.queue_ahead = queue_ahead
        if workers is not None and (isinstance(workers, bool) or
                                    not isinstance(workers, (int, np.integer)) or workers < 1):
            raise ValueError(f"StagedRunner: workers must be None or an int >= 1, got "
                             f"{workers!r}")
        if network_thread is not None and not isinstance(network_thread, bool):
            raise ValueError(f"StagedRunner: network_thread must be None, True or False, got "
                             f"{network_thread!r}")
        self.workers = None if workers is None else int(workers)
        self.network_thread = network_thread

    def workers_for(self, est: Estimator) -> int:
        """The preparing threads for ``est``: ``workers``, or where None
        :func:`default_workers`."""
        return default_workers(est) if self.workers is None else self.workers

    def batches_ahead(self, est: Estimator) -> bool:
        """Whether the network batches run in a thread of their own, one chunk ahead of the
        frames' advance: ``network_thread``, or where None, on CUDA for an estimator with
        post-steps (the hybrid mode, whose per-frame refinement then overlaps the next
        batch); never for a sequential (deskewing) one."""
        if est.sequential:
            return False
        if self.network_thread is not None:
            return self.network_thread
        return bool(est.post_steps) and est.device.type == "cuda"

    def queues_ahead(self, est: Estimator) -> bool:
        """Whether, without a network thread, each chunk's batch is queued on the device
        before the results of the chunk before are read (so the device does not wait for
        the host between batches): ``queue_ahead``, or where None on CUDA; never for a
        sequential (deskewing) estimator or with a network thread."""
        if est.sequential or self.batches_ahead(est):
            return False
        if self.queue_ahead is not None:
            return self.queue_ahead
        return est.device.type == "cuda"

    def _queued(self, est, chunks):
        """:meth:`_batches` with each chunk's batch queued before the chunk before is read
        back, the first pair against the last prepared frame of the chunk before (as a
        network thread's; :meth:`Estimator.advance` checks the reference)."""
        pending, prev = None, None

        def read(item):
            chunk, error, queued = item
            if not chunk:
                return chunk, error, None
            preps, ahead, shared = queued
            t0 = time.perf_counter()
            ahead = ahead()
            spent = time.perf_counter() - t0
            self.timeline["network batch"] += spent
            return chunk, error, (preps, ahead, shared + spent / len(chunk))

        for chunk, error in chunks:
            queued = None
            if chunk:
                try:
                    queued = self._batch(est, chunk, prev, defer=True)
                except Exception:
                    # The chunk before is done first, as without queuing ahead.
                    if pending is not None:
                        yield read(pending)
                    raise
                good = [p for p in queued[0] if isinstance(p, PreparedScan)]
                if good:
                    prev = good[-1]
            if pending is not None:
                yield read(pending)
            pending = (chunk, error, queued)
        if pending is not None:
            yield read(pending)

    def _batches(self, est, chunks):
        if self.queues_ahead(est):
            yield from self._queued(est, chunks)
            return
        if not self.batches_ahead(est):
            yield from super()._batches(est, chunks)
            return
        stream = torch.cuda.Stream(est.device) if est.device.type == "cuda" else None
        prev = [None]     # the last prepared frame of the chunk before (None: the estimator's)

        def batch(item):
            chunk, error = item
            if not chunk:
                return chunk, error, None, {}
            spent = collections.Counter()     # merged into the timeline by the caller
            with contextlib.ExitStack() as stack:
                if stream is not None:
                    stack.enter_context(torch.cuda.stream(stream))
                out = self._batch(est, chunk, prev[0], spent)
            good = [p for p in out[0] if isinstance(p, PreparedScan)]
            if good:
                prev[0] = good[-1]
            return chunk, error, out, spent

        ahead = Prefetcher(chunks, 1, stage=batch, name="odometry-network")
        try:
            for chunk, error, out, spent in ahead:
                for k, v in spent.items():
                    self.timeline[k] += v
                if chunk and stream is not None:
                    # This thread's stream waits for the preparation too (the post-steps'
                    # states, the raw points) and marks what it uses.
                    _adopt(est.device, chunk)
                yield chunk, error, out
        finally:
            ahead.close()

    def read_ahead(self, est, batch_size):
        return max(super().read_ahead(est, batch_size), self.workers_for(est))

    def _source(self, est, frames):
        lazy = getattr(frames, "lazy_scans", None) \
            if self.workers_for(est) > 1 and not est.deskew else None
        scans = lazy() if lazy is not None and isinstance(frames, Sequence) else None
        return super()._source(est, frames) if scans is None else scans

    def _open(self, est, source, depth):
        if est.deskew:
            return super()._open(est, source, depth)
        feed = Prefetcher(source, depth, stage=_stage(est), name="odometry-prefetch",
                          workers=self.workers_for(est))
        return feed, feed.close


# Preparing threads of the staged runner: two keep one side stream's host waits (the
# voxel grid's size, the finite points' count) off the other's critical path
# (docs/benchmarks.md, issue 39's table). Where the batches replay from CUDA graphs the
# network costs the host little and the preparation is the bound: a third thread helps.
DEFAULT_WORKERS = 2
GRAPHED_WORKERS = 3


def default_workers(est: Estimator) -> int:
    """The staged runner's preparing threads when none are given: :data:`GRAPHED_WORKERS`
    on CUDA for an estimator whose batches replay from CUDA graphs (lite's default) and that
    has no post-steps (the hybrid mode's refinement, bound by the calling thread, is not
    measured with more), else :data:`DEFAULT_WORKERS`."""
    fwd = est.forward
    graphed = isinstance(fwd, GraphedForward) and fwd.max_batch is None and fwd.enabled
    if graphed and est.device.type == "cuda" and not getattr(est, "post_steps", ()):
        return GRAPHED_WORKERS
    return DEFAULT_WORKERS


def _stage(est: Estimator):
    """The stage function (run by each preparing thread): a scan -> a :class:`_Frame`
    checked and prepared, on CUDA on the calling thread's own side stream."""
    keep_raw = est.needs_raw
    cuda = est.device.type == "cuda"
    local = threading.local()

    def load(scan) -> _Frame:
        if isinstance(scan, LazyScan):
            scan = scan.read()
        if isinstance(scan, UnreadableScan):
            return unreadable_frame(scan, est.bad_frames)
        try:
            tensor, kind = as_tensor(scan)
        except (TypeError, ValueError) as err:
            return _Frame(error=err)
        t0 = time.perf_counter()
        event = None
        with torch.inference_mode():          # thread-local: this thread's own
            if not cuda:
                prep = est.try_prepare(tensor)
            else:
                stream = getattr(local, "stream", None)
                if stream is None:
                    stream = local.stream = torch.cuda.Stream(est.device,
                                                              priority=_PREP_STREAM_PRIORITY)
                # A CUDA scan was made on this thread's current stream of its device.
                made = torch.cuda.current_stream(tensor.device) if tensor.is_cuda else None
                with torch.cuda.device(stream.device), torch.cuda.stream(stream):
                    if made is not None:
                        stream.wait_stream(made)
                        if tensor.device == stream.device:
                            tensor.record_stream(stream)
                    else:
                        tensor = tensor.pin_memory().to(stream.device, non_blocking=True)
                    prep = est.try_prepare(tensor)
                    event = torch.cuda.Event()
                    event.record(stream)
        if not keep_raw and isinstance(prep, PreparedScan):
            prep = prep.without_raw()
        return _Frame(kind, prep=prep, event=event, seconds=time.perf_counter() - t0)

    return load


def _check_depth(depth):
    if depth is None:
        return None
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 1:
        raise ValueError(f"runner: depth must be None or an int >= 1, got {depth!r}")
    return int(depth)


RUNNERS = {"serial": SerialRunner, "prefetch": PrefetchRunner, "staged": StagedRunner}


def make_runner(runner, prefetch, device: torch.device) -> Runner:
    """The runner of ``Odometry.run(runner=..., prefetch=...)``: a :class:`Runner` as given;
    a name of :data:`RUNNERS`; None: ``prefetch=0`` serial, else staged on CUDA and
    prefetching on the CPU, ``prefetch`` scans deep."""
    if isinstance(runner, Runner):
        if prefetch is not None:
            raise ValueError("Odometry.run: pass prefetch or a Runner instance, not both "
                             "(the runner holds its depth)")
        return runner
    if prefetch is not None and (isinstance(prefetch, bool) or
                                 not isinstance(prefetch, (int, np.integer)) or prefetch < 0):
        raise ValueError(f"Odometry.run: prefetch must be None or an int >= 0, got "
                         f"{prefetch!r}")
    if runner is None:
        if prefetch == 0:
            return SerialRunner()
        runner = "staged" if device.type == "cuda" else "prefetch"
    if runner not in RUNNERS:
        raise ValueError(f"Odometry.run: runner must be a Runner, None or one of "
                         f"{sorted(RUNNERS)}, got {runner!r}")
    if runner == "serial":
        if prefetch:
            raise ValueError(f"Odometry.run: the serial runner reads nothing ahead; got "
                             f"prefetch={prefetch}")
        return SerialRunner()
    if prefetch == 0:
        raise ValueError(f"Odometry.run: the {runner} runner reads ahead; prefetch=0 is the "
                         f"serial runner")
    return RUNNERS[runner](None if prefetch is None else int(prefetch))
