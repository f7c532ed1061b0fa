"""Acknowledgements: what the server tells a robot it has logged, and nothing else.

One ack message per (robot, boot_id), on fleetloc/<fleet>/<robot>/ack, JSON:

    {"boot_id": B, "seq": F, "ranges": [[lo, hi], ...]}

- `seq` F: every seq 0..F of that boot is in the server's write-ahead log (the contiguous floor of
  estimator.fusion.SeqWindow; -1: not seq 0 yet). A gap (a message lost on the way, or refused as
  retryable) holds the floor there until a resend fills it.
- `ranges`: seqs above F logged (accepted, or recognised as already logged: a duplicate) since the
  previous ack of that boot, as inclusive runs, ascending, at most MAX_ACK_RANGES per message (the
  rest goes in the next one). Only what was answered since the last ack, so a message stays bounded
  whatever the gaps below it.

A refused seq is in neither: the refusal itself (rejected topic) answers it, and says whether the
robot keeps it and sends it again (`retryable`) or drops it. A robot drops from its outbox exactly
the seqs an ack covers and keeps the rest (transports.client).
"""

from __future__ import annotations

from collections.abc import Iterable

#: runs of seqs per ack message (a message of 256 runs is ~6 KB)
MAX_ACK_RANGES = 256


def seq_ranges(seqs: Iterable[int]) -> list[list[int]]:
    """The distinct seqs as inclusive runs [lo, hi], ascending: [3, 1, 2, 7] -> [[1, 3], [7, 7]]."""
    out: list[list[int]] = []
    for s in sorted(set(seqs)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def ack_message(boot_id: str, floor: int, seqs: Iterable[int]) -> tuple[dict, list[int]]:
    """The ack of one boot: floor `floor`, the runs of `seqs` above it (at most MAX_ACK_RANGES), and the
    seqs that did not fit (to go in the next ack)."""
    ranges = seq_ranges(s for s in seqs if s > floor)
    rest = [s for lo, hi in ranges[MAX_ACK_RANGES:] for s in range(lo, hi + 1)]
    return {"boot_id": boot_id, "seq": floor, "ranges": ranges[:MAX_ACK_RANGES]}, rest


def parse_ack(d: dict) -> tuple[str, int, list[tuple[int, int]]]:
    """(boot_id, floor, runs) of an ack message; ValueError on one that is not an ack."""
    boot_id, floor, ranges = d.get("boot_id"), d.get("seq"), d.get("ranges", [])
    if not isinstance(boot_id, str) or not _is_int(floor) or not isinstance(ranges, list):
        raise ValueError(f"not an ack: {str(d)[:200]}")
    runs = []
    for r in ranges:
        if not (isinstance(r, list) and len(r) == 2 and _is_int(r[0]) and _is_int(r[1]) and r[0] <= r[1]):
            raise ValueError(f"not an ack run: {str(r)[:100]}")
        runs.append((r[0], r[1]))
    return boot_id, floor, runs


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


class PendingAcks:
    """The seqs logged (accepted and written, or recognised as a duplicate of a logged one) per
    (robot, boot_id) since that boot's last ack, sent at most every `every_s` [s]."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self._seqs: dict[tuple[str, str], list[int]] = {}
        self._sent_at = -1e9

    def add(self, robot: str, boot_id: str, seq: int) -> None:
        self._seqs.setdefault((robot, boot_id), []).append(seq)

    def take_due(self, now: float, floor_of, force: bool = False) -> list[tuple[str, dict]]:
        """(robot, ack message) for each boot with seqs pending, if an ack period has passed since the
        last ones (at `now`, monotonic [s]) or `force`; `floor_of(robot, boot_id)` is the boot's
        contiguous logged floor. Runs that do not fit one message stay for the next."""
        if not self._seqs or not (force or now - self._sent_at >= self.every_s):
            return []
        self._sent_at = now
        pending, self._seqs = self._seqs, {}
        out = []
        for (robot, boot_id), seqs in pending.items():
            msg, rest = ack_message(boot_id, floor_of(robot, boot_id), seqs)
            out.append((robot, msg))
            if rest:  # more runs than one message holds: the next ack
                self._seqs[(robot, boot_id)] = rest
        return out
