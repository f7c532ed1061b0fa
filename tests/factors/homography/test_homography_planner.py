"""RRT team planner: eq. (6) holds at every configuration, one robot moves at a time, obstacles avoided."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.datasets.scenarios.homography_planner import Obstacles, PlanningError, TeamRule, plan_team

RULE = TeamRule()
A0 = (0.0, 0.35, math.radians(-17.5))
B0 = (0.0, -0.35, math.radians(17.5))


@pytest.mark.parametrize("seed", [0, 1])
def test_plan_around_obstacles_keeps_the_rule(seed):
    obstacles = Obstacles(discs=((3.0, 0.0, 0.6),), boxes=((5.0, -3.0, 5.4, -0.6),))
    plan = plan_team(A0, B0, (7.0, 1.0), obstacles, np.random.default_rng(seed), RULE, bounds=(-1, -4, 9, 4))
    centre = np.mean([plan.configs[-1][0][:2], plan.configs[-1][1][:2]], axis=0)
    assert np.linalg.norm(centre - (7.0, 1.0)) <= 0.4
    for k, (a, b) in enumerate(plan.configs):
        assert RULE.holds(a, b)
        for p in (a, b):
            assert obstacles.clear(np.asarray(p[:2]), 0.2)
        if k:
            pa, pb = plan.configs[k - 1]
            moved = [r for r, (p, q) in (("A", (pa, a)), ("B", (pb, b))) if p != q]
            assert moved == [plan.movers[k]]  # exactly one robot moves per step
            if k > 1:
                assert plan.movers[k] != plan.movers[k - 1]  # and they alternate
    assert len(plan.configs) > 10


def test_planner_refuses_a_bad_start_and_an_unreachable_goal():
    with pytest.raises(PlanningError, match="rule"):
        plan_team(A0, (0.0, -1.5, B0[2]), (5.0, 0.0), Obstacles(), np.random.default_rng(0))
    wall = Obstacles(boxes=((2.0, -10.0, 2.5, 10.0),))
    with pytest.raises(PlanningError, match="no plan"):
        plan_team(A0, B0, (5.0, 0.0), wall, np.random.default_rng(0), bounds=(-1, -3, 6, 3), max_iters=300)
