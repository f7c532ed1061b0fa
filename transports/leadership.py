"""Which of a fleet's replicated servers is the primary, decided with Zenoh liveliness alone.

Each replicated server (`fleetloc serve --standby`) declares one liveliness token:

    fleetloc/<fleet>/server/primary/<rank>   while it is the primary
    fleetloc/<fleet>/server/standby/<zid>    while it is a standby

rank = "<ns since the epoch when it became primary, 19 digits>-<its Zenoh session id>": ranks sort
as earlier start first, then lower zid, so any two servers that see each other's tokens agree on
which one stays primary (the lowest rank) without talking. A token vanishes when its server undeclares
it, when its session closes, or when Zenoh loses the link to it (a process killed: at once, the
kernel closes its sockets; a host that goes silent: after the Zenoh lease, 10 s by default).

A standby watches the primary tokens (a liveliness subscriber, history on) and takes over when none
is left; a primary that sees a lower rank than its own steps down. No cluster layer of our own:
the tokens are the membership, their disappearance the failure detector.
"""

from __future__ import annotations

import time

import zenoh

from fleetloc.transports.zenoh_keys import FleetKeys


def rank_of(key: str) -> str:
    """The <rank> chunk of a primary token's key."""
    return str(key).rsplit("/", 1)[-1]


class Leadership:
    """This server's token and what it sees of the others' (see the module docstring). The worker
    thread calls `poll` each turn; Zenoh fills the channel."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys) -> None:
        self._session = session
        self._keys = keys
        self.zid = str(session.info.zid())
        #: this server's rank while it is the primary, else None
        self.rank: str | None = None
        self._token = None
        #: the other primaries' ranks present (from the liveliness subscriber)
        self.others: set[str] = set()
        self._reported: set[str] = set()  # ranks the subscriber told of (appeared, and maybe vanished)
        self._watch = session.liveliness().declare_subscriber(keys.primary(), zenoh.handlers.FifoChannel(1024),
                                                              history=True)

    def find_primary(self, timeout_s: float) -> str | None:
        """The lowest rank of the primaries present, asked again (a liveliness query) until one answers
        or `timeout_s` [s] passed (None: there is none). Asked again because a session that has just
        connected may not know its router's tokens yet: its first query can come back empty at once."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            ranks = set(self.others) | {rank_of(r.ok.key_expr) for r in self._session.liveliness().get(
                self._keys.primary(), timeout=max(0.05, deadline - time.monotonic())) if r.ok is not None}
            ranks.discard(self.rank)
            if ranks or time.monotonic() >= deadline:
                return min(ranks) if ranks else None
            time.sleep(0.05)

    def become_primary(self, now_ns: int) -> str:
        self._undeclare()
        self.rank = f"{now_ns:019d}-{self.zid}"
        self._token = self._session.liveliness().declare_token(self._keys.primary(self.rank))
        return self.rank

    def become_standby(self) -> None:
        self._undeclare()
        self.rank = None
        self._token = self._session.liveliness().declare_token(self._keys.standby(self.zid))

    def poll(self) -> None:
        """Take in the primary tokens that appeared or vanished since the last call."""
        while (sample := self._watch.try_recv()) is not None:
            rank = rank_of(sample.key_expr)
            if rank == self.rank:
                continue
            self._reported.add(rank)
            if sample.kind == zenoh.SampleKind.PUT:
                self.others.add(rank)
            else:
                self.others.discard(rank)

    def expect(self, rank: str) -> None:
        """`rank` was found present (find_primary): count it among the others until the subscriber
        tells of it (its token may reach the subscriber later than the query's answer)."""
        self.poll()
        if rank not in self._reported:
            self.others.add(rank)

    def leader(self) -> str | None:
        """The rank that stays primary among those seen (this one's included), None: no primary."""
        ranks = self.others | ({self.rank} if self.rank else set())
        return min(ranks) if ranks else None

    def _undeclare(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass

    def close(self) -> None:
        self._undeclare()
        try:
            self._watch.undeclare()
        except Exception:  # noqa: BLE001
            pass
