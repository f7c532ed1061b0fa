"""transports.pacing: the server lowers its own step rate while steps are expensive, says so, and goes
back to the asked rate when they are cheap again."""

from __future__ import annotations

import pytest

from fleetloc.transports.pacing import BUSY_MAX, StepPacer


def _run(pacer: StepPacer, cost_s: float, steps: int, t: float = 0.0, wall_ns: int = 0, age_s: float = 0.05) -> float:
    for _ in range(steps):
        t = max(t, pacer.next_at(t))
        assert pacer.due(t)
        pacer.stepped(t, t + cost_s, wall_ns + int((t + cost_s) * 1e9), wall_ns + int((t + cost_s - age_s) * 1e9))
    return t


def test_cheap_steps_keep_the_asked_rate_and_say_the_data_age():
    pacer = StepPacer(25.0)
    _run(pacer, 0.005, 20)
    pace = pacer.pace()
    assert pace.step_hz == pytest.approx(25.0) and not pace.degraded
    assert pace.behind_s == pytest.approx(0.05, abs=1e-6)
    assert pace.line() == "steps 25 Hz data age 50 ms"


def test_expensive_steps_lower_the_rate_to_keep_time_for_the_intake_and_recover():
    pacer = StepPacer(25.0)
    t = _run(pacer, 0.3, 30, age_s=1.5)
    pace = pacer.pace()
    # steps take at most BUSY_MAX of the wall time: 0.3 s steps every 0.5 s
    assert pace.step_hz == pytest.approx(BUSY_MAX / 0.3, rel=1e-3) and pace.degraded
    assert pace.line().startswith("BEHIND: steps 2.0 Hz of 25 asked (step 300 ms) data age 1500 ms")
    _run(pacer, 0.002, 40, t=t + 1.0)
    assert pacer.pace().step_hz == pytest.approx(25.0) and not pacer.pace().degraded


def test_a_step_is_due_one_period_after_the_last_one_started():
    pacer = StepPacer(10.0)
    assert not pacer.due(0.0) and pacer.due(0.1)
    pacer.stepped(0.1, 0.12, 0, None)
    assert pacer.pace().behind_s is None  # nothing applied yet
    assert not pacer.due(0.19) and pacer.due(0.2)


@pytest.mark.parametrize("rate, busy", [(0.0, 0.5), (10.0, 0.0), (10.0, 1.5)])
def test_bad_settings_are_refused(rate, busy):
    with pytest.raises(ValueError, match="StepPacer"):
        StepPacer(rate, busy)
