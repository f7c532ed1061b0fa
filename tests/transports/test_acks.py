"""The ack contract's pieces (transports.acks, estimator.fusion.SeqWindow): what an ack may cover is
exactly what was logged, in bounded memory and bounded messages."""

from __future__ import annotations

import pytest

from fleetloc.estimator.fusion import SeqWindow
from fleetloc.transports.acks import MAX_ACK_RANGES, ack_message, parse_ack, seq_ranges


def test_seq_window_never_counts_a_seq_that_was_not_logged_even_past_its_limit():
    w = SeqWindow(limit=8)
    logged = [s for s in range(1, 200) if s % 3]  # seq 0 never arrives, nor every third one
    for s in logged:
        w.add(s)
    assert w.floor == -1  # held at the first gap
    assert all(s not in w for s in range(200) if s not in logged)  # past the limit too
    newest_runs = seq_ranges(logged)[-8:]  # the newest `limit` runs are remembered exactly
    assert all(s in w for lo, hi in newest_runs for s in range(lo, hi + 1))
    for s in range(200):  # the gaps filled: contiguous
        w.add(s)
    assert w.floor == 199 and w.missing == 0


def test_ack_message_lists_only_runs_above_the_floor_and_bounded():
    msg, rest = ack_message("b", 4, [2, 3, 9, 7, 8, 11])
    assert msg == {"boot_id": "b", "seq": 4, "ranges": [[7, 9], [11, 11]]} and rest == []
    assert parse_ack(msg) == ("b", 4, [(7, 9), (11, 11)])
    every_other = list(range(0, 4 * MAX_ACK_RANGES, 2))
    msg, rest = ack_message("b", -1, every_other)
    assert len(msg["ranges"]) == MAX_ACK_RANGES and rest == every_other[MAX_ACK_RANGES:]
    assert seq_ranges([3, 1, 2, 7]) == [[1, 3], [7, 7]]
    assert parse_ack({"boot_id": "b", "seq": 3}) == ("b", 3, [])  # an ack without runs
    with pytest.raises(ValueError):
        parse_ack({"boot_id": "b", "seq": 1, "ranges": [[5, 2]]})
