"""A small request/response helper over a Zenoh queryable (bytes in, bytes out).

Server side: `Responder(session, key_expr, handler)` declares a queryable on `key_expr`; every query's
payload (b"" when the query carries none) is passed to `handler(bytes) -> bytes` and the result is
sent back as the one reply. If the handler raises, the querier gets an error reply holding
"<ExceptionType>: <message>" (Zenoh swallows exceptions raised inside its callbacks, so they are
caught here, counted in `Responder.errors` and logged). Zenoh may run callbacks concurrently: a handler
that touches shared state must lock it. `close()` undeclares the queryable (idempotent; also a context
manager).

Client side: `request(session, key_expr, payload, timeout_s=...)` sends one query and returns the
first successful reply's payload. It never guesses, it raises a `RpcError` subclass instead:
- `NoResponder`: the query completed with no reply before the timeout (nobody serves `key_expr`);
- `RpcTimeout`: no reply within `timeout_s` (a responder may exist but is slow or unreachable);
- `RemoteError`: the responder's handler failed (its error text is in the message).
Application-level negative answers ("not found") belong in the reply payload, not in errors.
A queryable declared a moment ago may not yet be known to a remote querier's routing (measured: a
query sent within ~1 ms of the declaration can see no responder): treat `NoResponder` right after
start-up as "retry", as a client does when its router is down.

Zenoh details (eclipse-zenoh 1.10): `Session.get(key, payload=..., timeout=s)` returns a handler that
iterates the replies and ends when every matching queryable has finished or the timeout passed;
`Query.reply(key, payload)` answers on the queryable's own key expression (a query's key may hold
globs); a reply is `Reply.ok` (a Sample) or `Reply.err` (a ReplyError). The query target is
BEST_MATCHING: one complete queryable answers.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from fleetloc.factors.errors import FleetlocError

log = logging.getLogger(__name__)


class RpcError(FleetlocError):
    """A request/response exchange failed (see the subclasses). `status` names the failure in one
    word, for callers that turn it into an explicit answer (e.g. factors.dmls.handshake)."""

    status = "error"


class NoResponder(RpcError):
    """No queryable answered the key expression."""

    status = "no_responder"


class RpcTimeout(RpcError):
    """No reply arrived within the timeout."""

    status = "timeout"


class RemoteError(RpcError):
    """The responder's handler raised; the message holds its error text."""

    status = "error"


Handler = Callable[[bytes], bytes]


class Responder:
    """Serve `handler` on `key_expr` until `close()` (module docstring)."""

    def __init__(self, session: zenoh.Session, key_expr: str, handler: Handler) -> None:
        self.key_expr = key_expr
        self._handler = handler
        self._lock = threading.Lock()
        self.served = 0
        self.errors = 0
        self.last_error: str | None = None
        self._queryable = session.declare_queryable(key_expr, self._on_query, complete=True)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            answer = self._handler(payload)
            if not isinstance(answer, (bytes, bytearray)):
                raise TypeError(f"handler returned {type(answer).__name__}, expected bytes")
            query.reply(self.key_expr, bytes(answer))
            with self._lock:
                self.served += 1
        except Exception as exc:  # noqa: BLE001 - Zenoh would swallow it; the querier gets it instead
            text = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self.errors += 1
                self.last_error = text
            log.warning("rpc handler on %s failed: %s", self.key_expr, text)
            try:
                query.reply_err(text.encode())
            except Exception as exc2:  # noqa: BLE001
                log.warning("rpc error reply on %s failed: %s", self.key_expr, exc2)

    def close(self) -> None:
        q, self._queryable = self._queryable, None
        if q is not None:
            q.undeclare()

    def __enter__(self) -> "Responder":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


def request(session: zenoh.Session, key_expr: str, payload: bytes, *, timeout_s: float) -> bytes:
    """Send `payload` to the responder on `key_expr`; its reply payload, or a `RpcError` (module docstring)."""
    if not (timeout_s > 0):
        raise ValueError(f"timeout_s={timeout_s!r}: must be > 0")
    t0 = time.monotonic()
    replies = session.get(key_expr, payload=payload, timeout=timeout_s)
    error: str | None = None
    for reply in replies:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        if reply.err is not None and error is None:
            error = reply.err.payload.to_bytes().decode(errors="replace")
    elapsed = time.monotonic() - t0
    # on timeout Zenoh itself ends the query with an error reply "Timeout"; a handler's error
    # (always "<Type>: <message>", see Responder) arrives before that
    if elapsed >= 0.9 * timeout_s and error in (None, "Timeout"):
        raise RpcTimeout(f"{key_expr}: no reply within {timeout_s:.3g} s")
    if error is not None:
        raise RemoteError(f"{key_expr}: responder failed: {error}")
    raise NoResponder(f"{key_expr}: no responder answered (after {elapsed:.3g} s)")
