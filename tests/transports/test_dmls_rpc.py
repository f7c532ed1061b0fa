"""transports.rpc over two real Zenoh peers on 127.0.0.1 (distinct ports, multicast scouting off)."""

from __future__ import annotations

import threading
import time

import pytest

from fleetloc.transports.rpc import NoResponder, RemoteError, Responder, RpcTimeout, request


def _wait_served(session, key, timeout_s=10.0):
    """Retry until the remote queryable is routed (declarations take a moment to propagate)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return request(session, key, b"ping", timeout_s=0.5)
        except NoResponder:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


def test_request_reply_error_and_close(peers):
    a, b = peers
    calls = []

    def handler(p: bytes) -> bytes:
        calls.append(p)
        if p == b"boom":
            raise ValueError("cannot do boom")
        return p[::-1]

    resp = Responder(a, "fleetloc/test/pawn/echo", handler)
    _wait_served(b, "fleetloc/test/pawn/echo")
    assert request(b, "fleetloc/test/pawn/echo", b"hello", timeout_s=1.0) == b"olleh"
    with pytest.raises(RemoteError, match="ValueError: cannot do boom"):
        request(b, "fleetloc/test/pawn/echo", b"boom", timeout_s=1.0)
    assert resp.errors == 1 and resp.served >= 2
    resp.close()
    resp.close()  # idempotent
    time.sleep(0.2)
    t0 = time.monotonic()
    with pytest.raises(NoResponder):
        request(b, "fleetloc/test/pawn/echo", b"x", timeout_s=5.0)
    assert time.monotonic() - t0 < 2.5  # no responder is known at once, not after the timeout
    assert b"hello" in calls


def test_timeout_is_explicit(peers):
    a, b = peers
    release = threading.Event()

    def slow(p: bytes) -> bytes:
        if p != b"ping":
            release.wait(2.0)
        return b"late"

    with Responder(a, "fleetloc/test/pawn/slow", slow):
        _wait_served(b, "fleetloc/test/pawn/slow")
        t0 = time.monotonic()
        with pytest.raises(RpcTimeout):
            request(b, "fleetloc/test/pawn/slow", b"x", timeout_s=0.3)
        assert 0.25 < time.monotonic() - t0 < 3.0
        release.set()
    with pytest.raises(ValueError):
        request(b, "fleetloc/test/pawn/slow", b"x", timeout_s=0.0)
