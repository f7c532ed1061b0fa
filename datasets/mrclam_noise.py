"""MRCLAM noise models as the loader (datasets.mrclam) applies them: NoiseParams, each camera's
RangeBearingNoise, the odometry calibration, and the JSON they are kept in (datasets/noise/mrclam6.json,
identified on Dataset 6; `load_default`).

What each parameter means is in the dataclasses' docstrings. How each is identified from the data
against the Vicon truth, and the numbers found on DS6, is in datasets.mrclam_identify.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from fleetloc.datasets.actuator import check_tau
from fleetloc.factors.base import Mat3, check_finite, diag

MIN_DEPTH_COS = 0.1  # a depth reading this far off the optical axis gives no usable range
DEFAULT_JSON = "mrclam6.json"


@dataclass(frozen=True)
class RangeBearingNoise:
    """One camera's range-bearing model: z = truth + bias + n, n ~ N(0, sigma^2) per channel; the
    bearing bias may grow with the bearing (a field-of-view scale error, `bearing_scale`) and bend
    with it (lens distortion, `bearing_curve`)."""

    sigma_range_m: float
    range_bias_m: float
    sigma_bearing_rad: float
    bearing_bias_rad: float
    n: int = 0  # number of residuals it was identified from
    #: bearing scale error s of the camera: residual = bias + s * measured bearing (0: none found)
    bearing_scale: float = 0.0
    #: (c2, c3) of a bent bearing response (lens distortion): residual = bias + s b + c2 b^2 + c3 b^3
    #: with b the measured bearing [rad] ((0, 0): none found)
    bearing_curve: tuple[float, float] = (0.0, 0.0)
    #: the camera reports depth along its optical axis, not the Euclidean range: measured =
    #: range_bias_m + range_scale * range * cos(bearing - range_axis_rad) (see `true_range`)
    range_is_depth: bool = False
    range_scale: float = 1.0
    range_axis_rad: float = 0.0

    def true_bearing(self, measured_rad: float) -> float:
        """The corrected bearing [rad]: b - (bias + s b + c2 b^2 + c3 b^3)."""
        b = measured_rad
        c2, c3 = self.bearing_curve
        return b - (self.bearing_bias_rad + b * (self.bearing_scale + b * (c2 + b * c3)))

    def true_range(self, measured_m: float, bearing_rad: float) -> float:
        """The corrected range [m] of a measurement at (corrected) bearing `bearing_rad`:
        (measured - bias) / (scale cos(bearing - axis)) for a depth camera, measured - bias otherwise.
        NaN where the bearing is within ~84 deg of the axis' normal (cos < MIN_DEPTH_COS)."""
        if not self.range_is_depth:
            return measured_m - self.range_bias_m
        c = math.cos(bearing_rad - self.range_axis_rad)
        return (measured_m - self.range_bias_m) / (self.range_scale * c) if c > MIN_DEPTH_COS else math.nan

    def correct(self, measured_range_m: float, measured_bearing_rad: float) -> tuple[float, float]:
        """(corrected range [m], corrected bearing [rad] wrapped to [-pi, pi]) of one reading: the bearing
        first, the range at it. The range is negative or NaN where the model makes the reading
        meaningless (too far off a depth camera's axis): the caller drops it (`not range >= 0`)."""
        bearing = math.remainder(self.true_bearing(measured_bearing_rad), 2 * math.pi)
        return self.true_range(measured_range_m, bearing), bearing

    def __post_init__(self) -> None:
        object.__setattr__(self, "bearing_curve", tuple(float(c) for c in self.bearing_curve))  # a JSON list
        if len(self.bearing_curve) != 2 or not all(math.isfinite(c) for c in self.bearing_curve):
            raise ValueError(f"bearing_curve must be two finite numbers (c2, c3), got {self.bearing_curve!r}")
        if not (self.sigma_range_m > 0 and self.sigma_bearing_rad > 0):
            raise ValueError(f"sigmas must be > 0, got {self}")
        if not (self.range_scale > 0 and math.isfinite(self.range_axis_rad)):
            raise ValueError(f"range_scale must be > 0 and range_axis_rad finite, got {self}")


@dataclass(frozen=True)
class NoiseParams:
    """Odometry twist noise densities and range-bearing models.

    odom_sigma_v/vy/w: square roots of the twist white-noise PSD; over an interval dt the tangent
    increment covariance is diag(sigma_v^2, sigma_vy^2, sigma_w^2 + odom_turn_sigma^2 |w|) * dt:
    the heading's noise grows with the angle turned, |w| dt [rad] (odometry_psd_3x3).
    robot_target / landmark_target: pooled models, used for observers without their own entry.
    per_observer: ((observer, target_kind, model), ...), the identified per-camera models.
    report: the identification numbers, kept for traceability (not part of equality).
    """

    odom_sigma_v: float
    odom_sigma_vy: float
    odom_sigma_w: float
    robot_target: RangeBearingNoise
    landmark_target: RangeBearingNoise
    per_observer: tuple[tuple[str, str, RangeBearingNoise], ...] = ()
    # (robot, forward, turn, turn_bias_radps, direction_rad): v_true = forward v along direction_rad
    # in the body frame, w_true = turn w + turn_bias (while moving)
    odom_scale: tuple[tuple[str, float, float, float, float], ...] = ()
    # sigma factors (name, factor) for time-correlated errors: odometry_{v,vy,w} = density at 10 s over
    # density at 2 s; {robot,landmark}_{range,bearing} = AR(1) factor of the lag-1 residual correlation
    inflation: tuple[tuple[str, float], ...] = ()
    #: time constant [s] of the first-order lag between the commanded and the actual twist
    #: (datasets.actuator); 0 = the robot follows its commands at once
    actuator_lag_s: float = 0.0
    #: heading noise per angle turned [rad/sqrt(rad)]: var(dtheta) += odom_turn_sigma^2 * |w| dt
    odom_turn_sigma: float = 0.0
    #: robots at rest when their command stream begins: the actuator state at their first row is zero,
    #: not the first command (datasets.actuator; identified by `identify_start_states`)
    start_at_rest: tuple[str, ...] = ()
    #: the cameras' latency [s]: an image is taken this long before its stamp, so the loader stamps
    #: each range-bearing at (logged stamp - latency) (identified by `measurement_latency`)
    measurement_latency_s: float = 0.0
    report: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def odometry_psd_3x3(self, turn_rate_radps: float = 0.0) -> Mat3:
        """Twist PSD [(m/s)^2 s, (m/s)^2 s, (rad/s)^2 s] for Odometry.twist_psd_3x3 of an interval
        turning at `turn_rate_radps`: diag(sigma_v^2, sigma_vy^2, sigma_w^2 + turn_sigma^2 |w|)."""
        w2 = self.odom_sigma_w ** 2 + self.odom_turn_sigma ** 2 * abs(turn_rate_radps)
        return diag(self.odom_sigma_v, self.odom_sigma_vy, math.sqrt(w2))  # type: ignore[return-value]

    def correlated(self) -> "NoiseParams":
        """The model with every sigma inflated for its identified time correlation (see `inflation`).

        Independent factors for errors that are correlated in time are overconfident: MRCLAM's
        odometry residual grows ~T (not sqrt T) and consecutive range residuals of one target
        correlate at rho ~0.9. This model is what makes the estimators' covariances consistent.
        """
        f = dict(self.inflation)
        if not f:
            return self

        def scaled(m: RangeBearingNoise, kind: str) -> RangeBearingNoise:
            return replace(m, sigma_range_m=m.sigma_range_m * f[f"{kind}_range"],
                           sigma_bearing_rad=m.sigma_bearing_rad * f[f"{kind}_bearing"])

        return replace(self, odom_sigma_v=self.odom_sigma_v * f["odometry_v"],
                       odom_sigma_vy=self.odom_sigma_vy * f["odometry_vy"],
                       odom_sigma_w=self.odom_sigma_w * f["odometry_w"],
                       odom_turn_sigma=self.odom_turn_sigma * f.get("odometry_turn", f["odometry_w"]),
                       robot_target=scaled(self.robot_target, "robot"),
                       landmark_target=scaled(self.landmark_target, "landmark"),
                       per_observer=tuple((o, k, scaled(m, k)) for o, k, m in self.per_observer),
                       inflation=())

    def calibration(self, robot: str) -> tuple[float, float, float, float]:
        """(forward, turn, turn_bias_radps, direction_rad): the calibrated twist is
        (forward v cos(direction), forward v sin(direction), turn w + bias while moving)."""
        for name, *calib in self.odom_scale:
            if name == robot:
                return tuple(calib)  # type: ignore[return-value]
        return 1.0, 1.0, 0.0, 0.0

    def start_twist(self, robot: str) -> np.ndarray | None:
        """`start_twist` of `robot` under this model's start states."""
        return start_twist(robot, self.start_at_rest)

    def range_bearing(self, observer: str, target_kind: str) -> RangeBearingNoise:
        """The model for `observer` seeing a `target_kind` ("robot" or "landmark")."""
        for obs, kind, model in self.per_observer:
            if obs == observer and kind == target_kind:
                return model
        return self.landmark_target if target_kind == "landmark" else self.robot_target

    def to_dict(self) -> dict:
        return {
            "odometry": {"sigma_v": self.odom_sigma_v, "sigma_vy": self.odom_sigma_vy, "sigma_w": self.odom_sigma_w,
                         "turn_sigma": self.odom_turn_sigma,
                         "units": "m/s*sqrt(s), m/s*sqrt(s), rad/s*sqrt(s); turn_sigma rad/sqrt(rad)"},
            "robot_target": asdict(self.robot_target),
            "landmark_target": asdict(self.landmark_target),
            "per_observer": [{"observer": o, "target_kind": k, **asdict(m)} for o, k, m in self.per_observer],
            "odometry_scale": [{"robot": r, "forward": f, "turn": t, "turn_bias_radps": b, "direction_rad": d}
                               for r, f, t, b, d in self.odom_scale],
            "inflation": dict(self.inflation),
            "actuator_lag_s": self.actuator_lag_s,
            "odometry_start_at_rest": list(self.start_at_rest),
            "measurement_latency_s": self.measurement_latency_s,
            "report": self.report,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=False) + "\n"

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseParams":
        odo = d["odometry"]
        per = tuple((e["observer"], e["target_kind"],
                     RangeBearingNoise(**{k: v for k, v in e.items() if k not in ("observer", "target_kind")}))
                    for e in d.get("per_observer", []))
        return cls(float(odo["sigma_v"]), float(odo["sigma_vy"]), float(odo["sigma_w"]),
                   RangeBearingNoise(**d["robot_target"]), RangeBearingNoise(**d["landmark_target"]),
                   per, tuple((e["robot"], float(e["forward"]), float(e["turn"]), float(e.get("turn_bias_radps", 0.0)),
                               float(e.get("direction_rad", 0.0))) for e in d.get("odometry_scale", [])),
                   tuple(sorted((k, float(v)) for k, v in d.get("inflation", {}).items())),
                   actuator_lag_s=check_tau(d.get("actuator_lag_s", 0.0)),
                   odom_turn_sigma=float(odo.get("turn_sigma", 0.0)),
                   start_at_rest=tuple(str(r) for r in d.get("odometry_start_at_rest", [])),
                   measurement_latency_s=_number("measurement_latency_s", d.get("measurement_latency_s", 0.0)),
                   report=d.get("report", {}))

    @classmethod
    def from_json(cls, text: str) -> "NoiseParams":
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls, path: str | Path) -> "NoiseParams":
        return cls.from_json(Path(path).read_text())


def _number(field: str, value: object) -> float:
    """A finite number from the JSON (factors.base.check_finite names the field and the value)."""
    check_finite(field, value)
    return float(value)  # type: ignore[arg-type]


def start_twist(robot: str, at_rest: tuple[str, ...]) -> np.ndarray | None:
    """The actual (v [m/s], w [rad/s]) at `robot`'s first odometry row, the start state of
    datasets.actuator: zero for a robot in `at_rest`, None (its first command) otherwise."""
    return np.zeros(2) if robot in at_rest else None


def load_default() -> NoiseParams:
    """The parameters identified on MRCLAM Dataset 6 (datasets/noise/mrclam6.json)."""
    res = resources.files("fleetloc.datasets") / "noise" / DEFAULT_JSON
    return NoiseParams.from_json(res.read_text())


#: embedded excerpts and the dataset each was cut from (datasets/sample)
SAMPLE_OF = {"sample:mrclam6": "MRCLAM_Dataset6"}


def identified_for(source: str | Path) -> NoiseParams | None:
    """The model identified against the truth on this very dataset, if there is one: the dataset
    the identification names (`report.source` of datasets/noise/mrclam6.json: MRCLAM_Dataset6, by
    its directory name) or an excerpt of it (SAMPLE_OF); None for any other recording, whose robots'
    calibration constants that model does not know (the loader then uses datasets.nominal_noise)."""
    s = str(source)
    name = SAMPLE_OF.get(s, Path(s).name)
    model = load_default()
    return model if name == model.report.get("source") else None


def default_for(source: str | Path) -> tuple[NoiseParams, str]:
    """(the model a replay of `source` uses without --noise-params, its description): the
    dataset's own identified model, else the nominal one (docs/calibration.md, "defaults")."""
    from fleetloc.datasets.nominal_noise import nominal_mrclam

    own = identified_for(source)
    if own is not None:
        return own, f"identified on {own.report.get('source')} (datasets/noise/{DEFAULT_JSON})"
    return nominal_mrclam(), "nominal (no model was identified on this dataset: datasets.nominal_noise)"


def commanded_to_move(vw: np.ndarray) -> np.ndarray:
    """Per (v, w) row: is the robot commanded to move (v or w nonzero)? The turn bias applies there."""
    return (vw[:, 0] != 0) | (vw[:, 1] != 0)


def calibrate_twist(vw: np.ndarray, calib: tuple[float, ...]) -> np.ndarray:
    """(v, w) rows -> (forward v, turn w + bias); the bias only where the robot is commanded to move.
    (The direction, calib[3], is not a rescaling: see commanded_poses and the loader.)"""
    forward, turn, bias = calib[:3]
    moving = commanded_to_move(vw)
    return np.c_[vw[:, 0] * forward, vw[:, 1] * turn + np.where(moving, bias, 0.0)]
