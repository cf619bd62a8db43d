"""Fixtures shared by test modules: one local Ray instance per test session (2 CPUs)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

RAY_CPUS = 2


@pytest.fixture(scope="session")
def ray_instance() -> Iterator[Any]:
    """A local Ray instance with 2 CPUs, started once; the test skips without the ray extra."""
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    from pipeline.executor import RAY_OBJECT_STORE_BYTES

    ray.init(
        address="local",  # a fresh instance, whatever RAY_ADDRESS says
        num_cpus=RAY_CPUS,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        object_store_memory=RAY_OBJECT_STORE_BYTES,
    )
    yield ray
    ray.shutdown()
