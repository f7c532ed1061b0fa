"""A noise model applied to live observations as they enter the fusion core (`fleetloc serve
--noise-params calib.json`): the calibration `fleetloc calibrate` identified, and its sigmas in place
of the ones the robots sent.

The model is the noise JSON `--noise-params` takes, in either form:
- MRCLAM's NoiseParams (datasets.mrclam_noise; what `fleetloc calibrate` writes for range-bearing
  teams, MRCLAM directories and fleetloc server logs of them). Per robot, its odometry twist
  (v_x, v_y, w) becomes (f R(d) (v_x, v_y), g w + b) with distance scale f, turn scale g, turn-rate
  bias b (only while the robot moves) and motion direction d, and its twist PSD the model's
  `odometry_psd_3x3` at the calibrated turn rate; a range-bearing's bearing becomes
  `true_bearing(b)`, its range `true_range(r, b')`, its sigmas the observer's camera model's, and
  its stamp moves back by the camera latency. A bearing-only or range-only observation takes the
  same camera model's bearing, resp. range, terms.
- The TIERS noise dict (datasets.tiers_noise): odometry deltas through the robot's scales and lever
  arm (OdometryNoise.calibrate) with covariance density * dt; UWB ranges minus the pair's bias, with
  its sigma.
The sigmas are the time-correlation inflated ones (`correlated()`), as the replays use by default.

Not applied live: MRCLAM's actuator lag (a first-order filter over the whole command stream, which
the replay's loader runs over the recorded commands; a robot's live odometry is already its measured
motion, so the term is 0 for a model calibrated on a server log). An observation the model makes
meaningless (a depth reading too far off the camera's axis) is dropped (`apply` returns None).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np

from fleetloc.datasets.mrclam_noise import NoiseParams
from fleetloc.datasets.tiers_noise import TiersNoise
from fleetloc.factors import Bearing, Observation, Odometry, Range, RangeBearing
from fleetloc.factors.odometry import exp_xyt


def is_tiers_form(d: dict) -> bool:
    """The TIERS noise dict has per-robot odometry entries and a "range" section."""
    return "range" in d and "per_robot" in d.get("odometry", {})


class InputCalibration:
    """`apply(obs)`: the observation as the noise model says it should have been sent (module docstring)."""

    def __init__(self, model: dict) -> None:
        if is_tiers_form(model):
            self._tiers: TiersNoise | None = TiersNoise.from_dict(model).correlated()
            self._mrclam: NoiseParams | None = None
        else:
            self._tiers = None
            self._mrclam = NoiseParams.from_dict(model).correlated()

    @classmethod
    def from_json(cls, text: str) -> "InputCalibration":
        """From the noise JSON's text; a ValueError (or KeyError / TypeError) on a file that is neither form."""
        return cls(json.loads(text))

    def apply(self, obs: Observation) -> Observation | None:
        if self._tiers is not None:
            return _tiers_apply(self._tiers, obs)
        return _mrclam_apply(self._mrclam, obs)  # type: ignore[arg-type]


def _mrclam_apply(noise: NoiseParams, obs: Observation) -> Observation | None:
    if isinstance(obs, Odometry):
        f, g, b, d = noise.calibration(obs.robot)
        c, s = math.cos(d), math.sin(d)
        dt = obs.duration_s
        if obs.twist is not None:
            vx, vy, w = obs.twist
            moving = vx != 0 or vy != 0 or w != 0
            w2 = g * w + (b if moving else 0.0)
            twist = (f * (c * vx - s * vy), f * (s * vx + c * vy), w2)
            return replace(obs, twist=twist, twist_psd_3x3=noise.odometry_psd_3x3(w2))
        dx, dy, dth = obs.delta_xyt
        moving = dx != 0 or dy != 0 or dth != 0
        th2 = g * dth + (b * dt if moving else 0.0)
        psd = np.asarray(noise.odometry_psd_3x3(th2 / dt)) * dt
        return replace(obs, delta_xyt=(f * (c * dx - s * dy), f * (s * dx + c * dy), th2),
                       delta_cov_3x3=tuple(tuple(float(x) for x in row) for row in psd))
    shift = round(noise.measurement_latency_s * 1e9)
    if isinstance(obs, RangeBearing):
        m = noise.range_bearing(obs.robot, obs.target_kind)
        rng, bearing = m.correct(obs.range_m, obs.bearing_rad)
        if not rng >= 0:
            return None
        return replace(obs, stamp_ns=obs.stamp_ns - shift, range_m=rng, bearing_rad=bearing,
                       sigma_range_m=m.sigma_range_m, sigma_bearing_rad=m.sigma_bearing_rad)
    if isinstance(obs, Bearing):
        m = noise.range_bearing(obs.robot, obs.target_kind)
        return replace(obs, stamp_ns=obs.stamp_ns - shift, sigma_rad=m.sigma_bearing_rad,
                       bearing_rad=math.remainder(m.true_bearing(obs.bearing_rad), 2 * math.pi))
    if isinstance(obs, Range):
        m = noise.range_bearing(obs.robot, obs.target_kind)
        rng = obs.range_m - m.range_bias_m
        return replace(obs, range_m=rng, sigma_m=m.sigma_range_m) if rng >= 0 else None
    return obs


def _tiers_apply(noise: TiersNoise, obs: Observation) -> Observation | None:
    if isinstance(obs, Odometry):
        o = noise.odometry_for(obs.robot)
        dt = obs.duration_s
        delta = exp_xyt(np.asarray(obs.twist) * dt) if obs.twist is not None else obs.delta_xyt
        cov = o.cov(dt)
        return replace(obs, twist=None, twist_psd_3x3=None, delta_xyt=o.calibrate(delta),
                       delta_cov_3x3=tuple(tuple(float(x) for x in row) for row in cov))
    if isinstance(obs, Range):
        m = noise.range(obs.robot, obs.target, obs.target_kind)
        rng = obs.range_m - m.bias_m
        return replace(obs, range_m=rng, sigma_m=m.sigma_m) if rng >= 0 else None
    return obs
