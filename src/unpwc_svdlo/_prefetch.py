"""Iterate an iterable ahead of its consumer in background threads: in order, bounded.

:class:`Prefetcher` pulls the items of an iterable in one thread ("read") and, when given a
``stage`` function, passes each through it in a second thread ("stage"), so reading, the
stage and the consumer overlap. Bounded queues join the threads: however long the stream,
at most ``depth`` finished items, ``stage_depth`` read ones and one in each thread's hands
exist at a time (with ``W`` stage threads: ``depth`` rounded up to a multiple of W
finished, ``max(1, stage_depth // W)`` read ones waiting for each thread). The consumer gets the results in the iterable's order. With
``workers=W`` the stage runs in W threads: item i goes to thread ``i % W`` and the consumer
takes results from the threads in turn, so the order holds and W items are staged at once
(for a stage that waits on I/O or a device part of its time).

Whatever the iterable or the stage raises (any ``BaseException``) comes out of ``next()`` at
the position where it happened, after the items before it, with its own type and
traceback (the background frames stay in it); the iteration ends there. ``close()`` stops
the threads: a consumer that stops early must call it (``with Prefetcher(...) as p``).
The threads poll a stop flag every :data:`POLL` seconds while a queue is full or empty, so
they end within about that time unless they are inside the iterable's ``next()`` or the
stage, which cannot be interrupted; ``close()`` waits up to ``join_timeout`` seconds for
them and leaves a thread still stuck there to end by itself (it is a daemon thread and
drops its result).

Threads pay here because the work they take over releases the GIL for most of its time:
file reads and numpy's copies and ufuncs, and torch's operators (every torch and extension
op is dispatched without the GIL; on CUDA the host mostly waits for the device there).
"""

from __future__ import annotations

import queue
import threading
import time

__all__ = ["POLL", "Prefetcher"]

POLL = 0.05   # seconds between the threads' looks at the stop flag while they wait
_END = object()


class _Raised:
    """An exception of the iterable or the stage, travelling to the consumer in order."""

    __slots__ = ("error",)

    def __init__(self, error: BaseException):
        self.error = error


class Prefetcher:
    """``for item in Prefetcher(iterable, depth, stage=fn)`` yields ``fn(x)`` (or ``x``
    without a stage) for every ``x`` of ``iterable``, in order, computed ahead of the
    consumer in background threads. See the module's docstring."""

    def __init__(self, iterable, depth: int, stage=None, stage_depth: int = 2,
                 name: str = "prefetch", join_timeout: float = 2.0, workers: int = 1):
        if depth < 1 or stage_depth < 1:
            raise ValueError(f"Prefetcher: depth and stage_depth must be at least 1, got "
                             f"{depth} and {stage_depth}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"Prefetcher: workers must be an int >= 1, got {workers!r}")
        if stage is None:
            workers = 1
        it = iter(iterable)          # in the caller's thread: "not iterable" raises here
        self.join_timeout = float(join_timeout)
        self.workers = workers
        self._stop = threading.Event()
        # One output queue a stage thread (one in all without a stage); the consumer takes
        # item i from queue i % workers.
        per = max(1, -(-depth // workers))
        self._outs: list[queue.Queue] = [queue.Queue(per) for _ in range(workers)]
        self._queues = list(self._outs)
        self._taken = 0
        self._finished = False
        if stage is None:
            jobs = [(self._read, (it, self._outs), "read")]
        else:
            mids = [queue.Queue(max(1, stage_depth // workers)) for _ in range(workers)]
            self._queues += mids
            jobs = [(self._read, (it, mids), "read")]
            jobs += [(self._apply, (mid, out, stage), "stage" if workers == 1 else f"stage{w}")
                     for w, (mid, out) in enumerate(zip(mids, self._outs))]
        del it   # the read thread holds the only reference we keep: it drops it on ending
        self._threads = [threading.Thread(target=fn, args=args, name=f"{name}-{what}",
                                          daemon=True) for fn, args, what in jobs]
        for t in self._threads:
            t.start()

    # -- background threads ------------------------------------------------------------------
    def _put(self, q: queue.Queue, item) -> bool:
        while not self._stop.is_set():
            try:
                q.put(item, timeout=POLL)
                return True
            except queue.Full:
                pass
        return False

    def _get(self, q: queue.Queue):
        while not self._stop.is_set():
            try:
                return q.get(timeout=POLL)
            except queue.Empty:
                pass
        return _END

    def _read(self, it, outs: list[queue.Queue]) -> None:
        i = 0
        while not self._stop.is_set():
            try:
                item = next(it)
            except StopIteration:
                item = _END
            except BaseException as err:   # noqa: B036 (the consumer re-raises it)
                item = _Raised(err)
            if not self._put(outs[i % len(outs)], item):
                return
            i += 1
            if item is _END or isinstance(item, _Raised):
                for k in range(1, len(outs)):     # the other stage threads end too
                    if not self._put(outs[(i - 1 + k) % len(outs)], _END):
                        return
                return

    def _apply(self, inq: queue.Queue, out: queue.Queue, stage) -> None:
        while True:
            item = self._get(inq)
            if item is not _END and not isinstance(item, _Raised):
                try:
                    item = stage(item)
                except BaseException as err:   # noqa: B036 (the consumer re-raises it)
                    item = _Raised(err)
            if not self._put(out, item) or item is _END or isinstance(item, _Raised):
                return

    # -- the consumer --------------------------------------------------------------------------
    def __iter__(self):
        return self

    def __next__(self):
        if self._finished:
            raise StopIteration
        out = self._outs[self._taken % len(self._outs)]
        while True:
            try:
                item = out.get(timeout=POLL)
                break
            except queue.Empty:
                if self._stop.is_set():
                    self._finished = True
                    raise StopIteration from None
                if not any(t.is_alive() for t in self._threads) and out.empty():
                    self._finished = True
                    raise RuntimeError("Prefetcher: the background threads ended without "
                                       "a result") from None
        self._taken += 1
        if item is _END:
            self._finished = True
            raise StopIteration
        if isinstance(item, _Raised):
            self._finished = True
            err, item = item.error, None
            try:
                raise err     # its own traceback goes on (the background frames included)
            finally:
                err = None
        return item

    def close(self) -> None:
        """Stop the threads and drop what they had prepared; idempotent."""
        self._finished = True
        self._stop.set()
        deadline = time.monotonic() + self.join_timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        for q in self._queues:    # release prepared items (device memory) now
            while True:
                try:
                    q.get_nowait()
                except queue.Empty:
                    break

    def alive(self) -> bool:
        """Whether a background thread is still running."""
        return any(t.is_alive() for t in self._threads)

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
