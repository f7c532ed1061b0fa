"""RobotBudget on its own: the token buckets' bounds, fairness between robots, rate-limited notices,
bounded memory under many ids, and defaults that admit the heaviest replays the project runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.factors import codec
from fleetloc.tools.sources import load_source
from fleetloc.transports.budget import (DEFAULT_BURST_S, DEFAULT_FLEET_RATE_HZ, DEFAULT_MIN_RATE_HZ, RobotBudget,
                                       water_level)


def offer(budget: RobotBudget, robot: str, times, nbytes: int = 300) -> int:
    """How many samples of `robot` sent at `times` [s] are admitted."""
    return sum(budget.take(robot, nbytes, t) for t in times)


def test_a_flooder_gets_its_burst_plus_its_rate_and_no_more():
    b = RobotBudget(rate_hz=100.0, bytes_per_s=math.inf, burst_s=2.0)
    times = np.arange(0, 10.0, 1e-4)  # 10 s at 10 kHz: 100x the rate
    got = offer(b, "f", times)
    # a new robot starts with share_every_s of its rate (+1), then gets the rate: refused samples take
    # nothing, so exactly that many get through
    assert 100 * 10 <= got <= 100 * 0.1 + 1 + 100 * 10
    assert b.refused == len(times) - got


def test_bytes_budget_bounds_large_payloads_but_any_valid_message_passes():
    b = RobotBudget(rate_hz=math.inf, bytes_per_s=10_000.0, burst_s=1.0, max_bytes=64 * 1024)
    assert b.take("r", 64 * 1024, 0.0)  # the bucket holds at least one largest message
    assert not b.take("r", 64 * 1024, 0.1)
    got = offer(b, "r", np.arange(0.2, 60.0, 0.01), nbytes=1000)  # 100 kB/s offered for ~60 s
    assert got * 1000 <= 10_000 * 60 + 64 * 1024 - 64 * 1024 + 1000
    assert got >= 10 * 59  # and it does get its 10 kB/s


def test_other_robots_are_unaffected_by_a_flooder():
    b = RobotBudget(rate_hz=50.0, bytes_per_s=1e5, burst_s=1.0)
    normal = 0
    for i, t in enumerate(np.arange(0, 5.0, 1e-4)):
        b.take("flooder", 300, t)
        if i % 500 == 0:  # 20 Hz
            normal += b.take("normal", 300, t)
    assert normal == 100  # every one of the 20 Hz robot's samples


def test_water_level_meets_small_demands_and_splits_the_rest_equally():
    assert water_level([25.0] * 20 + [5000.0] * 10, 3000.0) == pytest.approx(250.0)  # (3000 - 500) / 10
    assert water_level([10.0, 20.0], 100.0) == math.inf  # it all fits: nobody limited
    assert water_level([10.0, 50.0, 80.0], 100.0) == pytest.approx(45.0)  # 10 + 45 + 45
    assert water_level([], 100.0) == math.inf


def test_a_fleet_share_holds_flooders_to_the_rest_and_never_limits_a_normal_robot():
    b = RobotBudget(rate_hz=1000.0, bytes_per_s=math.inf, burst_s=0.5, fleet_rate_hz=300.0, share_every_s=0.25,
                    min_rate_hz=1.0)  # the share's maths alone (the floor: the next test)
    normal = {f"n{i}": 0 for i in range(10)}
    flooded = {f"f{i}": 0 for i in range(4)}
    for k, t in enumerate(np.arange(0, 20.0, 1e-4)):  # 4 flooders at 2.5 kHz each, 10 robots at 20 Hz
        f = f"f{k % 4}"
        flooded[f] += b.take(f, 300, t)
        if k % 500 == 0:
            for r in normal:
                normal[r] += b.take(r, 300, t)
    assert all(n == 400 for n in normal.values())  # every one of their samples
    assert b.level == pytest.approx((300 - 10 * 20) / 4, rel=0.05)  # 25 obs/s each
    # each flooder: its first burst at the full rate, then the share
    assert all(n <= 1000 * 0.5 + 0.5 * 1000 + 25 * 20 * 1.1 for n in flooded.values())
    assert sum(flooded.values()) / 20 < 300


def test_a_fleet_of_100_real_robots_above_the_fleet_share_is_never_cut_and_flooders_still_are():
    """100 robots at 20 Hz odometry + 5 Hz measurements (2,500 obs/s, twice the default fleet share):
    each asks less than DEFAULT_MIN_RATE_HZ, so none is cut; a flooder beside them is held to it."""
    b = RobotBudget()  # the server's defaults
    robots = [f"r{i}" for i in range(100)]
    admitted = {r: 0 for r in robots}
    flooded = 0
    for k, t in enumerate(np.arange(0, 10.0, 1e-3)):  # 1 kHz ticks
        flooded += b.take("flooder", 300, t)
        if k % 40 == 0:  # 25 Hz per robot, spread over the period
            for r in robots:
                admitted[r] += b.take(r, 300, t + 1e-6 * int(r[1:]))
    assert b.fleet_rate_hz == DEFAULT_FLEET_RATE_HZ < 100 * 25
    assert all(n == 250 for n in admitted.values()), min(admitted.values())  # every sample
    assert flooded < 10 * DEFAULT_MIN_RATE_HZ + 1000  # its first burst, then the floor (the share is below it)


def test_a_refused_robot_recovers_after_one_token_period():
    b = RobotBudget(rate_hz=10.0, bytes_per_s=math.inf, burst_s=1.0)
    offer(b, "r", np.linspace(0, 0.5, 1000))
    assert not b.take("r", 1, 0.5)
    assert b.take("r", 1, 0.5 + 0.1 + 1e-9)  # 1 / rate later: one token


def test_notices_are_at_most_one_per_period_per_robot_and_count_every_refusal():
    b = RobotBudget(rate_hz=10.0, bytes_per_s=math.inf, burst_s=1.0, notice_every_s=0.2)
    notices, refused = [], 0
    for t in np.arange(0, 3.0, 1e-3):
        refused += not b.take("a", 1, t)
        refused += not b.take("b", 1, t)
        notices += [(t, *n) for n in b.notices(t)]
    notices += [(3.5, *n) for n in b.notices(3.5)]  # the rest, once their period is over
    assert sum(n[2] for n in notices) == refused == b.refused > 0
    for robot in "ab":
        at = [n[0] for n in notices if n[1] == robot]
        assert len(at) <= 3.5 / 0.2 + 1 and min(np.diff(at)) >= 0.2 - 1e-9
    assert b.notices(10.0) == []  # nothing owed any more


def test_memory_stays_bounded_under_many_ids_and_an_active_flooder_keeps_its_empty_bucket():
    b = RobotBudget(rate_hz=10.0, bytes_per_s=math.inf, burst_s=1.0, max_robots=1000)
    t = 0.0
    flooder_got = 0
    for i in range(100_000):
        t += 1e-4
        b.take(f"id{i}", 100, t)
        flooder_got += b.take("flooder", 100, t)
        assert len(b) <= 1000
    # 10 s: its burst (10) plus 10 s x 10 Hz, never a fresh burst from being forgotten
    assert flooder_got <= 10 + 10 * 10 + 1


def test_a_forgotten_idle_robot_starts_again_as_a_new_one():
    b = RobotBudget(rate_hz=5.0, bytes_per_s=math.inf, burst_s=1.0, max_robots=4)
    fresh = RobotBudget(rate_hz=5.0, bytes_per_s=math.inf, burst_s=1.0)
    offer(b, "r", [0.0] * 10)
    for i in range(10):  # r is pushed out while idle
        b.take(f"other{i}", 1, 5.0)
    times = np.linspace(10.0, 12.0, 50)
    assert offer(b, "r", times) == offer(fresh, "r", times)


@pytest.mark.parametrize("bad", [dict(rate_hz=0), dict(bytes_per_s=-1.0), dict(burst_s=math.nan), dict(max_robots=1)])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        RobotBudget(**bad)


@pytest.mark.parametrize("source", ["sample:mrclam6", "sample:tiers"])
def test_defaults_admit_the_heaviest_replays_at_speed_10(source):
    """Why the defaults are what they are: replaying MRCLAM or TIERS at --speed 10 through one budget
    (each robot's observations at their stamps / 10, each its encoded size; the fleet share on) is
    never refused."""
    data = load_source(source, "relative", warn=False)
    b = RobotBudget()
    t0 = data.observations[0].stamp_ns
    n = 0
    for obs in data.observations:
        assert b.take(obs.robot, len(codec.encode(obs)), (obs.stamp_ns - t0) * 1e-9 / 10.0), (source, obs)
        n += 1
    assert n > 1000 and b.refused == 0
    assert DEFAULT_BURST_S <= 5.0 and math.isfinite(b.fleet_rate_hz)  # a flooder's head start stays small


@pytest.mark.parametrize("field", ["robot_rate_hz", "robot_bytes_per_s", "fleet_rate_hz"])
def test_server_options_refuse_a_bad_budget_and_inf_turns_it_off(field):
    from fleetloc.factors.errors import ValidationError
    from fleetloc.transports.server import ServerOptions, robot_budgets

    for bad in (0, -1.0, math.nan, True):
        with pytest.raises(ValidationError, match=field):
            ServerOptions(**{field: bad})
    assert robot_budgets(ServerOptions(robot_rate_hz=math.inf, robot_bytes_per_s=math.inf,
                                       fleet_rate_hz=math.inf)) == {}
    budgets = robot_budgets(ServerOptions(**{field: 123.0}))
    assert set(budgets) == {"obs", "truth"} and budgets["obs"].notice_every_s == ServerOptions().ack_every_s
