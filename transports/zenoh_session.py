"""Opening a Zenoh session from fleetloc's options (DESIGN.md section 8 lists what was measured).

Defaults: peer mode, listening on tcp/127.0.0.1:7447, multicast scouting off (a fleet names its
endpoints). `config_file` is handed to Zenoh untouched (TLS, user/password, ACL work as Zenoh
documents them); explicit mode/listen/connect options are applied on top only when given.

Zenoh's runtime threads are configured per process by the ZENOH_RUNTIME environment variable (RON,
read when the first session starts them). Unless it is set, `open_session` sets DEFAULT_RUNTIME:
one worker thread for the receive runtime instead of two. Measured on this 2-core machine with
10 client links putting 500 messages/s in all to one session (a Zenoh-only load, no fleetloc): the
receive threads' CPU fell from ~20 us to ~12 us per message (two idle workers woke each other for
every message); one thread still handles far more than a fleet sends.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass

import zenoh

from fleetloc.factors.errors import FleetlocError

log = logging.getLogger(__name__)
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: ZENOH_RUNTIME used when the environment does not set one (module docstring)
DEFAULT_RUNTIME = "(rx: (worker_threads: 1))"


class TransportError(FleetlocError):
    """A Zenoh session could not be opened or used."""


@dataclass(frozen=True)
class SessionOptions:
    """How to join the fleet's Zenoh network.

    mode:        "peer" | "router" | "client" (None: the config file's, else peer)
    listen:      endpoints to listen on, e.g. ("tcp/127.0.0.1:7447",)
    connect:     endpoints to connect to
    config_file: a Zenoh JSON5 configuration passed through untouched
    multicast:   multicast scouting (off unless asked)
    """

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False

    def config(self) -> zenoh.Config:
        if self.config_file:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises its own ZError with the parse message
                raise TransportError(f"cannot load Zenoh config {self.config_file}: {exc}") from exc
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode or "peer"))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.config_file and self.mode:
            conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return conf


def open_session(options: SessionOptions, *, retry_s: float = 0.0, interval_s: float = 0.25) -> zenoh.Session:
    """Open a session; retry for up to `retry_s` seconds (a client's open fails while its router is down).
    Sets ZENOH_RUNTIME to DEFAULT_RUNTIME first unless it is set (it acts before Zenoh's first session
    in the process; an explicit ZENOH_RUNTIME, even one set after that, is left alone)."""
    os.environ.setdefault("ZENOH_RUNTIME", DEFAULT_RUNTIME)
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(options.config())
        except TransportError:
            raise
        except Exception as exc:
            if time.monotonic() >= deadline:
                raise TransportError(f"cannot open a Zenoh session ({options}): {exc}") from exc
            log.info("Zenoh open failed (%s), retrying", exc)
            time.sleep(interval_s)


def free_tcp_endpoint() -> str:
    """A tcp/127.0.0.1:<port> endpoint on a currently free port (tests, the demo)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def on_free_port(build, tries: int = 8):
    """`build(endpoint)` on a free loopback port, retried with another port if it was taken meanwhile."""
    for attempt in range(tries):
        try:
            return build(free_tcp_endpoint())
        except TransportError as exc:
            if "Address already in use" not in str(exc) or attempt == tries - 1:
                raise
    raise AssertionError("unreachable")
