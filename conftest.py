"""Shared test configuration: hypothesis profiles and the `cuda` marker."""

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
    """``variant(op, name)`` names the kernel variant ``op`` runs for the test (csrc/variants.h,
    through the private ``_C._set_variant``); every op named goes back to its choice after."""
    from unpwc_svdlo import _C
    saved = {}

    def use(op: str, name: str) -> None:
        saved.setdefault(op, _C._variant(op))
        _C._set_variant(op, name)
    yield use
    for op, name in saved.items():
        _C._set_variant(op, name)


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="needs a CUDA GPU and a build with CUDA kernels")
    for item in items:
        if "cuda" in item.keywords and not HAS_CUDA:
            item.add_marker(skip)
