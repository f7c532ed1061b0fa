"""Identification of the MRCLAM noise models (datasets.mrclam_noise.NoiseParams) from the data against
the Vicon ground truth. The odometry fits are in datasets.mrclam_odometry_fit, the camera fits in
datasets.mrclam_camera_fit.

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
densities are identified on the calibrated commands. (The median of the per-window ratios would
leave the calibrated odometry 2-5% long in distance and 2-7% short in turn over the run: slow
windows weigh as much as fast ones.)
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

Heading noise grows with the angle turned (`mrclam_odometry_fit._heading_model`): var(dtheta) = sigma_w^2 T +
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

import math
from pathlib import Path

import numpy as np

from fleetloc.datasets.mrclam import read_raw, truncate_raw
from fleetloc.datasets.mrclam_camera_fit import ar1_factor, camera_model, lag1_correlation, measurement_latency, range_bearing_residuals
from fleetloc.datasets.mrclam_noise import NoiseParams
from fleetloc.datasets.mrclam_odometry_fit import ACTUATOR_LAG_GRID_S, WHITE_WINDOW_S, identify_start_states, odometry_report


def _calibration(report: dict) -> dict[str, tuple[float, float, float, float]]:
    """robot -> (forward, turn, turn_bias_radps, direction_rad) from an odometry_report's fits."""
    fields = ("forward", "turn", "turn_bias_radps", "direction_rad")
    return {name: tuple(sc[k] for k in fields) for name, sc in report["scale_truth_over_cmd"].items()
            if all(math.isfinite(sc[k]) for k in fields)}


def identify(dataset_dir: str | Path, until_s: float | None = None,
             latency_s: float | None = None) -> tuple[NoiseParams, dict]:
    """Identify NoiseParams from an MRCLAM directory (or "sample:mrclam6") against its Vicon truth;
    with `until_s`, from the first until_s seconds only (for a held-out check); with `latency_s`, that
    camera latency instead of the identified one (0.0: the camera models at the logged stamps)."""
    raw = read_raw(dataset_dir)
    if until_s is not None:
        start = min(int(r.odom_ns[0]) for r in raw.robots.values() if len(r.odom_ns))
        raw = truncate_raw(raw, start + round(until_s * 1e9))
    # per actuator lag on the grid: the calibration from the lagged raw commands and the turn residual
    # it leaves; the lag with the smallest one; then the noise densities on the calibrated commands
    lag_search = {}
    for lag in ACTUATOR_LAG_GRID_S:
        uncalibrated, _ = odometry_report(raw, lag_s=lag, windows_s=(WHITE_WINDOW_S,))
        calib = _calibration(uncalibrated)
        rep, _ = odometry_report(raw, calib, lag, windows_s=(WHITE_WINDOW_S,))
        lag_search[lag] = (rep["windows"][f"{WHITE_WINDOW_S:g}s"]["sigma_dtheta_rad"], uncalibrated, calib)
    lag = min(lag_search, key=lambda k: lag_search[k][0])
    _, uncalibrated, calib = lag_search[lag]
    # the start states need the lag and calibration; those are fitted over the whole run, where a
    # robot's first second barely counts, so they are not fitted again
    rest, rest_rep = identify_start_states(raw, calib, lag)
    odo_rep, odo = odometry_report(raw, calib, lag, at_rest=rest)
    odo_rep["start_state"] = rest_rep
    odo_rep["uncalibrated"] = uncalibrated
    odo_rep["actuator_lag_search"] = {f"{k:g}": v[0] for k, v in lag_search.items()}
    latency, latency_rep = measurement_latency(raw)
    if latency_s is not None:
        latency = latency_s
    latency_rep["applied_s"] = latency  # the fitted one, unless `latency_s` overrides it
    res = range_bearing_residuals(raw, latency)
    per, rb_rep, left = [], {}, {}
    for (obs, kind) in sorted(res):
        model, rep, left[(obs, kind)] = camera_model(res[(obs, kind)])  # correlations: what the model leaves
        per.append((obs, kind, model))
        rb_rep[f"{obs}/{kind}"] = rep
    pooled = {}
    inflation = dict(odo["inflation"])
    for kind in ("robot", "landmark"):
        rows = [v for (o, k), v in res.items() if k == kind]
        pooled[kind], rb_rep[f"all/{kind}"], _ = camera_model(np.vstack(rows))
        rho_r, rho_b = zip(*(lag1_correlation(v) for (o, k), v in left.items() if k == kind))
        rho_r, rho_b = float(np.mean(rho_r)), float(np.mean(rho_b))
        rb_rep[f"all/{kind}"]["lag1_rho_range"], rb_rep[f"all/{kind}"]["lag1_rho_bearing"] = rho_r, rho_b
        inflation[f"{kind}_range"], inflation[f"{kind}_bearing"] = ar1_factor(rho_r), ar1_factor(rho_b)
    # the folder name, not the path: the committed JSON must be the same on every checkout
    report = {"source": Path(raw.source).name, "odometry": odo_rep, "range_bearing": rb_rep,
              "malformed_rows": [str(i) for i in raw.issues], "repeated_stamps": raw.repeated_stamps,
              "method": "robust: bias = median, sigma = 1.4826*MAD; truth gaps > 0.1 s skipped",
              "inflation": inflation, "measurement_latency": latency_rep}
    params = NoiseParams(odo["sigma_v"], odo["sigma_vy"], odo["sigma_w"], pooled["robot"], pooled["landmark"],
                         tuple(per), tuple((n, *c) for n, c in sorted(calib.items())),
                         tuple(sorted(inflation.items())), actuator_lag_s=lag, report=report,
                         odom_turn_sigma=odo["turn_sigma"], start_at_rest=rest, measurement_latency_s=latency)
    return params, report
