"""Fixtures every test folder shares: a free loopback endpoint and a Zenoh router on it."""

from __future__ import annotations

import pytest

from common.wire import bus


@pytest.fixture
def endpoint() -> str:
    return bus.free_tcp_endpoint()


@pytest.fixture
def router(endpoint):
    """This test's Zenoh router on a free loopback port; services connect to it as clients."""
    with bus.open_session(mode="router", listen=[endpoint]) as session:
        yield session
