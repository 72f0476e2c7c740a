"""Shared test configuration: hypothesis profiles, the `cuda` marker and the `variant`
fixture (kernel variants)."""

import contextlib
import os

import pytest
import torch
from hypothesis import HealthCheck, settings

import unpwc_svdlo

settings.register_profile(
    "default", max_examples=40, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile(
    "ci", max_examples=60, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

HAS_CUDA = torch.cuda.is_available() and unpwc_svdlo.build_info()["cuda"]


@pytest.fixture
def variant():
    """``variant(op, name)`` names the kernel variant ``op`` runs for the rest of the test
    (``ops.kernel_variant``); every op named goes back to its choice after."""
    from unpwc_svdlo import ops
    with contextlib.ExitStack() as stack:
        yield lambda op, name: stack.enter_context(ops.kernel_variant(op, name))


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="needs a CUDA GPU and a build with CUDA kernels")
    for item in items:
        if "cuda" in item.keywords and not HAS_CUDA:
            item.add_marker(skip)
