"""MRCLAM noise models, identified from the data against the Vicon ground truth.

How the identification works (`identify(dataset_dir)`):

Odometry (pooled over the five robots). The commanded twist (v, 0, w) of row k holds over
[t_k, t_{k+1}]; the robot follows it through a first-order actuator lag of time constant tau
(datasets.actuator), and integrating the lagged twist exactly gives the commanded pose at any time.
Over non-overlapping windows [t, t+T] (T = 0.5 s and 2 s) the residual
e = (truth_T_start^-1 truth_T_end) - (cmd_T_start^-1 cmd_T_end), taken as (dx, dy, dtheta) in the
start body frame, is compared; windows where the truth has a gap > 0.1 s are skipped. With white
twist noise of power spectral density q the residual variance grows as q*T, so the density
sigma = sqrt(q) [m/s*sqrt(s), rad/s*sqrt(s)] is estimated as (1.4826*MAD(e)) / sqrt(T). The report
gives the density at both window lengths and the growth exponent of the residual sigma with T
(0.5 for white noise, 1.0 for a constant per-window bias such as a scale error). The model uses the
2 s densities: on MRCLAM the residual grows faster than white noise (exponent ~0.9 for dx, ~0.7 for
dtheta: the wheel-speed error is correlated in time), so the short-window density would be
over-confident for the seconds-long odometry segments the graph integrates.
Calibration: per robot, least squares over the 2 s windows of the raw commands (`_scale_fit`):
forward = sum(cmd_dx truth_dx) / sum(cmd_dx^2) and (turn, turn_bias_radps) from
truth_dtheta = turn cmd_dtheta + bias t_moving. It is a systematic wheel/gyro calibration error (the
commanded v overstates distance by 4-9% and w overstates turning by 5-10% on every robot); the
loader applies it to the commanded twist (for every method alike, like the range bias), and the
densities are identified on the calibrated commands. (The median of the per-window ratios, used
before, left the calibrated odometry 2-5% long in distance and 2-7% short in turn over the run.)
Actuator lag: tau is the value on a grid (ACTUATOR_LAG_GRID_S) whose calibrated commands leave the
smallest 2 s heading residual: 0.2 s on DS6, where the residual sigma falls from 0.0259 rad (no
lag) to 0.0190 rad. MRCLAM's controllers toggle w every second at times; the robots do not follow.
Camera latency (`measurement_latency`): an image is taken ~33 ms before its stamp (the bearing
residual grows with the target's bearing rate, the same on all five robots); the loader stamps the
measurements when they were taken, and the camera models are fitted at those times.
Start state (`NoiseParams.start_at_rest`): whether the lag starts from rest or from the first command, per robot,
by which of the two fits the truth's motion over the first 0.3 s (robots 1, 3, 4 at rest on DS6;
`identify_start_states`).

Time correlation ("correlated" model, the default the loader uses). Factors treat errors as
independent, but MRCLAM's are not: the odometry residual sigma grows ~T^0.9 in dx and ~T^0.7 in
dtheta (0.5 would be white), and consecutive residuals of one (observer, target) pair less than 2 s
apart correlate (range rho ~0.3 after the depth model below, bearing ~0.45). The identification
therefore also gives sigma inflation factors: odometry = density over 10 s windows / density over
2 s windows (v 1.44, vy 5.2; the heading's two terms each their own, see below); range and bearing = the AR(1) factor
sqrt((1 + rho) / (1 - rho)) of the lag-1 correlation (range 1.40 robots / 1.34 landmarks, bearing
1.59 / 1.61). `NoiseParams.correlated()` applies them.

Heading noise grows with the angle turned (`_heading_model`): var(dtheta) = sigma_w^2 T +
turn_sigma^2 A over a window of T seconds that turns A = int |w| dt, fitted by maximum likelihood on
the 2 s windows (and again on the 10 s ones for the correlated model). A single white density is
2.6x overconfident where the robot turns and 2.6x overcautious where it drives straight (robust sd
of the whitened 2 s residuals); this model leaves 0.95 and 0.93, and 0.96 / 0.99 at 10 s. Its two
terms correlate differently in time: the straight-line heading error is a slowly varying bias
(inflation 5.0 from 2 s to 10 s), the error per angle turned is not (0.96).

Range and bearing (per observer robot and target kind). residual = measured - predicted, where the
prediction uses the truth of observer and target interpolated at the measurement stamp (skipped if
either truth has a gap > 0.1 s there); bias = median, sigma = 1.4826*MAD, and the fraction of gross
outliers (|range residual| > 0.5 m, |bearing residual| > 0.1 rad) is reported.
Depth, not range: MRCLAM's "range" is the distance along the camera's optical axis (depth), as a
camera that ranges by apparent size measures it: measured = bias + scale * r * cos(bearing - axis)
(`range_depth_fit`, linear in (bias, scale cos axis, scale sin axis); `RangeBearingNoise.true_range`
inverts it). Uncorrected, targets at the image edge (|bearing| ~0.55 rad) read 6-9% short and those
at its centre 2-5% long, a systematic error that the constant-bias model took for noise (range sigma
0.07-0.18 m, lag-1 rho ~0.9 as a target drifts slowly across the image) and that pulled a robot
seeing its landmarks near one edge 0.5 m off. The depth model leaves 0.011-0.020 m and rho ~0.35;
it is used where it cuts the robust range sigma by 10% (RANGE_DEPTH_GAIN): on DS6, every camera.
Bent bearings: the bearing residual of robots 1 and 2 falls off at both image edges (-7 to -19 mrad
at |bearing| 0.4-0.6 rad against +1..+5 at the centre: a lens's distortion or a tilted mount); a cubic
in the measured bearing (`bearing_poly`, `RangeBearingNoise.bearing_curve`) is used where it cuts the
bearing sigma by 10% more than a bias and scale do (BEARING_CURVE_GAIN): robots 1 and 2 and robot5's
robot targets, sigma -13 to -28%.

Numbers found on MRCLAM Dataset 6 (full data; datasets/noise/mrclam6.json holds them all):
  odometry densities (2 s windows, n=2103, tau 0.2 s): sigma_v 0.0112 m/s*sqrt(s), sigma_vy 0.0015
  (0.5 s windows: 0.0054 / 0.0010); heading sigma_w 0.0023 rad/s*sqrt(s) and turn_sigma 0.094
  rad/sqrt(rad) (10 s windows: 0.0116 and 0.090; the white density alone was 0.0134). Calibration:
  forward 0.919 (robot4) to 0.961 (robot1), turn 0.936 (robot4) to 0.973 (robot5), turn bias
  -0.0041 to -0.0006 rad/s, direction of motion -1.1 deg (robot5) to +0.3 deg.
  Range (depth model, per observer): scale 1.013 (robot3) to 1.055 (robot2), axis -0.040 rad
  (robot5) to +0.035 rad (robot4), bias +0.006 m (robot2/landmarks) to +0.103 m (robot4/robots;
  robot targets read ~2 cm further than landmarks), sigma 0.011-0.020 m; pooled (for any other
  observer) 0.033 m robots / 0.050 m landmarks. Bearing sigma 0.0045 (robot3/robots) to 0.0089 rad
  (robot1/landmarks), bias down to -0.024 rad (robot4); pooled gross fraction 0.2% (robots).
  Sigmas differ by up to 2x between observers and biases by more than a sigma, so the model is per
  observer and target kind (pooled values for any other observer).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fleetloc.datasets.actuator import check_tau, lagged_rows
from fleetloc.factors.base import Mat3, check_finite, diag

if TYPE_CHECKING:  # mrclam imports this module
    from fleetloc.datasets.mrclam import RawMrclam

MAD_TO_SIGMA = 1.4826
GROSS_RANGE_M = 0.5
GROSS_BEARING_RAD = 0.1
TRUTH_MAX_GAP_S = 0.1
ODOM_WINDOWS_S = (0.5, 2.0, 10.0)
WHITE_WINDOW_S = 2.0  # the per-sample ("white") odometry density
ACTUATOR_LAG_GRID_S = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)  # the time constants tried
LATENCY_RATE_SPAN_S = 0.1  # the truth's bearing rate for the latency fit: a central difference over this span
START_WINDOW_S = 0.3  # the span after a robot's first command over which its start state is decided
START_TOL = (0.01, 0.01)  # (m, rad): the scale of the start-state test's residuals (identify_start_states)
START_MARGIN = 1.0  # ... and by how much (in those units squared) "at rest" must fit better than "moving"
CORRELATED_WINDOW_S = 10.0  # the density that holds over the seconds between a robot's corrections
HEADING_BINS = 10  # bins of the angle turned for the heading noise model's first fit (_heading_model)
HEADING_TRIM = 4.0  # ... and its maximum-likelihood fit leaves out windows beyond this many sigmas
LAG1_MAX_S = 2.0  # consecutive residuals of one (observer, target) closer than this form a lag-1 pair
BEARING_LINE_GAIN = 0.9  # a bearing scale is modelled only where it cuts the bearing sigma by 10% or more
BEARING_CURVE_GAIN = 0.9  # ... and a bent response (cubic) only where it cuts that sigma by 10% more
RANGE_DEPTH_GAIN = 0.9  # the depth range model is used only where it cuts the range sigma by 10% or more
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


# ---------------------------------------------------------------------------------------------
# identification


def robust_stats(e: np.ndarray) -> dict:
    """median (bias) and 1.4826*MAD (sigma) of residuals e, with the count."""
    e = np.asarray(e, dtype=float)
    if e.size == 0:
        return {"n": 0, "bias": float("nan"), "sigma": float("nan")}
    med = float(np.median(e))
    return {"n": int(e.size), "bias": med, "sigma": float(MAD_TO_SIGMA * np.median(np.abs(e - med)))}


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def relative_xyt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for rows of poses (x, y, theta): b expressed in a's body frame."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap(b[:, 2] - a[:, 2])]


def commanded_poses(odom_ns: np.ndarray, vw: np.ndarray, query_ns: np.ndarray,
                    direction_rad: float = 0.0) -> np.ndarray:
    """Exact integration of the piecewise-constant commanded twist (v cos d, v sin d, w) at query stamps.

    Row k's twist holds over [t_k, t_{k+1}]; the pose at the first stamp is the origin. The robot
    moves at speed v along the body direction d = direction_rad, so over a duration tau with heading
    th0 (phi = th + d): th1 = th0 + w tau, dx = v/w (sin phi1 - sin phi0), dy = -v/w (cos phi1 - cos phi0)
    (the straight-line limit when |w| < 1e-9). Query stamps must lie in [t_0, t_last].
    """
    t = (odom_ns - odom_ns[0]) * 1e-9
    v, w = vw[:-1, 0], vw[:-1, 1]

    def advance(th0: np.ndarray, vv: np.ndarray, ww: np.ndarray, tau: np.ndarray) -> np.ndarray:
        th1 = th0 + ww * tau
        p0, p1 = th0 + direction_rad, th1 + direction_rad
        small = np.abs(ww) < 1e-9
        wsafe = np.where(small, 1.0, ww)
        dx = np.where(small, vv * tau * np.cos(p0), vv / wsafe * (np.sin(p1) - np.sin(p0)))
        dy = np.where(small, vv * tau * np.sin(p0), -vv / wsafe * (np.cos(p1) - np.cos(p0)))
        return np.c_[dx, dy, th1]

    th = np.concatenate([[0.0], np.cumsum(w * np.diff(t))])
    step = advance(th[:-1], v, w, np.diff(t))
    xy = np.vstack([[0.0, 0.0], np.cumsum(step[:, :2], axis=0)])
    q = (np.asarray(query_ns) - odom_ns[0]) * 1e-9
    i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
    d = advance(th[i], v[i], w[i], q - t[i])
    return np.c_[xy[i] + d[:, :2], d[:, 2]]


def commanded_to_move(vw: np.ndarray) -> np.ndarray:
    """Per (v, w) row: is the robot commanded to move (v or w nonzero)? The turn bias applies there."""
    return (vw[:, 0] != 0) | (vw[:, 1] != 0)


def calibrate_twist(vw: np.ndarray, calib: tuple[float, ...]) -> np.ndarray:
    """(v, w) rows -> (forward v, turn w + bias); the bias only where the robot is commanded to move.
    (The direction, calib[3], is not a rescaling: see commanded_poses and the loader.)"""
    forward, turn, bias = calib[:3]
    moving = commanded_to_move(vw)
    return np.c_[vw[:, 0] * forward, vw[:, 1] * turn + np.where(moving, bias, 0.0)]


def row_integral(odom_ns: np.ndarray, f: np.ndarray, ts: np.ndarray, te: np.ndarray) -> np.ndarray:
    """Integral over each [ts, te] of the per-row value f (row k holds from its stamp to row k+1's)."""
    t = (odom_ns - odom_ns[0]) * 1e-9
    f = np.asarray(f, dtype=float)[:-1]
    cum = np.concatenate([[0.0], np.cumsum(f * np.diff(t))])

    def at(q: np.ndarray) -> np.ndarray:
        q = (np.asarray(q) - odom_ns[0]) * 1e-9
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
        return cum[i] + f[i] * (q - t[i])

    return at(te) - at(ts)


def moving_time(odom_ns: np.ndarray, vw: np.ndarray, ts: np.ndarray, te: np.ndarray) -> np.ndarray:
    """Seconds within each [ts, te] during which the robot is commanded to move (row k holds to k+1)."""
    return row_integral(odom_ns, commanded_to_move(vw), ts, te)


def _scale_fit(tr: np.ndarray, cmd: np.ndarray, moving_s: np.ndarray) -> dict:
    """Least-squares calibration of commanded against true motion over windows.

    forward = sum(cmd_dx * truth_dx) / sum(cmd_dx^2), the scale that makes the integrated distance
    unbiased (the ML scale under additive window noise); (turn, turn_bias_radps) solve
    truth_dtheta = turn * cmd_dtheta + bias * moving_s in least squares; direction_rad =
    atan2(s, forward) with s from truth_dy - cmd_dy = s cmd_dx + c cmd_dtheta in least squares: the robot's
    sideways drift per metre, the angle between the direction it moves in and the heading its Vicon
    markers define (what every pose in the evaluation is expressed in). An earlier version took
    median(truth / cmd) per window: on DS6 that left the calibrated odometry 2-5% long in distance
    and 2-7% short in turn, because slow windows (ratio near 1) weigh as much as fast ones.
    """
    fwd = float(cmd[:, 0] @ tr[:, 0] / (cmd[:, 0] @ cmd[:, 0])) if np.any(cmd[:, 0]) else float("nan")
    a = np.c_[cmd[:, 2], moving_s]
    ok = bool(np.any(cmd[:, 2])) and np.linalg.matrix_rank(a) == 2
    turn, bias = np.linalg.lstsq(a, tr[:, 2], rcond=None)[0] if ok else (float("nan"), float("nan"))
    # sideways residual = side * cmd_dx + c * cmd_dtheta: the dtheta term (arcs whose turn was off,
    # markers off the turning axis) is fitted so that it does not leak into `side`
    b = np.c_[cmd[:, 0], cmd[:, 2]]
    side = (float(np.linalg.lstsq(b, tr[:, 1] - cmd[:, 1], rcond=None)[0][0])
            if np.linalg.matrix_rank(b) == 2 else float("nan"))
    return {"forward": fwd, "turn": float(turn), "turn_bias_radps": float(bias), "direction_rad": math.atan2(side, fwd),
            "windows": int(len(tr))}


def _odometry_report(raw, calib: dict[str, tuple[float, float, float, float]] | None = None,
                     lag_s: float = 0.0, windows_s: tuple[float, ...] = ODOM_WINDOWS_S,
                     at_rest: tuple[str, ...] = ()) -> tuple[dict, dict]:
    """Per window length: pooled robust residual stats and densities; per robot: scale and turn bias.

    With `calib` the commanded (v, w) of each robot are calibrated first (calibrate_twist), then passed
    through the actuator lag `lag_s` (datasets.actuator), from rest for the robots in `at_rest`.
    `windows_s` must hold WHITE_WINDOW_S; the densities (second return) need CORRELATED_WINDOW_S too.
    """
    from fleetloc.datasets.mrclam import truth_valid_between

    out: dict = {"windows": {}, "scale_truth_over_cmd": {}}
    pooled: dict[float, list[np.ndarray]] = {T: [] for T in windows_s}
    turned: dict[float, list[np.ndarray]] = {T: [] for T in windows_s}  # |w| dt over each window [rad]
    for name, r in raw.robots.items():
        if len(r.odom_ns) < 3:
            continue
        cal = (calib or {}).get(name, (1.0, 1.0, 0.0, 0.0))
        commanded = calibrate_twist(r.odom_vw, cal)
        vw = lagged_rows(r.odom_ns, commanded, lag_s, start_twist(name, at_rest))
        for T in windows_s:
            step = int(round(T * 1e9))
            end = min(int(r.odom_ns[-1]), int(r.truth.stamps_ns[-1]))
            ts = np.arange(int(r.odom_ns[0]), end - step, step, dtype=np.int64)
            te = ts + step
            a, b, ok = truth_valid_between(r.truth, ts, te, int(TRUTH_MAX_GAP_S * 1e9))
            tr = relative_xyt(a[ok], b[ok])
            cmd = relative_xyt(commanded_poses(r.odom_ns, vw, ts[ok], cal[3]), commanded_poses(r.odom_ns, vw, te[ok], cal[3]))
            pooled[T].append(tr - cmd)
            turned[T].append(row_integral(r.odom_ns, np.abs(vw[:, 1]), ts[ok], te[ok]))
            if T == WHITE_WINDOW_S:
                moving = moving_time(r.odom_ns, commanded, ts[ok], te[ok])
                out["scale_truth_over_cmd"][name] = _scale_fit(tr, cmd, moving)
    dens: dict[float, np.ndarray] = {}
    for T, parts in pooled.items():
        e = np.vstack(parts)
        st = [robust_stats(e[:, j]) for j in range(3)]
        dens[T] = np.array([s["sigma"] for s in st]) / math.sqrt(T)
        out["windows"][f"{T:g}s"] = {"n": int(len(e)), "sigma_dx_m": st[0]["sigma"], "sigma_dy_m": st[1]["sigma"],
                                     "sigma_dtheta_rad": st[2]["sigma"], "bias_dx_m": st[0]["bias"],
                                     "bias_dtheta_rad": st[2]["bias"], "density_v": float(dens[T][0]),
                                     "density_vy": float(dens[T][1]), "density_w": float(dens[T][2])}
    if not set(ODOM_WINDOWS_S) <= set(dens):
        return out, {}
    t0, t1 = min(ODOM_WINDOWS_S), max(ODOM_WINDOWS_S)
    # residual sigma ~ T^p: p = 0.5 for white twist noise, 1.0 for a per-window constant bias
    p = 0.5 + np.log(dens[t1] / dens[t0]) / math.log(t1 / t0)
    out["sigma_growth_exponent"] = {"dx": float(p[0]), "dy": float(p[1]), "dtheta": float(p[2])}
    w, c = dens[WHITE_WINDOW_S], dens[CORRELATED_WINDOW_S]
    heading = {T: (np.vstack(pooled[T])[:, 2], np.concatenate(turned[T])) for T in (WHITE_WINDOW_S, CORRELATED_WINDOW_S)}
    sigma_w, turn_sigma, infl_w, out["heading_model"] = _heading_model(heading)
    return out, {"sigma_v": float(w[0]), "sigma_vy": float(w[1]), "sigma_w": sigma_w, "turn_sigma": turn_sigma,
                 "inflation": {"odometry_v": float(c[0] / w[0]), "odometry_vy": float(c[1] / w[1]), **infl_w}}


def identify_start_states(raw: RawMrclam, calib: dict[str, tuple[float, float, float, float]],
                          lag_s: float) -> tuple[tuple[str, ...], dict]:
    """(robots at rest when their command stream begins, per-robot report). A log can begin while a
    robot already follows its first command, or before it has started to: over the START_WINDOW_S
    after the first row, the truth's distance and turn are compared with the calibrated, lagged
    commands integrated from each start state (actuator state = the first command, or zero); the
    one with the smaller squared residual, in units of START_TOL, wins; "at rest" needs a margin of
    START_MARGIN (a robot that hardly moves either way keeps the first command, the lag's default).
    On DS6 robots 1, 3 and 4 start at rest (robot1 turns 0.031 rad in its first 0.3 s; cost 6 from
    rest, 72 from its command), robot2's log begins while it turns (17 vs 5), robot5 hardly moves
    (0.5 vs 0.3: a tie, kept moving)."""
    from fleetloc.datasets.mrclam import truth_valid_between

    rest, rep = [], {}
    for name, r in sorted(raw.robots.items()):
        if len(r.odom_ns) < 3 or lag_s <= 0:
            continue
        t0 = int(r.odom_ns[0])
        ts, te = np.array([t0]), np.array([t0 + round(START_WINDOW_S * 1e9)])
        if te[0] > r.odom_ns[-1]:
            continue
        a, b, ok = truth_valid_between(r.truth, ts, te, int(TRUTH_MAX_GAP_S * 1e9))
        if not ok[0]:
            continue
        cal = calib.get(name, (1.0, 1.0, 0.0, 0.0))
        # the lag is causal: the rows up to the first one at or after te decide the motion before te
        k = int(np.searchsorted(r.odom_ns, te[0], side="left")) + 1
        stamps, commanded = r.odom_ns[:k], calibrate_twist(r.odom_vw[:k], cal)
        tr = relative_xyt(a, b)[0]
        cost = {}
        for label, y0 in (("moving", None), ("rest", np.zeros(2))):
            vw = lagged_rows(stamps, commanded, lag_s, y0)
            cmd = relative_xyt(commanded_poses(stamps, vw, ts, cal[3]), commanded_poses(stamps, vw, te, cal[3]))[0]
            cost[label] = float(((math.hypot(tr[0], tr[1]) - math.hypot(cmd[0], cmd[1])) / START_TOL[0]) ** 2
                                + ((tr[2] - cmd[2]) / START_TOL[1]) ** 2)
        at_rest = cost["rest"] + START_MARGIN < cost["moving"]
        rep[name] = {"truth_turn_rad": float(tr[2]), "truth_distance_m": float(math.hypot(tr[0], tr[1])),
                     "cost_rest": cost["rest"], "cost_moving": cost["moving"], "at_rest": at_rest}
        if at_rest:
            rest.append(name)
    return tuple(rest), rep


def _heading_model(heading: dict[float, tuple[np.ndarray, np.ndarray]]) -> tuple[float, float, dict, dict]:
    """(sigma_w [rad/s sqrt(s)], turn_sigma [rad/sqrt(rad)], inflation, report) of the heading noise
    var(dtheta) = sigma_w^2 T + turn_sigma^2 A over a window of T seconds turning A = int |w| dt.

    heading: T -> (heading residuals, A) of the windows of WHITE_WINDOW_S and CORRELATED_WINDOW_S.
    Fit on the white windows: the robust variance (1.4826 MAD)^2 in HEADING_BINS bins of equal counts
    in A, least squares in relative terms (each bin's variance weighted by its inverse); from there
    maximum likelihood over the windows within HEADING_TRIM sigmas; then scaled so the whitened
    residuals e / sqrt(var) have a robust sd of 1 (as every other sigma here is robust). A white
    density alone (turn_sigma 0) is overconfident where the robot turns and underconfident where it
    drives straight (MRCLAM DS6, 2 s windows: whitened sd 2.6 and 0.4). Inflation: the same fit over
    the correlated windows gives each term its own factor, odometry_w = sqrt(sigma_w^2 at 10 s / at
    2 s) and odometry_turn likewise: on DS6 the straight-line heading error is strongly correlated in
    time (a slowly varying bias: 5.0) and the turning error is not (0.96), so one factor for both
    would be overconfident on long straight stretches or overcautious in turns."""

    def robust_sd(z: np.ndarray) -> float:
        return robust_stats(z)["sigma"]

    def fit(T: float) -> tuple[float, float, list, list]:
        e, a = heading[T]
        edges = np.quantile(a, np.linspace(0.0, 1.0, HEADING_BINS + 1))
        rows, var = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (a >= lo) & (a <= hi)
            rows.append([T, float(a[sel].mean())])
            var.append(robust_sd(e[sel]) ** 2)
        rows_, var_ = np.array(rows), np.array(var)
        q0, qa = np.linalg.lstsq(rows_ / var_[:, None], np.ones(len(var_)), rcond=None)[0]
        q0, qa = max(q0, 1e-12), max(qa, 0.0)
        # then maximum likelihood by Fisher scoring (e^2 regressed on (T, A) with weights 1/v^2),
        # over the windows within HEADING_TRIM sigmas of the current model
        x = np.c_[np.full(a.size, T), a]
        for _ in range(30):
            v = x @ np.array([q0, qa])
            keep = np.abs(e) < HEADING_TRIM * np.sqrt(v)
            w = 1.0 / v[keep]
            q0, qa = np.linalg.lstsq(x[keep] * w[:, None], e[keep] ** 2 * w, rcond=None)[0]
            q0, qa = max(q0, 1e-12), max(qa, 0.0)
        scale = robust_sd(e / np.sqrt(q0 * T + qa * a)) ** 2
        return q0 * scale, qa * scale, rows, var

    q0, qa, rows, var = fit(WHITE_WINDOW_S)
    q0c, qac, _, _ = fit(CORRELATED_WINDOW_S)
    e, a = heading[WHITE_WINDOW_S]

    straight, turning = a <= np.quantile(a, 0.3), a >= np.quantile(a, 0.7)
    z, z_white = e / np.sqrt(q0 * WHITE_WINDOW_S + qa * a), e / robust_sd(e)  # this model; a white density
    ec, ac = heading[CORRELATED_WINDOW_S]
    zc = ec / np.sqrt(q0c * CORRELATED_WINDOW_S + qac * ac)
    sc, tc = ac <= np.quantile(ac, 0.3), ac >= np.quantile(ac, 0.7)
    inflation = {"odometry_w": math.sqrt(q0c / q0), "odometry_turn": math.sqrt(qac / qa) if qa > 0 else 1.0}
    rep = {"bins": [{"turned_rad": r[1], "sigma_dtheta_rad": math.sqrt(v)} for r, v in zip(rows, var)],
           "sigma_w": math.sqrt(q0), "turn_sigma": math.sqrt(qa), "correlated_sigma_w": math.sqrt(q0c),
           "correlated_turn_sigma": math.sqrt(qac), "inflation": inflation,
           "whitened_sd_straight": robust_sd(z[straight]), "whitened_sd_turning": robust_sd(z[turning]),
           "white_only_sd_straight": robust_sd(z_white[straight]), "white_only_sd_turning": robust_sd(z_white[turning]),
           "correlated_whitened_sd_straight": robust_sd(zc[sc]), "correlated_whitened_sd_turning": robust_sd(zc[tc])}
    return math.sqrt(q0), math.sqrt(qa), inflation, rep


def _subjects_seen(raw: RawMrclam, name: str) -> list[int | None]:
    """The MRCLAM subject number observer `name` measured in each of its measurement rows; None for an
    unknown barcode, the observer itself or a subject without truth."""
    from fleetloc.datasets.mrclam import subject_name

    subjects: list[int | None] = []
    for barcode in raw.robots[name].meas[:, 0]:
        subject = raw.barcode_to_subject.get(int(barcode))
        target = subject_name(subject) if subject is not None else None
        known = target is not None and target != name and (target in raw.robots or target in raw.landmarks)
        subjects.append(subject if known else None)
    return subjects


def _targets_seen(raw: RawMrclam, name: str, stamps_ns: np.ndarray,
                  subjects: list[int | None] | None = None) -> tuple[np.ndarray, np.ndarray, list[int | None]]:
    """The truth of what observer `name` measured in each of its measurement rows, at `stamps_ns` (one
    per row): (q (N, 2): the target's position in the observer's body frame [m] from both Vicon
    trajectories (a landmark's surveyed position), ok (N,), subject (N,): _subjects_seen, computed here
    unless given). ok is False where the subject is None or either truth has a gap > TRUTH_MAX_GAP_S
    at the stamp."""
    from fleetloc.datasets.mrclam import interpolate_truth, subject_name

    gap = int(TRUTH_MAX_GAP_S * 1e9)
    r = raw.robots[name]
    p, ok = interpolate_truth(r.truth, stamps_ns, gap)
    if subjects is None:
        subjects = _subjects_seen(raw, name)
    n = len(subjects)
    txy = np.zeros((n, 2))
    ok = ok & np.array([s is not None for s in subjects], dtype=bool)
    for subject in set(subjects) - {None}:
        sel = np.array([s == subject for s in subjects])
        target = subject_name(subject)
        if target in raw.robots:
            q, okq = interpolate_truth(raw.robots[target].truth, stamps_ns[sel], gap)
            txy[sel], ok[sel] = q[:, :2], ok[sel] & okq
        else:
            txy[sel] = raw.landmarks[target][:2]
    return relative_xyt(p, np.c_[txy, np.zeros(n)])[:, :2], ok, subjects


def _range_bearing_residuals(raw: RawMrclam, latency_s: float = 0.0) -> dict[tuple[str, str], np.ndarray]:
    """(observer, target_kind) -> (N, 6) rows of (measured range [m], range residual [m], bearing
    residual [rad], stamp [s from the first measurement], target subject number, measured bearing
    [rad]), in stamp order per observer; the truth is taken at each stamp less `latency_s` [s] (when
    the image was taken)."""
    from fleetloc.datasets.mrclam import subject_name

    out: dict[tuple[str, str], list] = {}
    t_first = min(int(r.meas_ns[0]) for r in raw.robots.values() if len(r.meas_ns))
    shift = round(latency_s * 1e9)
    for name, r in raw.robots.items():
        if not len(r.meas_ns):
            continue
        rel, ok, subjects = _targets_seen(raw, name, r.meas_ns - shift)
        for i, (_, rng, brg) in enumerate(r.meas):
            if not ok[i]:
                continue
            kind = "robot" if subject_name(subjects[i]) in raw.robots else "landmark"
            res = (rng, rng - math.hypot(rel[i, 0], rel[i, 1]), float(wrap(brg - math.atan2(rel[i, 1], rel[i, 0]))),
                   (int(r.meas_ns[i]) - t_first) * 1e-9, float(subjects[i]), brg)
            out.setdefault((name, kind), []).append(res)
    return {k: np.array(v) for k, v in out.items()}


def measurement_latency(raw: RawMrclam) -> tuple[float, dict]:
    """(latency [s], report): how long before its stamp a camera's image is taken. A target's true
    bearing changes at rate bdot [rad/s] (the observer turning, either robot moving), so an image
    taken `latency` before its stamp reads b(t - latency) = b(t) - latency * bdot: the bearing
    residual against the truth at the stamp is c_observer - latency * bdot. Fitted by Huber IRLS
    (huber_lstsq) with one intercept per observer (its bearing bias) and a common latency, over every
    measurement of a known subject whose truth is there within LATENCY_RATE_SPAN_S / 2 of the stamp
    (bdot by central difference of the truth), gross residuals (> GROSS_BEARING_RAD) left out. Per
    observer too, as a check (report["per_observer_s"]): on DS6 31-37 ms each, 33 ms pooled (on its
    first half alone 22-40 ms, 32 ms pooled)."""
    half = round(LATENCY_RATE_SPAN_S * 1e9 / 2)
    names = sorted(raw.robots)
    obs_col, y, rate = [], [], []
    for j, name in enumerate(names):
        r = raw.robots[name]
        if not len(r.meas_ns):
            continue
        subjects = _subjects_seen(raw, name)
        seen = [_targets_seen(raw, name, r.meas_ns + dt, subjects) for dt in (-half, 0, half)]
        ok = seen[0][1] & seen[1][1] & seen[2][1]
        before, at, after = (np.arctan2(q[:, 1], q[:, 0]) for q, _, _ in seen)
        res = wrap(r.meas[:, 2] - at)
        keep = ok & (np.abs(res) < GROSS_BEARING_RAD)
        obs_col.append(np.full(int(keep.sum()), j))
        y.append(res[keep])
        rate.append(wrap(after - before)[keep] / LATENCY_RATE_SPAN_S)
    col, y_all, rate_all = np.concatenate(obs_col), np.concatenate(y), np.concatenate(rate)
    onehot = (col[:, None] == np.arange(len(names))[None, :]).astype(float)
    used = onehot.any(axis=0)
    coef, sigma = huber_lstsq(np.c_[onehot[:, used], -rate_all], y_all)
    per = {}
    for j, name in enumerate(names):
        sel = col == j
        if sel.sum() > 50:
            per[name] = float(huber_lstsq(np.c_[np.ones(sel.sum()), -rate_all[sel]], y_all[sel])[0][1])
    biases = dict(zip([n for n, u in zip(names, used) if u], (float(c) for c in coef[:-1])))
    return float(coef[-1]), {"latency_s": float(coef[-1]), "per_observer_s": per, "bearing_bias_rad": biases,
                             "n": int(len(y_all)), "bearing_sigma_rad": sigma}


def huber_lstsq(a: np.ndarray, y: np.ndarray, k: float = 1.345, iterations: int = 20) -> tuple[np.ndarray, float]:
    """Huber IRLS fit of y ~ a @ coef: (coef, sigma = 1.4826 MAD of the residual it leaves)."""
    w = np.ones_like(y)
    for _ in range(iterations):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)[0]
        res = y - a @ coef
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(res - np.median(res))))
        u = np.abs(res) / max(k * sigma, 1e-12)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
    return coef, sigma


def bearing_poly(rows: np.ndarray, degree: int) -> tuple[tuple[float, ...], float]:
    """(c_0 .. c_degree, sigma) of bearing residual = sum_k c_k b^k in the measured bearing b [rad]:
    Huber IRLS over the residuals that are not gross; sigma = 1.4826 MAD of what it leaves.
    Degree 1 is a bias and a field-of-view scale, 3 adds a lens's bend."""
    keep = np.abs(rows[:, 2]) < GROSS_BEARING_RAD
    x, y = rows[keep, 5], rows[keep, 2]
    coef, sigma = huber_lstsq(np.vander(x, degree + 1, increasing=True), y)
    return tuple(float(c) for c in coef), sigma


def range_depth_fit(rows: np.ndarray, bearing_rad: np.ndarray) -> tuple[float, float, float]:
    """(bias, scale, axis) of a camera that reports depth along an optical axis at `axis` [rad]:
    measured = bias + scale * range * cos(bearing - axis), with range = measured - residual (the
    truth) and bearing the corrected measured bearing. As scale cos(b - axis) = A cos b + B sin b
    with (A, B) = scale (cos axis, sin axis), the fit is linear in (bias, A, B): Huber IRLS over
    the rows that the pure depth model (range cos b) does not call gross."""
    measured = rows[:, 0]
    truth = measured - rows[:, 1]
    keep = np.abs(measured - truth * np.cos(bearing_rad)) < GROSS_RANGE_M
    a = np.c_[np.ones(int(keep.sum())), truth[keep] * np.cos(bearing_rad[keep]),
              truth[keep] * np.sin(bearing_rad[keep])]
    (bias, ca, sa), _ = huber_lstsq(a, measured[keep])
    return float(bias), float(math.hypot(ca, sa)), float(math.atan2(sa, ca))


def _rb_model(rows: np.ndarray) -> tuple[RangeBearingNoise, dict, np.ndarray]:
    """The camera model of (N, 6) residual rows (see _range_bearing_residuals) and the rows with
    the residuals it leaves (column 0: the corrected range, 1 and 2: its range and bearing residuals).

    Bearing: bias = median, sigma = 1.4826 MAD; or a bias line in the measured bearing (bearing_poly,
    degree 1) where it cuts the robust sigma below BEARING_LINE_GAIN times that; or a cubic (degree
    3) where it cuts the sigma of the model chosen so far below BEARING_CURVE_GAIN times that.
    Range: bias = median, sigma = 1.4826 MAD, or the depth model (range_depth_fit) where it cuts
    the robust sigma of the corrected range below RANGE_DEPTH_GAIN times that."""
    r, b = robust_stats(rows[:, 1]), robust_stats(rows[:, 2])
    (bias, scale), sigma = bearing_poly(rows, 1)
    (c0, c1, c2, c3), sigma3 = bearing_poly(rows, 3)
    rep_line = {"bearing_line_bias_rad": bias, "bearing_line_scale": scale, "bearing_line_sigma_rad": sigma,
                "bearing_cubic_rad": [c0, c1, c2, c3], "bearing_cubic_sigma_rad": sigma3}
    if sigma < BEARING_LINE_GAIN * b["sigma"]:
        b = {**b, "bias": bias, "sigma": sigma}
    else:
        scale = 0.0
    curve = (0.0, 0.0)
    if sigma3 < BEARING_CURVE_GAIN * b["sigma"]:
        b, scale, curve = {**b, "bias": c0, "sigma": sigma3}, c1, (c2, c3)
    probe = RangeBearingNoise(1.0, r["bias"], 1.0, b["bias"], bearing_scale=scale, bearing_curve=curve)
    bearing = np.array([probe.true_bearing(x) for x in rows[:, 5]])
    truth = rows[:, 0] - rows[:, 1]
    d_bias, d_scale, d_axis = range_depth_fit(rows, bearing)
    depth = replace(probe, range_bias_m=d_bias, range_is_depth=True, range_scale=d_scale, range_axis_rad=d_axis)
    d_range = np.array([depth.true_range(m, x) for m, x in zip(rows[:, 0], bearing)])
    d_stats = robust_stats(d_range[np.isfinite(d_range)] - truth[np.isfinite(d_range)])
    rep_depth = {"depth_bias_m": d_bias, "depth_scale": d_scale, "depth_axis_rad": d_axis,
                 "depth_sigma_range_m": d_stats["sigma"], "constant_bias_sigma_range_m": r["sigma"]}
    model = replace(probe, sigma_range_m=max(r["sigma"], 1e-3), sigma_bearing_rad=max(b["sigma"], 1e-4), n=r["n"])
    if d_stats["sigma"] < RANGE_DEPTH_GAIN * r["sigma"]:
        model = replace(depth, sigma_range_m=max(d_stats["sigma"], 1e-3), sigma_bearing_rad=model.sigma_bearing_rad,
                        n=r["n"])
    left = rows.copy()
    left[:, 0] = [model.true_range(m, x) for m, x in zip(rows[:, 0], bearing)]
    left[:, 1] = left[:, 0] - truth
    left[:, 2] = rows[:, 2] - (rows[:, 5] - bearing) + b["bias"]  # what the model leaves, bias kept
    left = left[np.isfinite(left[:, 0])]
    rep = {"n": r["n"], "range_bias_m": model.range_bias_m, "sigma_range_m": model.sigma_range_m,
           "range_is_depth": model.range_is_depth, "range_scale": model.range_scale,
           "range_axis_rad": model.range_axis_rad,
           "bearing_bias_rad": b["bias"], "sigma_bearing_rad": b["sigma"],
           "gross_range_fraction": float(np.mean(np.abs(left[:, 1]) > GROSS_RANGE_M)),
           "gross_bearing_fraction": float(np.mean(np.abs(rows[:, 2]) > GROSS_BEARING_RAD)),
           "sigma_range_by_range_m": {f"{lo}-{hi}": robust_stats(left[(left[:, 0] >= lo) & (left[:, 0] < hi), 1])["sigma"]
                                      for lo, hi in ((0, 2), (2, 4), (4, 10))}}
    rep.update(rep_line, bearing_scale=scale, bearing_curve=list(curve), **rep_depth)
    return model, rep, left


def lag1_correlation(rows: np.ndarray) -> tuple[float, float]:
    """Lag-1 correlation of (range, bearing) residuals between consecutive measurements of the same
    target by the same observer less than LAG1_MAX_S apart (residuals robustly standardised and
    clipped at 3 sigma so gross outliers do not dominate)."""
    out = []
    for col in (1, 2):
        z = (rows[:, col] - np.median(rows[:, col])) / max(MAD_TO_SIGMA * np.median(np.abs(rows[:, col] - np.median(rows[:, col]))), 1e-12)
        z = np.clip(z, -3, 3)
        pairs = []
        for tgt in np.unique(rows[:, 4]):
            sel = np.flatnonzero(rows[:, 4] == tgt)
            ok = np.diff(rows[sel, 3]) < LAG1_MAX_S
            pairs.append(np.c_[z[sel[:-1][ok]], z[sel[1:][ok]]])
        v = np.vstack(pairs)
        out.append(float(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) if len(v) > 10 else 0.0)
    return out[0], out[1]


def ar1_factor(rho: float) -> float:
    """Sigma inflation that gives independent factors the information of AR(1)-correlated ones:
    the variance of a mean of many AR(1) samples is (1 + rho) / (1 - rho) times the white one."""
    rho = min(max(rho, 0.0), 0.99)
    return math.sqrt((1 + rho) / (1 - rho))


def _calibration(report: dict) -> dict[str, tuple[float, float, float, float]]:
    """robot -> (forward, turn, turn_bias_radps, direction_rad) from an _odometry_report's fits."""
    fields = ("forward", "turn", "turn_bias_radps", "direction_rad")
    return {name: tuple(sc[k] for k in fields) for name, sc in report["scale_truth_over_cmd"].items()
            if all(math.isfinite(sc[k]) for k in fields)}


def identify(dataset_dir: str | Path, until_s: float | None = None,
             latency_s: float | None = None) -> tuple[NoiseParams, dict]:
    """Identify NoiseParams from an MRCLAM directory (or "sample:mrclam6") against its Vicon truth;
    with `until_s`, from the first until_s seconds only (for a held-out check); with `latency_s`, that
    camera latency instead of the identified one (0.0: the camera models at the logged stamps)."""
    from fleetloc.datasets.mrclam import read_raw, truncate_raw

    raw = read_raw(dataset_dir)
    if until_s is not None:
        start = min(int(r.odom_ns[0]) for r in raw.robots.values() if len(r.odom_ns))
        raw = truncate_raw(raw, start + round(until_s * 1e9))
    # per actuator lag on the grid: the calibration from the lagged raw commands and the turn residual
    # it leaves; the lag with the smallest one; then the noise densities on the calibrated commands
    lag_search = {}
    for lag in ACTUATOR_LAG_GRID_S:
        uncalibrated, _ = _odometry_report(raw, lag_s=lag, windows_s=(WHITE_WINDOW_S,))
        calib = _calibration(uncalibrated)
        rep, _ = _odometry_report(raw, calib, lag, windows_s=(WHITE_WINDOW_S,))
        lag_search[lag] = (rep["windows"][f"{WHITE_WINDOW_S:g}s"]["sigma_dtheta_rad"], uncalibrated, calib)
    lag = min(lag_search, key=lambda k: lag_search[k][0])
    _, uncalibrated, calib = lag_search[lag]
    # the start states need the lag and calibration; those are fitted over the whole run, where a
    # robot's first second barely counts, so they are not fitted again
    rest, rest_rep = identify_start_states(raw, calib, lag)
    odo_rep, odo = _odometry_report(raw, calib, lag, at_rest=rest)
    odo_rep["start_state"] = rest_rep
    odo_rep["uncalibrated"] = uncalibrated
    odo_rep["actuator_lag_search"] = {f"{k:g}": v[0] for k, v in lag_search.items()}
    latency, latency_rep = measurement_latency(raw)
    if latency_s is not None:
        latency = latency_s
    latency_rep["applied_s"] = latency  # the fitted one, unless `latency_s` overrides it
    res = _range_bearing_residuals(raw, latency)
    per, rb_rep, left = [], {}, {}
    for (obs, kind) in sorted(res):
        model, rep, left[(obs, kind)] = _rb_model(res[(obs, kind)])  # correlations: what the model leaves
        per.append((obs, kind, model))
        rb_rep[f"{obs}/{kind}"] = rep
    pooled = {}
    inflation = dict(odo["inflation"])
    for kind in ("robot", "landmark"):
        rows = [v for (o, k), v in res.items() if k == kind]
        pooled[kind], rb_rep[f"all/{kind}"], _ = _rb_model(np.vstack(rows))
        rho_r, rho_b = zip(*(lag1_correlation(v) for (o, k), v in left.items() if k == kind))
        rho_r, rho_b = float(np.mean(rho_r)), float(np.mean(rho_b))
        rb_rep[f"all/{kind}"]["lag1_rho_range"], rb_rep[f"all/{kind}"]["lag1_rho_bearing"] = rho_r, rho_b
        inflation[f"{kind}_range"], inflation[f"{kind}_bearing"] = ar1_factor(rho_r), ar1_factor(rho_b)
    report = {"source": raw.source, "odometry": odo_rep, "range_bearing": rb_rep,
              "malformed_rows": [str(i) for i in raw.issues], "repeated_stamps": raw.repeated_stamps,
              "method": "robust: bias = median, sigma = 1.4826*MAD; truth gaps > 0.1 s skipped",
              "inflation": inflation, "measurement_latency": latency_rep}
    params = NoiseParams(odo["sigma_v"], odo["sigma_vy"], odo["sigma_w"], pooled["robot"], pooled["landmark"],
                         tuple(per), tuple((n, *c) for n, c in sorted(calib.items())),
                         tuple(sorted(inflation.items())), actuator_lag_s=lag, report=report,
                         odom_turn_sigma=odo["turn_sigma"], start_at_rest=rest, measurement_latency_s=latency)
    return params, report
