"""Keeping freed CPU memory in the process (cpu_memory): what glibc does with a freed
block, checked through the process's resident set, and who decides."""

import ctypes
import subprocess
import sys
import warnings

import pytest

from unpwc_svdlo import cpu_memory
from unpwc_svdlo.cpu_memory import ENV, retain_by_default, retain_cpu_memory


def _glibc() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        ctypes.CDLL(None).gnu_get_libc_version
    except (OSError, AttributeError):
        return False
    return True


needs_glibc = pytest.mark.skipif(not _glibc(), reason="glibc's malloc only")


@pytest.fixture
def fresh(monkeypatch):
    """The process as if nothing had chosen yet; the earlier choice back afterwards."""
    before = cpu_memory._state
    monkeypatch.delenv(ENV, raising=False)
    cpu_memory._state = None
    yield
    retain_cpu_memory(True if before is None else before)
    cpu_memory._state = before


# Run in a process of its own: what glibc does with a freed block depends on what the heap
# holds already (a block served from free heap space is never an mmap one).
HEAP_PROBE = """
import numpy as np
from unpwc_svdlo.cpu_memory import retain_cpu_memory

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2 ** 20

def drop(mib):   # how far the resident set falls when a touched block is freed
    block = np.ones(mib * 2 ** 18, dtype=np.float32)
    peak = rss()
    del block
    return peak - rss()

print(retain_cpu_memory(True), drop(96), drop(96))
# Larger than all the heap holds: glibc's way again serves it with mmap and gives it back.
print(retain_cpu_memory(False), drop(256))
"""


@needs_glibc
def test_retained_memory_stays_in_the_process_and_default_gives_it_back():
    out = subprocess.run([sys.executable, "-c", HEAP_PROBE], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "True" and out[3] == "False"
    first, second, after = float(out[1]), float(out[2]), float(out[4])
    assert first < 16 and second < 16     # each freed 96 MiB block kept for the next one
    assert after > 200                    # the 256 MiB block handed back when freed


@needs_glibc
def test_odometry_on_the_cpu_retains_unless_told_not_to(fresh, monkeypatch):
    from unpwc_svdlo import Odometry
    from unpwc_svdlo.model import ModelConfig
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")           # randomly initialised
        Odometry(config=ModelConfig.lite(), device="cpu", refine=None)
        assert cpu_memory.retaining_cpu_memory() is True
        # The program's own choice wins over the default.
        retain_cpu_memory(False)
        Odometry(config=ModelConfig.lite(), device="cpu", refine=None)
        assert cpu_memory.retaining_cpu_memory() is False
        # The environment says no: nothing is changed.
        cpu_memory._state = None
        monkeypatch.setenv(ENV, "0")
        Odometry(config=ModelConfig.lite(), device="cpu", refine=None)
        assert cpu_memory.retaining_cpu_memory() is None
        assert retain_by_default() is False


def test_bad_choices_are_named(fresh, monkeypatch):
    with pytest.raises(ValueError, match="enable must be True or False"):
        retain_cpu_memory("yes")
    monkeypatch.setenv(ENV, "2")
    with pytest.raises(ValueError, match=f"{ENV} must be 0 or 1, got '2'"):
        retain_by_default()
    assert cpu_memory.retaining_cpu_memory() is None


def test_without_glibc_nothing_is_done(fresh, monkeypatch):
    monkeypatch.setattr(cpu_memory, "_libc", lambda: None)
    assert retain_cpu_memory(True) is False
    assert retain_by_default() is False
