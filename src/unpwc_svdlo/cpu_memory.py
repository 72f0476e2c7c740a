"""Keeping freed CPU memory in the process for reuse (Linux with glibc).

PyTorch's CPU tensors come from the C library's ``malloc``. glibc serves a block of 32 MiB
or more (and, by its dynamic threshold, many smaller ones) with a fresh ``mmap`` and hands
it back to the kernel when it is freed, so each such tensor pays a page fault for every
4 KiB page it first touches. The network's neighbourhood tensors are that size (8192
points x 32 neighbours x 32 channels of float32 is exactly 32 MiB): on the 2-core VM this
made up about a quarter of the default model's forward on the CPU
(``docs/benchmarks.md``).

:func:`retain_cpu_memory` asks glibc to serve every block from its heap and to keep what is
freed there (``mallopt``: no ``mmap`` blocks, a trim threshold of 2 GiB), so a block freed
by one frame is reused by the next without faults. The cost: the process's resident
memory stays near its peak instead of shrinking between frames. ``Odometry`` on the CPU and
``train`` on the CPU call it once unless the environment variable
``UNPWC_SVDLO_RETAIN_MEMORY=0`` says not to, or the program has already chosen with
:func:`retain_cpu_memory` itself. Elsewhere (macOS, Windows, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading

__all__ = ["ENV", "retain_cpu_memory", "retaining_cpu_memory"]

ENV = "UNPWC_SVDLO_RETAIN_MEMORY"

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_RETAIN = {_M_MMAP_MAX: 0, _M_TRIM_THRESHOLD: 2 ** 31 - 1}
_GLIBC = {_M_MMAP_MAX: 65536, _M_TRIM_THRESHOLD: 128 * 1024}   # glibc's documented defaults

_lock = threading.Lock()
_state: bool | None = None    # None: not chosen yet in this process


def _libc():
    """glibc, or None where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version          # glibc only (musl has mallopt as a no-op stub)
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


def retain_cpu_memory(enable: bool = True) -> bool:
    """Keep freed CPU memory in the process for reuse (``enable=True``) or give glibc its
    default limits back (``False``; the free memory kept so far is handed back to the
    system, and glibc's dynamic ``mmap`` threshold stays off). Process-wide and immediate
    for later allocations. Returns whether memory is now retained: False where the C
    library is not glibc."""
    global _state
    if not isinstance(enable, bool):
        raise ValueError(f"retain_cpu_memory: enable must be True or False, got {enable!r}")
    libc = _libc()
    with _lock:
        if libc is None:
            _state = False
            return False
        values = _RETAIN if enable else _GLIBC
        ok = all(libc.mallopt(k, v) == 1 for k, v in values.items())
        if not enable:
            libc.malloc_trim(0)
        _state = enable and ok
        return _state


def retaining_cpu_memory() -> bool | None:
    """Whether this process retains freed CPU memory (None: not chosen yet)."""
    return _state


def retain_by_default() -> bool:
    """What ``Odometry`` and ``train`` call on the CPU: :func:`retain_cpu_memory` once per
    process, unless ``UNPWC_SVDLO_RETAIN_MEMORY=0`` or the program already chose."""
    value = os.environ.get(ENV, "1").strip()
    if value not in ("0", "1"):
        raise ValueError(f"{ENV} must be 0 or 1, got {value!r}")
    if _state is not None:
        return _state
    if value == "0":
        return False
    return retain_cpu_memory(True)
