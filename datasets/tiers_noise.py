"""The TIERS noise model every method is given (datasets.tiers): per-pair UWB range bias and sigma,
per-robot odometry calibration and random-walk density; identified against the mocap truth by
datasets.tiers_identify and kept in datasets/noise/tiers.json (tools/identify_tiers_noise.py).

`TiersNoise.correlated()` inflates each range sigma by its pair's correlation inflation
sqrt(1 + 2 c q / (1 - q)), q = e^(-1 / (rate tau)): a share c of the range error fades with time
constant tau (c 0.47-0.54, tau 1.5-1.7 s on TIERS) and the pair ranges at `rate` (4.6-10.6 Hz), so
2.8-4.2x (datasets.tiers_identify.correlation_fit). Independent factors for time-correlated errors
are otherwise overconfident: with a lag-1 AR(1) inflation instead (1.3-2.1x) every fused method's
NEES is about 2.2 in landmarks mode. It is the default, as for MRCLAM (`fleetloc replay --noise
correlated`); `white` keeps the identified sigmas. The odometry is not inflated: dead reckoning on it
is consistent (NEES 0.97).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from fleetloc.factors.base import check_finite
from fleetloc.factors.errors import ValidationError

CLOCKS = ("edge", "vertex")
DEFAULT_JSON = "tiers.json"


def pair_key(a: str, b: str) -> str:
    """The unordered pair of two ids, "A-B", "A-L0"."""
    return "-".join(sorted((a, b)))


@dataclass(frozen=True)
class RangeNoise:
    """range_true = range - bias_m + n, n ~ N(0, sigma_m^2); inflation: the sigma factor for the
    residuals' time correlation (module docstring)."""

    bias_m: float
    sigma_m: float
    inflation: float = 1.0


@dataclass(frozen=True)
class OdometryNoise:
    """One robot's odometry model: calibration and noise density.

    The mocap body (the truth) sits at M = (mount_xy_m, mount_yaw_rad) in the odometry's body frame,
    so the truth moves by M^-1 D M when the odometry moves by D = (p, theta); with the distance and
    turn scales, a step (dx, dy, dtheta) becomes theta' = scale_turn dtheta and
    p' = R(-yaw) (scale_forward p + (R(theta') - I) m): the step of the mocap body. (Conjugation
    composes: without a turn scale the calibrated steps compose to the calibrated motion over any
    span; robot B's turn scale of 0.9975 makes the two differ by second-order terms, 9 mm over 20 s.)
    Its covariance over dt seconds is diag(density) dt, density (x [m^2/s], y [m^2/s], theta [rad^2/s]).
    """

    density: tuple[float, float, float]
    scale_forward: float = 1.0
    scale_turn: float = 1.0
    mount_yaw_rad: float = 0.0
    mount_xy_m: tuple[float, float] = (0.0, 0.0)

    def calibrate(self, d: tuple[float, float, float]) -> tuple[float, float, float]:
        th = self.scale_turn * d[2]
        c, s = math.cos(th), math.sin(th)
        mx, my = self.mount_xy_m
        px = self.scale_forward * d[0] + (c - 1) * mx - s * my
        py = self.scale_forward * d[1] + s * mx + (c - 1) * my
        ca, sa = math.cos(self.mount_yaw_rad), math.sin(self.mount_yaw_rad)
        return (ca * px + sa * py, -sa * px + ca * py, th)

    def cov(self, dt_s: float) -> np.ndarray:
        return np.diag(np.asarray(self.density, dtype=float) * dt_s)

    @classmethod
    def from_dict(cls, e: dict) -> "OdometryNoise":
        return cls(tuple(float(x) for x in e["density"]), float(e.get("scale_forward", 1.0)),
                   float(e.get("scale_turn", 1.0)), float(e.get("mount_yaw_rad", 0.0)),
                   tuple(float(x) for x in e.get("mount_xy_m", (0.0, 0.0))))


@dataclass(frozen=True)
class TiersNoise:
    """The noise model every method is given (identified by `identify_noise`, kept in JSON)."""

    odometry: dict[str, OdometryNoise]
    range_per_pair: dict[str, RangeNoise]
    range_per_kind: dict[str, RangeNoise]  # "robot", "landmark": pairs without their own entry
    use_per_pair: bool = True
    clock: str = "edge"

    def range(self, a: str, b: str, kind: str) -> RangeNoise:
        key = pair_key(a, b)
        return self.range_per_pair[key] if self.use_per_pair and key in self.range_per_pair else self.range_per_kind[kind]

    def odometry_for(self, robot: str) -> OdometryNoise:
        """The robot's entry, else the largest density of all, uncalibrated."""
        if robot in self.odometry:
            return self.odometry[robot]
        return OdometryNoise(tuple(np.max([o.density for o in self.odometry.values()], axis=0).tolist()))

    def correlated(self) -> "TiersNoise":
        """Every range sigma times its correlation inflation (module docstring)."""
        def scaled(entries: dict[str, RangeNoise]) -> dict[str, RangeNoise]:
            return {k: replace(m, sigma_m=m.sigma_m * m.inflation, inflation=1.0) for k, m in entries.items()}

        return replace(self, range_per_pair=scaled(self.range_per_pair), range_per_kind=scaled(self.range_per_kind))

    @classmethod
    def from_dict(cls, d: dict) -> "TiersNoise":
        """From the JSON written by tools/identify_tiers_noise.py (its diagnostics are ignored). A bad
        entry is a ValueError naming it: "range.per_pair.A-B.sigma_m=-0.05: must be > 0"."""
        def ranges(group: str) -> dict[str, RangeNoise]:
            out = {}
            for k, e in d["range"][group].items():
                at = f"range.{group}.{k}"
                inflation = e.get("correlation_inflation", 1.0)
                out[k] = RangeNoise(_number(f"{at}.bias_m", e["bias_m"]), _number(f"{at}.sigma_m", e["sigma_m"], positive=True),
                                    1.0 if _is_nan(inflation) else _number(f"{at}.correlation_inflation", inflation, least=1.0))
            return out

        odo = {}
        for r, e in d["odometry"]["per_robot"].items():
            o = OdometryNoise.from_dict(e)
            for axis, q in zip("x y theta".split(), o.density):
                _number(f"odometry.per_robot.{r}.density[{axis}]", q, positive=True)
            odo[r] = o
        noise = cls(odo, ranges("per_pair"), ranges("per_kind"), d["range"].get("used") == "per_pair", d.get("clock", "edge"))
        if noise.clock not in CLOCKS:
            raise ValueError(f"clock={noise.clock!r}: one of {', '.join(CLOCKS)}")
        missing = {"robot", "landmark"} - set(noise.range_per_kind)
        if missing:
            raise ValueError(f"range.per_kind: no entry for {', '.join(sorted(missing))} (needed for pairs without their own)")
        return noise

    @classmethod
    def load(cls, path: str | Path) -> "TiersNoise":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, KeyError, TypeError, AttributeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a TIERS noise JSON ({type(exc).__name__}: {exc})") from None
        except ValueError as exc:  # a bad entry, named
            raise ValueError(f"{path}: {exc}") from None


def load_default() -> TiersNoise:
    """datasets/noise/tiers.json (identified on tiers.pyfg)."""
    return TiersNoise.from_dict(json.loads((resources.files("fleetloc.datasets") / "noise" / DEFAULT_JSON).read_text()))


def default_for(path: str | Path, robots: tuple[str, ...]) -> tuple[TiersNoise, str]:
    """(the model a replay of the .pyfg file `path` uses without --noise-params, its description):
    datasets/noise/tiers.json for the file it was identified on (its `data_file`, by name; the
    embedded excerpt datasets/sample/tiers/tiers.pyfg is cut from it), else the nominal model of
    `robots` (datasets.nominal_noise): another recording's mounts and range biases are not these."""
    from fleetloc.datasets.nominal_noise import nominal_tiers_dict

    own = json.loads((resources.files("fleetloc.datasets") / "noise" / DEFAULT_JSON).read_text()).get("data_file")
    if Path(path).name == own:
        return load_default(), f"identified on {own} (datasets/noise/{DEFAULT_JSON})"
    return (TiersNoise.from_dict(nominal_tiers_dict(robots)),
            "nominal (no model was identified on this file: datasets.nominal_noise)")


def _is_nan(v: object) -> bool:
    """A NaN in JSON (an inflation where a pair had too few residuals: taken as none)."""
    return isinstance(v, float) and math.isnan(v)


def _number(at: str, v: object, *, positive: bool = False, least: float | None = None) -> float:
    """v as a finite float (> 0 when `positive`, >= least), else a ValidationError naming the entry
    `at` and the value (factors.base.check_finite, as MRCLAM's NoiseParams checks its JSON)."""
    check_finite(at, v, positive=positive)
    if least is not None and not v >= least:  # type: ignore[operator]
        raise ValidationError(at, v, f"must be >= {least:g}")
    return float(v)  # type: ignore[arg-type]
