"""Shared pytest fixtures: the Warp devices to run on ("cpu", plus "cuda" when present)."""

from __future__ import annotations

import pytest
import warp as wp

wp.config.quiet = True
wp.init()

DEVICES = ["cpu"] + (["cuda"] if wp.get_cuda_device_count() > 0 else [])
"""Devices every device-parametrised test runs on."""

HAS_CUDA = len(DEVICES) > 1
"""True when a CUDA device is present."""


@pytest.fixture(scope="session", autouse=True)
def _warp_init():
    """Initialise Warp once per session."""
    wp.init()
    yield


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Each available Warp device in turn ("cpu", "cuda")."""
    return request.param


@pytest.fixture
def devices() -> list[str]:
    """The list of available Warp devices."""
    return list(DEVICES)
