"""Fixtures of the tests over Zenoh: a router on its own port per test, a tool session, a robot name."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

import services  # noqa: F401  (before numpy: one BLAS thread per process)
from shared.bus import open_session
from shared.pipeline.config import BusConfig
from tests.helpers import free_port, unique_robot


@pytest.fixture
def robot() -> str:
    return unique_robot()


@pytest.fixture
def bus() -> Iterator[BusConfig]:
    """A router on its own free port; the yielded config is a client of it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusConfig(router_listen=[endpoint]), "router"):
        yield BusConfig(connect=[endpoint], connect_timeout_s=5.0)


@pytest.fixture
def tool(bus: BusConfig) -> Iterator[zenoh.Session]:
    with open_session(bus, "tool") as session:
        yield session
