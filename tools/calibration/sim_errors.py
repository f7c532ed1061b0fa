"""Simulated teams with known calibration errors (datasets.sim_team draws the motion and the white
noise; this module miscalibrates what the robots report), their calibration problems, and the
recovery study: are the recovered parameters within 2 standard errors of the truth?

The errors follow the calibration model (calibration.odometry_model, solver): a robot whose true
twist is (v, v_y, w) reports (v / f, v_y / f, (w - b) / g), so that the calibrated twist
(f u_x, f u_y, g u_w + b) is the truth plus the simulator's noise; an observer's camera reads its
bearing c0 high and its range `range_bias` long. The draws (`draw_errors`): f in 1 +- FORWARD_SPAN,
g in 1 +- TURN_SPAN, b in +-TURN_BIAS_SPAN rad/s, c0 in +-BEARING_BIAS_SPAN rad, range bias in
+-RANGE_BIAS_SPAN m, uniform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetloc.tools.calibration.engine import calibrate_problem
from fleetloc.tools.calibration.observations import observations_problem
from fleetloc.tools.calibration.problem import Problem
from fleetloc.datasets.sim_team import SimNoise, simulate_team
from fleetloc.factors import Odometry, RangeBearing

FORWARD_SPAN, TURN_SPAN, TURN_BIAS_SPAN = 0.08, 0.06, 0.01
BEARING_BIAS_SPAN, RANGE_BIAS_SPAN = 0.03, 0.1


@dataclass(frozen=True)
class SimErrors:
    """Per robot (forward, turn, turn_bias_radps) and per observer (bearing_c0 [rad], range_bias [m])."""

    odometry: dict[str, tuple[float, float, float]]
    camera: dict[str, tuple[float, float]]

    def truth(self, problem: Problem) -> dict[str, float]:
        """Parameter name -> its true value (the terms the problem has)."""
        out = {}
        for r, (f, g, b) in self.odometry.items():
            out.update({f"{r}.forward": f, f"{r}.turn": g, f"{r}.turn_bias_radps": b})
        for name in problem.groups:
            c0, rb = self.camera[name.split("/")[0]]
            out.update({f"{name}.bearing_c0": c0, f"{name}.range_bias": rb})
        return out


def draw_errors(robots: list[str], seed: int) -> SimErrors:
    rng = np.random.default_rng(10_000 + seed)
    odo = {r: (1 + rng.uniform(-FORWARD_SPAN, FORWARD_SPAN), 1 + rng.uniform(-TURN_SPAN, TURN_SPAN),
               rng.uniform(-TURN_BIAS_SPAN, TURN_BIAS_SPAN)) for r in robots}
    cam = {r: (rng.uniform(-BEARING_BIAS_SPAN, BEARING_BIAS_SPAN), rng.uniform(-RANGE_BIAS_SPAN, RANGE_BIAS_SPAN))
           for r in robots}
    return SimErrors(odo, cam)


def sim_problem(robots: int = 3, duration_s: float = 60.0, seed: int = 0, mode: str = "landmarks",
                landmarks: int = 4, noise: SimNoise = SimNoise()) -> tuple[Problem, SimErrors]:
    """A simulated team's calibration problem with drawn errors (module docstring): its messages
    miscalibrated as the errors say, then the problem of those messages (calibration.observations)."""
    scene = simulate_team(robots, duration_s, seed=seed, noise=noise, n_landmarks=landmarks if mode == "landmarks" else 0)
    err = draw_errors(sorted(scene.truth), seed)

    def twist_of(o: Odometry) -> tuple[float, float, float]:  # what the miscalibrated odometry reports
        f, g, b = err.odometry[o.robot]
        vx, vy, w = o.twist
        return vx / f, vy / f, (w - b) / g

    def reading_of(o: RangeBearing) -> tuple[float, float]:  # what the miscalibrated camera reads (a range
        c0, rb = err.camera[o.robot]  # may come out below 0 near a target: kept, as a real reading would be)
        return o.range_m + rb, o.bearing_rad + c0

    name = f"sim:robots={robots},duration_s={duration_s:g},seed={seed}"
    return observations_problem(name, mode, scene.observations, free_terms=("bearing_c0", "range_bias"),
                                fixed_why="not simulated", twist_of=twist_of, reading_of=reading_of), err


@dataclass(frozen=True)
class Recovery:
    """One parameter of one seed: truth, estimate, standard error, |error| / se."""

    seed: int
    name: str
    truth: float
    estimate: float
    se: float

    @property
    def z(self) -> float:
        return abs(self.estimate - self.truth) / self.se if self.se > 0 else math.inf


def recovery(seeds: range | list[int], robots: int = 3, duration_s: float = 60.0, mode: str = "landmarks") -> tuple[Recovery, ...]:
    """Per seed, calibrate a simulated team with drawn errors; every estimated parameter against its truth."""
    out = []
    for seed in seeds:
        problem, err = sim_problem(robots, duration_s, seed, mode)
        cal = calibrate_problem(problem)
        truth = err.truth(problem)
        for e in cal.estimates:
            if e.name in truth and math.isfinite(e.se):
                out.append(Recovery(seed, e.name, truth[e.name], e.value, e.se))
    return tuple(out)


def within(recovered: tuple[Recovery, ...], k: float = 2.0) -> float:
    """The share of recovered parameters within k standard errors of their truth."""
    return float(np.mean([r.z <= k for r in recovered])) if recovered else math.nan
