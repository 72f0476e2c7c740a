"""unpwc_svdlo: deep unsupervised lidar odometry (UnPWC-SVDLO) on a C++/CUDA kernel core.

The compiled kernels live in ``unpwc_svdlo._C`` and are reached through the typed wrappers
of :mod:`unpwc_svdlo.ops`.
"""

from unpwc_svdlo._ext import build_info
from unpwc_svdlo import ops
from unpwc_svdlo.cpu_memory import retain_cpu_memory

__version__ = "0.1.0"

__all__ = ["Odometry", "Trajectory", "__version__", "build_info", "ops", "retain_cpu_memory"]


def __getattr__(name):
    # Lazy: ``import unpwc_svdlo`` does not import the network until Odometry is asked for.
    if name in ("Odometry", "Trajectory"):
        from unpwc_svdlo import odometry
        return getattr(odometry, name)
    raise AttributeError(f"module 'unpwc_svdlo' has no attribute {name!r}")
