"""A replicated server's part in its fleet (ServerOptions.standby): its role and what goes with it.

    primary:  its leadership token (transports.leadership), its log stream and the history a
              standby catches up from (transports.log_stream.StreamOut)
    standby:  its standby token and the Follower of one primary's stream (transports.standby)

`decide()` (the worker, each turn) says what the server must do about what the tokens show:
take over (the primary it follows left and no other is there), follow another primary (the one it
followed left but another is there: a new graph), or step down (a primary of lower rank is there).
The server carries it out (transports.server): it owns the core, the log and the session's other
declarations.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.transports.leadership import Leadership
from fleetloc.transports.log_stream import EventHistory, StreamOut
from fleetloc.transports.standby import Follower
from fleetloc.transports.zenoh_keys import FleetKeys


@dataclass(frozen=True)
class Decision:
    """What the server must do: "take over", "follow" `rank`, or "step down" to follow `rank`."""

    action: str
    rank: str | None = None


class Replication:
    """See the module docstring. `role` is "primary" or "standby"."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, config: tuple[GraphConfig, bool], *,
                 history_timeout_s: float = 5.0) -> None:
        self._session = session
        self._config = config  # (graph config, auto_reference) from the options: the primary's and its standbys' agree
        self._keys = keys
        self._history_timeout_s = history_timeout_s
        self.leadership = Leadership(session, keys)
        self.history = EventHistory()
        self.role = "standby"
        self.stream: StreamOut | None = None
        self.follower: Follower | None = None

    def find_primary(self, timeout_s: float) -> str | None:
        return self.leadership.find_primary(timeout_s)

    def lead(self, now_ns: int) -> StreamOut:
        """Become the primary: its token, and the stream (history kept) a standby follows."""
        self._stop_following()
        rank = self.leadership.become_primary(now_ns)
        self.role = "primary"
        self.stream = StreamOut(self._session, self._keys, rank, self.history, self._config)
        return self.stream

    def follow(self, rank: str, *, fresh: bool) -> Follower:
        """Become (or stay) a standby following the primary `rank`; `fresh`: a new graph (the history
        this server held is another primary's: start over from that primary's first record)."""
        self._stop_following()
        if self.stream is not None:
            self.stream.close()
            self.stream = None
        if fresh:
            self.history = EventHistory()
        self.leadership.become_standby()
        self.leadership.expect(rank)
        self.role = "standby"
        self.follower = Follower(self._session, self._keys, rank, self.history, self._config,
                                 timeout_s=self._history_timeout_s)
        return self.follower

    def decide(self) -> Decision | None:
        self.leadership.poll()
        leader = self.leadership.leader()
        if self.role == "primary":
            return Decision("step down", leader) if leader != self.leadership.rank else None
        followed = self.follower.rank if self.follower is not None else None
        if followed in self.leadership.others:
            return None
        return Decision("take over") if leader is None else Decision("follow", leader)

    @property
    def rank(self) -> str | None:
        return self.leadership.rank

    def _stop_following(self) -> None:
        follower, self.follower = self.follower, None
        if follower is not None:
            follower.close()

    def close(self) -> None:
        self._stop_following()
        if self.stream is not None:
            self.stream.close()
            self.stream = None
        self.leadership.close()
