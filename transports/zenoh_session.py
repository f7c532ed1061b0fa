"""Opening a Zenoh session from fleetloc's options (docs/architecture.md §8 lists what was measured).

Defaults: peer mode, multicast scouting off (a fleet names its endpoints), no endpoints; each command
states its own (tools.serve.add_session_args): `fleetloc serve` is a peer listening on DEFAULT_ENDPOINT,
`fleetloc simulate` a client connecting to it. `config_file` is handed to Zenoh untouched (TLS,
user/password, ACL work as Zenoh documents them); explicit mode/listen/connect options are applied on
top only when given.

Zenoh's runtime threads are configured per process by the ZENOH_RUNTIME environment variable (RON,
read when the first session starts them). Unless it is set, `open_session` sets DEFAULT_RUNTIME:
one worker thread for the receive runtime instead of two. Measured on this 2-core machine with
10 client links putting 500 messages/s in all to one session (a Zenoh-only load, no fleetloc): the
receive threads' CPU fell from ~20 us to ~12 us per message (two idle workers woke each other for
every message); one thread still handles far more than a fleet sends.

Errors: a session that cannot be opened raises TransportError with a one-line message for a person
(`no fleetloc server at tcp/127.0.0.1:7447 ...`, `cannot listen on ...: address in use`); Zenoh's
own text (with its Rust source paths) is kept as `TransportError.detail` and logged at DEBUG
(`fleetloc -v serve` prints it too). A config file with `${...}` placeholders left is refused before
Zenoh sees it (zenoh_config.fill_placeholders).
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from fleetloc.factors.errors import FleetlocError, one_line

log = logging.getLogger(__name__)
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: ZENOH_RUNTIME used when the environment does not set one (module docstring)
DEFAULT_RUNTIME = "(rx: (worker_threads: 1))"


class TransportError(FleetlocError):
    """A Zenoh session could not be opened or used.

    reason: a short tag for code that reacts to the cause ("no_peer", "address_in_use",
            "bad_endpoint", "config", ...; "" when not classified)
    detail: Zenoh's own message (with its Rust source locations), for logs and bug reports
    """

    def __init__(self, message: str, *, reason: str = "", detail: str = "") -> None:
        super().__init__(message)
        self.reason = reason
        self.detail = detail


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
        """The zenoh.Config; raises TransportError (one line, reason "config" or "bad_endpoint")."""
        if self.config_file:
            from fleetloc.transports.zenoh_config import ZenohConfigError, load_config

            try:  # untouched unless it still holds ${...} placeholders (an unrendered template)
                conf = load_config(self.config_file)
            except ZenohConfigError as exc:
                raise TransportError(_strip_zenoh(str(exc)), reason="config", detail=str(exc)) from exc
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode or "peer"))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        try:
            if self.config_file and self.mode:
                conf.insert_json5("mode", json.dumps(self.mode))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        except Exception as exc:  # zenoh's ZError: e.g. an endpoint not of the form <protocol>/<address>
            raise _explain(self, exc) from exc
        return conf

    @property
    def endpoints(self) -> str:
        """The endpoints this session listens on and connects to, for messages."""
        parts = [*self.listen, *(f"-> {e}" for e in self.connect)]
        return " ".join(parts) or (f"(from {self.config_file})" if self.config_file else "(none)")


def open_session(options: SessionOptions, *, retry_s: float = 0.0, interval_s: float = 0.25,
                 on_wait: Callable[[str], None] | None = None) -> zenoh.Session:
    """Open a session; raises TransportError with a one-line message (see the module docstring).

    A client whose router (or fleetloc server) is not up yet is retried for up to `retry_s` seconds;
    `on_wait(message)` is called once when that waiting starts. Other failures (a bad endpoint, a
    port in use, a bad config) are raised at once. Sets ZENOH_RUNTIME to DEFAULT_RUNTIME first unless
    it is set (it acts before Zenoh's first session in the process; an explicit ZENOH_RUNTIME, even
    one set after that, is left alone)."""
    os.environ.setdefault("ZENOH_RUNTIME", DEFAULT_RUNTIME)
    deadline = time.monotonic() + retry_s
    waiting = False
    while True:
        config = options.config()
        try:
            return zenoh.open(config)
        except Exception as exc:  # zenoh's ZError
            err = _explain(options, exc, waited_s=retry_s if waiting else 0.0)
            if err.reason != "no_peer" or time.monotonic() >= deadline:
                log.debug("zenoh: %s", err.detail)
                raise err from exc
            if not waiting:
                waiting = True
                if on_wait is not None:
                    on_wait(_explain(options, exc, waiting_s=retry_s).args[0])
            log.info("Zenoh open failed (%s), retrying", err.detail)
            time.sleep(min(interval_s, max(0.0, deadline - time.monotonic())))


def stderr_notice(message: str) -> None:
    """An `on_wait` for command-line tools: the message as one `fleetloc: ...` line on stderr."""
    print(f"fleetloc: {message}", file=sys.stderr, flush=True)


_RUST_AT = re.compile(r"\s+at /\S+?\.rs:\d+\.?")
_JSON5_ERR = re.compile(r'Json5Err\(Message \{ msg: "(.*?)", location: .*?\}\)\s*$', re.DOTALL)


def _strip_zenoh(text: str) -> str:
    """Zenoh's message without its Rust source locations and debug wrappers, on one line."""
    text = _RUST_AT.sub("", text)
    m = _JSON5_ERR.search(text)
    if m:
        text = text[:m.start()] + m.group(1)
    text = re.sub(r"Single\(([^)]*)\)", r"\1", text)
    return one_line(text).rstrip(".!") or "unknown Zenoh error"


def _explain(options: SessionOptions, exc: BaseException, *, waited_s: float = 0.0,
             waiting_s: float = 0.0) -> TransportError:
    """A TransportError with a one-line message for a person from Zenoh's error while opening a
    session with `options`; Zenoh's text is its `detail`. For "nothing answers at the endpoint":
    `waited_s` says how long it was retried, `waiting_s` words it as the notice that retrying starts."""
    raw = str(exc)
    text = _strip_zenoh(raw)
    if m := re.search(r"Unable to connect to any of \[(.*?)\]", raw):
        eps = ", ".join(re.findall(r"Single\(([^)]*)\)", m.group(1))) or m.group(1)
        # a config file names the fleet's router (deploy/secure), the plain options a fleetloc server
        what, hint = (("Zenoh router", "start it first, see deploy/secure/README.md") if options.config_file
                      else ("fleetloc server", "start one with `fleetloc serve`"))
        if waiting_s:
            message = f"waiting up to {waiting_s:g} s for a {what} at {eps} ({hint})"
        else:
            message = f"no {what} at {eps}{f' after {waited_s:g} s' if waited_s else ''} ({hint})"
        return TransportError(message, reason="no_peer", detail=raw)
    if m := re.search(r"bound to (\S+?): ?\[.*?(Address already in use|Cannot assign requested address|"
                      r"Permission denied)", raw):
        why = {"Address already in use": "address in use (another fleetloc serve or Zenoh router there?)",
               "Cannot assign requested address": "not an address of this machine",
               "Permission denied": "permission denied"}[m.group(2)]
        reason = "address_in_use" if m.group(2) == "Address already in use" else "cannot_listen"
        return TransportError(f"cannot listen on {m.group(1)}: {why}", reason=reason, detail=raw)
    if m := re.search(r"Endpoints must be of the form [^:]*: (.*?) at /", raw):
        return TransportError(f"invalid Zenoh endpoint {m.group(1)!r}: expected <protocol>/<address>, "
                              f"e.g. {DEFAULT_ENDPOINT}", reason="bad_endpoint", detail=raw)
    if "invalid port value" in raw or "failed to lookup address information" in raw:
        what = "invalid port" if "invalid port value" in raw else "unknown host"
        return TransportError(f"invalid Zenoh endpoint in {options.endpoints}: {what}", reason="bad_endpoint",
                              detail=raw)
    where = f" {options.config_file}" if options.config_file else ""
    return TransportError(f"cannot open a Zenoh session{where} ({options.endpoints}): {text}", detail=raw)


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
            if exc.reason != "address_in_use" or attempt == tries - 1:
                raise
    raise AssertionError("unreachable")
