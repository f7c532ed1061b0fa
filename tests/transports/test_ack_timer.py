"""The client's ack timeout (transports.ack_timer): RFC 6298's estimator on ack delays, Karn's rule
left to the caller, doubling while acks do not come, within [floor, ceiling]."""

from __future__ import annotations

import pytest

from fleetloc.transports.ack_timer import AckTimer


def test_before_any_ack_the_timeout_is_the_floor_and_it_doubles_while_nothing_answers():
    t = AckTimer(3.0, ceiling_s=30.0)
    waits = []
    for _ in range(6):
        waits.append(t.timeout_s)
        t.fired()
    assert waits == [3.0, 6.0, 12.0, 24.0, 30.0, 30.0]


def test_fast_acks_keep_the_floor_and_one_sample_ends_the_backoff():
    t = AckTimer(3.0)
    t.fired()
    t.fired()
    assert t.timeout_s == 12.0
    for _ in range(20):
        t.sample(0.25)  # a healthy server acks within its ack period
    assert t.timeout_s == 3.0


def test_a_server_whose_acks_lag_20_s_gets_a_timeout_above_its_lag():
    """The resend storm this prevents: with a fixed 3 s timeout every observation went out about seven
    times while the server was 20 s behind."""
    t = AckTimer(3.0)
    for r in (18.0, 20.0, 22.0, 20.0, 19.0, 21.0):
        t.sample(r)
    assert 20.0 < t.timeout_s <= 30.0
    assert 18.0 < t.srtt_s < 20.0  # the smoothed delay: between the first sample and the mean


def test_rfc6298_first_sample_and_update():
    t = AckTimer(0.1, ceiling_s=100.0)
    t.sample(2.0)
    assert (t.srtt_s, t.rttvar_s, t.timeout_s) == (2.0, 1.0, 6.0)  # R, R/2, R + 4 R/2
    t.sample(4.0)
    assert t.rttvar_s == pytest.approx(0.75 * 1.0 + 0.25 * 2.0)
    assert t.srtt_s == pytest.approx(0.875 * 2.0 + 0.125 * 4.0)


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError):
        AckTimer(0.0)
    with pytest.raises(ValueError):
        AckTimer(5.0, ceiling_s=1.0)
    assert AckTimer(300.0).timeout_s == 300.0  # a client's own longer floor raises the default ceiling
