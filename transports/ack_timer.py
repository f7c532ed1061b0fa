"""How long a robot waits for an ack before it sends an observation again (RobotClient's lost-tail rule).

A fixed timeout turns an overloaded server into a resend storm: when the server's acks lag by 20 s
(a fleet past what it holds, transports.pacing), a 3 s timeout sends every observation about seven
times, and the duplicates are work for the server that is already behind. This is TCP's answer
(RFC 6298, with Karn's rule), applied to acks:

- each ack of an observation sent once gives a sample R of the ack delay [s] (an observation sent
  again gives none: which send the ack answers is unknown);
- SRTT, RTTVAR: first R, R/2; then RTTVAR <- 3/4 RTTVAR + 1/4 |SRTT - R|, SRTT <- 7/8 SRTT + 1/8 R;
- timeout = clamp(SRTT + 4 RTTVAR, floor, ceiling), the floor the client's ack_timeout_s;
- each timeout that fires doubles it (up to the ceiling) until the next sample.

Gaps an ack shows and retryable refusals are explicit signals and are not governed by this timer.
"""

from __future__ import annotations

#: the longest wait for an ack [s]: a server that answers nothing for this long gets the outbox again
#: this often (and in full whenever its liveliness token reappears)
CEILING_S = 30.0


class AckTimer:
    """The ack timeout [s] of one client, from the delays of its acks (module docstring)."""

    def __init__(self, floor_s: float, ceiling_s: float | None = None) -> None:
        """ceiling_s: default CEILING_S, or floor_s when a client asked for a longer floor."""
        ceiling_s = max(CEILING_S, floor_s) if ceiling_s is None else ceiling_s
        if not 0 < floor_s <= ceiling_s:
            raise ValueError(f"need 0 < floor_s <= ceiling_s, got {floor_s}, {ceiling_s}")
        self.floor_s = floor_s
        self.ceiling_s = ceiling_s
        self.srtt_s: float | None = None
        self.rttvar_s = 0.0
        self._backoff = 1.0

    @property
    def timeout_s(self) -> float:
        """The current timeout: SRTT + 4 RTTVAR (the floor before any sample), times the backoff,
        within [floor_s, ceiling_s]."""
        base = self.floor_s if self.srtt_s is None else self.srtt_s + 4.0 * self.rttvar_s
        return min(max(base * self._backoff, self.floor_s), self.ceiling_s)

    def sample(self, delay_s: float) -> None:
        """An ack came `delay_s` after the only send of what it covers: update SRTT, RTTVAR, end any backoff."""
        r = max(0.0, float(delay_s))
        if self.srtt_s is None:
            self.srtt_s, self.rttvar_s = r, r / 2.0
        else:
            self.rttvar_s = 0.75 * self.rttvar_s + 0.25 * abs(self.srtt_s - r)
            self.srtt_s = 0.875 * self.srtt_s + 0.125 * r
        self._backoff = 1.0

    def fired(self) -> None:
        """The timeout passed with no ack: wait twice as long next time (until a sample)."""
        if self.timeout_s < self.ceiling_s:
            self._backoff *= 2.0
