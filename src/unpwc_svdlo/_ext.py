"""Loads the compiled extension and says what it was built with."""

from __future__ import annotations

import functools

import torch  # noqa: F401  (torch's libraries must be loaded before _C)

try:
    from unpwc_svdlo import _C
except ImportError as err:  # pragma: no cover - exercised only on broken installs
    raise ImportError(
        "unpwc_svdlo's compiled extension (unpwc_svdlo._C) failed to load: "
        f"{err}. Build it against the installed torch with "
        "`pip install --no-build-isolation .` (see README.md)."
    ) from err


@functools.cache
def build_info() -> dict:
    """What the extension was compiled with.

    Returns a dict with ``cuda`` (bool: CUDA kernels compiled), ``cuda_version``,
    ``cuda_archs``, ``torch_version`` (the torch it was built against), ``nanoflann_version``
    and ``compiler``.
    """
    info = dict(_C.build_info())
    info["nanoflann_version"] = "{}.{}.{}".format(
        info["nanoflann_version"] >> 8, (info["nanoflann_version"] >> 4) & 0xF,
        info["nanoflann_version"] & 0xF)
    return info


def extension_path() -> str:
    """The file the compiled extension was loaded from."""
    return _C.__file__


def check_torch_version() -> None:
    """Raise when the running torch is not the one the extension was compiled against."""
    built = build_info()["torch_version"].split("+")[0]
    running = torch.__version__.split("+")[0]
    if built.split(".")[:2] != running.split(".")[:2]:
        raise ImportError(
            f"unpwc_svdlo was compiled against torch {built} but torch {running} is running; "
            "rebuild with `pip install --no-build-isolation .`")


check_torch_version()
