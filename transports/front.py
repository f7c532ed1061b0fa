"""What only a fleet's primary server declares on Zenoh: its snapshot queryable and its token.

    fleetloc/<fleet>/estimate/**     answered from the latest published estimates (Publisher.latest):
                                     `.../all` (or `*`, `**`) every robot's, `.../<robot>` one robot's
    fleetloc/<fleet>/server/alive    the server's liveliness token: robots resend what is not
                                     acknowledged whenever it appears (transports.client)

A standby declares neither; it opens its front when it takes over, a primary that steps down closes
it (the token first: robots see the server leave).
"""

from __future__ import annotations

import json

import zenoh

from fleetloc.transports.publisher import Publisher
from fleetloc.transports.zenoh_keys import FleetKeys


class PrimaryFront:
    """The snapshot queryable and the server token of one primary (see the module docstring)."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, publisher: Publisher, counts) -> None:
        self._keys = keys
        self._publisher = publisher
        self._counts = counts  # ServerStats.counts: callback_errors
        self._queryable = session.declare_queryable(keys.snapshot, self._on_query)
        self._token = session.liveliness().declare_token(keys.server_alive)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            wanted = str(query.key_expr).rsplit("/", 1)[-1]
            latest = self._publisher.latest
            items = [e.to_dict() for r, e in sorted(latest.items()) if wanted in ("all", "**", "*", r)]
            query.reply(self._keys.snapshot_of(None if wanted in ("**", "*") else wanted),
                        json.dumps({"fleet": self._keys.fleet, "estimates": items}))
        except Exception:  # noqa: BLE001 - Zenoh swallows callback errors: counted instead
            self._counts["callback_errors"] += 1

    def close(self) -> None:
        for e in (self._token, self._queryable):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
