"""Fixtures shared across the test folders."""

from __future__ import annotations

import pytest

from fleetloc.transports.zenoh_session import SessionOptions, on_free_port, open_session


def _peer(listen: str, connect: str | None = None):
    """A Zenoh peer listening on its own 127.0.0.1 port (multicast scouting off: SessionOptions' default)."""
    return open_session(SessionOptions(mode="peer", listen=(listen,), connect=(connect,) if connect else ()))


@pytest.fixture
def peers():
    """Two real Zenoh peers on loopback, the second connected to the first: (first, second)."""
    first = on_free_port(lambda ep: (_peer(ep), ep))
    second = on_free_port(lambda ep: _peer(ep, connect=first[1]))
    yield first[0], second
    second.close()
    first[0].close()
