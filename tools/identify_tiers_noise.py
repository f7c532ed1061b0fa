"""Identify the TIERS noise model (UWB range bias and sigma, odometry calibration and noise density)
from the data against its mocap truth, print a summary and write it as JSON.

    python -m fleetloc.tools.identify_tiers_noise [PYFG_FILE] --out datasets/noise/tiers.json

The method is described in fleetloc.datasets.tiers_identify (`identify_noise`); the loader
(datasets.tiers.load_tiers) reads datasets/noise/tiers.json by default.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fleetloc.datasets.tiers_identify import identify_noise
from fleetloc.datasets.tiers_noise import CLOCKS
from fleetloc.factors.errors import FleetlocError, one_line
from fleetloc.tools.commands import DATA_DEFAULT_HELP, TIERS_PYFG, Parser, data_default, run_parsed

METHOD = ("range: residual = range - |p_a - p_b| with the mocap truth linear in (x, y) at the range stamp; bias = median, "
          "sigma = 1.4826 MAD, per pair and per kind. odometry (per robot): composed odometry vs the truth's relative pose "
          "over windows of 1, 2, 5, 10 s starting every W/2, in the window start's body frame; calibration by least "
          "squares (distance scale, mocap-body yaw and lever arm over 2 s windows, turn scale over 10 s), each term applied "
          "if > 3 standard errors and non-negligible; then the density q of v(W) = q W + c (v = (1.4826 MAD)^2 per "
          "component, non-negative least squares) on the calibrated odometry; per step cov = diag(q) dt. The mocap "
          "glitches are removed from the truth first. Details: fleetloc.datasets.tiers_identify.")


def summary(report: dict) -> str:
    """A readable table of the identified numbers."""
    rng = report["range"]
    lines = [f"range (sigma = 1.4826 MAD; used: {rng['used']}; z = pair vs kind sigma in standard errors; "
             "*kind = all pairs of a kind)",
             f"  {'pair':<9} {'n':>5} {'bias m':>8} {'sigma m':>8} {'rms m':>7} {'max m':>6} {'file sd':>7} {'z':>6} "
             f"{'rho1':>5} {'Hz':>5} {'corr x':>6}"]
    for k, e in list(rng["per_pair"].items()) + [(f"*{k}", e) for k, e in rng["per_kind"].items()]:
        z = rng["z_pair_vs_kind"].get(k, math.nan)
        lines.append(f"  {k:<9} {e['n']:5d} {e['bias_m']:8.4f} {e['sigma_m']:8.4f} {e['rms_about_bias_m']:7.4f} "
                     f"{e['max_abs_m']:6.3f} {e['file_sigma_m']:7.4f} {z:6.1f} {e['lag1_rho']:5.2f} "
                     f"{e['rate_hz']:5.1f} {e['correlation_inflation']:6.2f}")
    corr = "; ".join(f"{k} c {v['c']:.2f} tau {v['tau_s']:.2f} s" for k, v in rng["correlation"].items())
    lines.append(f"  (rho1: correlation of consecutive residuals of a pair; correlation rho(dt) = c exp(-dt/tau): {corr}; "
                 "corr x: the sigma inflation that implies for independent factors at the pair's rate; applied by "
                 "default, --noise correlated)")
    odo = report["odometry"]["per_robot"]
    lines.append(f"odometry (clock: {report['clock']}): calibration truth <- odometry (+- se; * = applied): distance "
                 "scale, turn scale, mount yaw and lever arm of the mocap body in the odometry frame")
    lines.append(f"  {'robot':<5} {'scale':>15} {'turn':>15} {'yaw rad':>16} {'lever x, y m':>22}")
    for r, o in odo.items():
        f, on = o["fit"], o["applied"]
        cells = [f"{f[k]:{fmt}}+-{f[k + '_se']:.4f}{'*' if on[k] else ' '}"
                 for k, fmt in (("scale_forward", ".4f"), ("scale_turn", ".4f"), ("mount_yaw_rad", "+.4f"))]
        lines.append(f"  {r:<5} {cells[0]:>15} {cells[1]:>15} {cells[2]:>16} {f['mount_xy_m'][0]:+.3f}, "
                     f"{f['mount_xy_m'][1]:+.3f}+-{f['mount_xy_m_se']:.3f}{'*' if on['mount_xy_m'] else ' '}")
    lines.append("  density q of v(W) = q W + c on the calibrated odometry (v: robust variance of the window residual "
                 "in the start frame), and the part c that does not grow with W")
    lines.append(f"  {'robot':<5} {'qx m2/s':>9} {'qy m2/s':>9} {'qth rad2/s':>10}   {'cx m2':>8} {'cy m2':>8} {'cth rad2':>8}")
    for r, o in odo.items():
        lines.append(f"  {r:<5} " + " ".join(f"{x:9.2e}" for x in o["density"][:2]) + f" {o['density'][2]:10.2e}   "
                     + " ".join(f"{x:8.1e}" for x in o["endpoint_var"]))
    lines.append("  v(W) / W (x, y m2/s, th rad2/s; constant for a pure random walk), xy rms m calibrated / uncalibrated")
    for r, o in odo.items():
        lines.append(f"  {r:<5} " + "  ".join(
            f"{w:>3}: " + " ".join(f"{x:7.1e}" for x in v["var_over_W"]) + f" {v['rms_xy_m']:.3f}/{v['rms_xy_uncalibrated_m']:.3f}"
            for w, v in o["windows"].items()))
    lines.append("  per-step residual sd (x m, y m, th rad) of the raw odometry: vertex clock against the raw truth / "
                 "vertex clock, mocap glitches dropped / edge clock, glitches dropped")
    for r, o in odo.items():
        lines.append(f"  {r:<5} " + "  /  ".join(" ".join(f"{x:.4f}" for x in v) for v in o["step_residual_sd"].values()))
    if report["malformed_rows"]:
        lines.append(f"malformed rows skipped: {len(report['malformed_rows'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m fleetloc.tools.identify_tiers_noise", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pyfg", nargs="?", default=None,
                    help=f"the TIERS .pyfg file (default {TIERS_PYFG}, {DATA_DEFAULT_HELP})")
    ap.add_argument("--clock", choices=CLOCKS, default="edge",
                    help="odometry interval clock: the EDGE_SE2 stamps (default) or the poses' (vertex) stamps")
    ap.add_argument("--out", type=Path, help="write the noise JSON here (default: print the summary only)")
    ap.set_defaults(func=_run)
    return run_parsed(ap.parse_args(argv))  # bad input: one line, exit status 2 (as every fleetloc command)


def _run(args: argparse.Namespace) -> int:
    path = args.pyfg or data_default(TIERS_PYFG)
    try:
        _, report = identify_noise(path, clock=args.clock)
    except ValueError as exc:  # an unreadable or empty file: named in the message
        raise FleetlocError(one_line(exc)) from exc
    report = {"data_file": report["data_file"], "method": METHOD, "notes": NOTES, **report}
    print(summary(report))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


NOTES = [  # what the numbers say, for the reader of the JSON
    "Ranges per pair: the pairs' sigmas (0.036-0.052 m) differ by up to 5 standard errors from their kind's while the two "
    "kinds agree (0.044 / 0.045 m). The file's ranges are already calibrated and outlier-trimmed by the CORA conversion "
    "(biases < 3 mm, no residual beyond 0.1 m, its variances = the per-pair rms^2): the rms is ~12 % below the MAD "
    "sigma (a trimmed, lighter-tailed distribution), so the MAD sigma used is slightly conservative.",
    "Odometry clock 'edge': the EDGE_SE2 stamps are the odometry messages' own 20 Hz stamps; the vertices are the mocap "
    "samples nearest to them (16 ms off typically, up to 0.27 s at mocap dropouts). The edge clock leaves a 2-4x smaller "
    "per-step residual.",
    "Calibration: the odometry is 2-3 % short in distance on every robot, and the mocap body sits 1.6-6.2 cm from the "
    "odometry frame's origin, rotated by -0.016..+0.056 rad (robot C drives 3.2 deg off its mocap heading): calibrated, "
    "the 10 s window xy residual falls from 3.3-7.8 cm to 0.8-1.9 cm. Turn scale 0.9987 / 0.9975 / 0.9971 on A / B / C "
    "and D's mount yaw 0.51 +- 0.25 deg are applied (each beyond its standard error, and each replicates when fitted on "
    "the file's two halves apart); D's turn scale (0.9995) is not.",
    "Robot D's per-step heading residual (0.045 rad against the raw vertices, 0.008 for the others) is its mocap: 11 "
    "frames where the rigid body flips to a second solution 0.5-0.64 rad and ~7 cm off; without them it is 0.005 rad "
    "(vertex clock) and 0.0035 rad (edge clock).",
    "The file's odometry covariance (sd 1 cm, 1 cm, 5 mrad per 50 ms step) is 170-3000x the identified variance.",
    "Ranges are correlated in time: rho(dt) = c exp(-dt / tau) with c 0.47 / 0.54 and tau 1.7 / 1.5 s (robot / anchor "
    "pairs), far slower than an AR(1) of the lag-1 correlation (0.26-0.62 per sample). Factors treating them as "
    "independent are overconfident by 2.8-4.2x in sigma at the pairs' 4.6-10.6 Hz, which the default noise model "
    "(correlated, TiersNoise.correlated) applies to each pair's sigma; 'white' keeps the identified ones. With the "
    "lag-1 AR(1) factor (1.3-2.1x) every fused method's NEES was about 2.2 in landmarks mode.",
]


if __name__ == "__main__":
    raise SystemExit(main())
