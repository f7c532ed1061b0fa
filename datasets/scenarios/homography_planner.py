"""RRT team planner of seed 002 section IV-B: move the two camera robots to a goal around obstacles
while every configuration keeps the localization rule (eq. (6))

    d1 <= |x_A - x_B| <= d2,    theta1 <= theta_B - theta_A <= theta2,

with B on A's right (the cameras converge, as in the hallway formation). One robot moves at a time
(the other is the fixed robot the next homography step is taken from), like the footstep planning of
a humanoid the paper compares it to.

Tree nodes are team configurations (pose A, pose B, who moved last). Extension (RRT, LaValle): sample a
point q (the goal with probability goal_bias), take the node whose team centre is nearest, move the
robot that did not move last by at most step_m toward q, then project its position radially onto the
annulus d1..d2 around the fixed robot and choose its heading inside the angle band, as near the
formation heading along the motion as the band allows. The new configuration is kept when the rule
holds, B is on A's right, both robots (discs of robot_radius_m) are clear of the obstacles and the
mover's straight segment is too. The plan ends when the team centre is within goal_tol_m of the goal.
Obstacles: discs (x, y, r) and axis-aligned boxes (x0, y0, x1, y1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Xyt = tuple[float, float, float]


@dataclass(frozen=True)
class TeamRule:
    """Eq. (6): baseline [m] and relative heading [rad] limits (defaults: the paper's 60-80 cm, 30-40 deg)."""

    d1_m: float = 0.6
    d2_m: float = 0.8
    theta1_rad: float = math.radians(30.0)
    theta2_rad: float = math.radians(40.0)

    def holds(self, a: Xyt, b: Xyt) -> bool:
        d = math.hypot(b[0] - a[0], b[1] - a[1])
        rel = math.atan2(math.sin(b[2] - a[2]), math.cos(b[2] - a[2]))
        c, s = math.cos(a[2]), math.sin(a[2])
        b_left_of_a = -s * (b[0] - a[0]) + c * (b[1] - a[1])
        eps = 1e-9
        return (self.d1_m - eps <= d <= self.d2_m + eps and self.theta1_rad - eps <= rel <= self.theta2_rad + eps
                and b_left_of_a < 0)


@dataclass(frozen=True)
class Obstacles:
    discs: tuple[tuple[float, float, float], ...] = ()
    boxes: tuple[tuple[float, float, float, float], ...] = ()

    def clear(self, p: np.ndarray, radius: float) -> bool:
        for x, y, r in self.discs:
            if math.hypot(p[0] - x, p[1] - y) < r + radius:
                return False
        for x0, y0, x1, y1 in self.boxes:
            dx = max(x0 - p[0], 0.0, p[0] - x1)
            dy = max(y0 - p[1], 0.0, p[1] - y1)
            if math.hypot(dx, dy) < radius:
                return False
        return True

    def segment_clear(self, p: np.ndarray, q: np.ndarray, radius: float, step_m: float = 0.05) -> bool:
        n = max(2, int(math.ceil(np.linalg.norm(q - p) / step_m)) + 1)
        return all(self.clear(p + f * (q - p), radius) for f in np.linspace(0.0, 1.0, n))


@dataclass(frozen=True)
class TeamPlan:
    """configs: (pose A, pose B) from start to goal; movers[k]: who moved into configs[k] (None at 0)."""

    configs: tuple[tuple[Xyt, Xyt], ...]
    movers: tuple[str | None, ...]
    tree_size: int


class PlanningError(ValueError):
    """No plan within the iteration budget (or an invalid start)."""


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def plan_team(start_a: Xyt, start_b: Xyt, goal_xy: tuple[float, float], obstacles: Obstacles,
              rng: np.random.Generator, rule: TeamRule = TeamRule(), bounds: tuple[float, float, float, float] | None = None,
              step_m: float = 0.4, goal_tol_m: float = 0.4, goal_bias: float = 0.2, robot_radius_m: float = 0.2,
              max_iters: int = 5000) -> TeamPlan:
    """RRT over team configurations (module doc). bounds: (x0, y0, x1, y1) sampling box."""
    if not rule.holds(start_a, start_b):
        raise PlanningError("the start configuration breaks the team rule (eq. (6))")
    for p in (start_a, start_b):
        if not obstacles.clear(np.asarray(p[:2]), robot_radius_m):
            raise PlanningError(f"a start pose {p} collides with an obstacle")
    if bounds is None:
        xs = [start_a[0], start_b[0], goal_xy[0]]
        ys = [start_a[1], start_b[1], goal_xy[1]]
        bounds = (min(xs) - 2.0, min(ys) - 2.0, max(xs) + 2.0, max(ys) + 2.0)
    nodes: list[tuple[Xyt, Xyt, str | None]] = [(start_a, start_b, None)]
    parent = [-1]
    centres = [np.array([(start_a[0] + start_b[0]) / 2, (start_a[1] + start_b[1]) / 2])]
    goal = np.asarray(goal_xy, dtype=float)
    theta_mid = 0.5 * (rule.theta1_rad + rule.theta2_rad)
    for _ in range(max_iters):
        q = goal if rng.random() < goal_bias else rng.uniform(bounds[:2], bounds[2:])
        i = int(np.argmin([np.linalg.norm(c - q) for c in centres]))
        a, b, last = nodes[i]
        mover = "B" if last == "A" else "A"
        m, f = (a, b) if mover == "A" else (b, a)
        pm = np.asarray(m[:2])
        d = q - pm
        dist = float(np.linalg.norm(d))
        if dist < 1e-9:
            continue
        cand = pm + d / dist * min(step_m, dist)
        pf = np.asarray(f[:2])
        r = float(np.linalg.norm(cand - pf))
        if r < 1e-9:
            continue
        cand = pf + (cand - pf) / r * min(max(r, rule.d1_m), rule.d2_m)  # onto the annulus around f
        psi = math.atan2(d[1], d[0])  # motion direction; formation headings psi -+ theta_mid / 2
        if mover == "A":
            want = psi - theta_mid / 2
            h = f[2] - min(max(_wrap(f[2] - want), rule.theta1_rad), rule.theta2_rad)
        else:
            want = psi + theta_mid / 2
            h = f[2] + min(max(_wrap(want - f[2]), rule.theta1_rad), rule.theta2_rad)
        new = (float(cand[0]), float(cand[1]), _wrap(h))
        na, nb = (new, f) if mover == "A" else (f, new)
        if not (rule.holds(na, nb) and obstacles.clear(cand, robot_radius_m)
                and obstacles.segment_clear(pm, cand, robot_radius_m)):
            continue
        nodes.append((na, nb, mover))
        parent.append(i)
        centre = np.array([(na[0] + nb[0]) / 2, (na[1] + nb[1]) / 2])
        centres.append(centre)
        if np.linalg.norm(centre - goal) <= goal_tol_m:
            chain, k = [], len(nodes) - 1
            while k >= 0:
                chain.append(k)
                k = parent[k]
            chain.reverse()
            return TeamPlan(tuple((nodes[k][0], nodes[k][1]) for k in chain), tuple(nodes[k][2] for k in chain),
                            len(nodes))
    raise PlanningError(f"no plan to {goal_xy} within {max_iters} iterations ({len(nodes)} configurations)")
