"""Identify the MRCLAM noise models from the data against Vicon truth and write them as JSON.

    python -m fleetloc.tools.identify_mrclam_noise [DATASET_DIR] --out datasets/noise/mrclam6.json

The method is described in fleetloc.datasets.mrclam_identify.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fleetloc.datasets.mrclam_identify import identify
from fleetloc.datasets.mrclam_odometry_fit import START_WINDOW_S
from fleetloc.tools.commands import DATA_DEFAULT_HELP, MRCLAM_DS6, Parser, data_default, run_parsed



def summary(report: dict) -> str:
    """A readable table of the identified numbers."""
    lines = ["odometry (pooled over robots): residual of truth vs commanded motion over windows"]
    lines.append(f"  {'window':>6} {'n':>5} {'sig_dx m':>9} {'sig_dy m':>9} {'sig_dth':>8} "
                 f"{'dens_v':>7} {'dens_vy':>7} {'dens_w':>7}")
    for w, r in report["odometry"]["windows"].items():
        lines.append(f"  {w:>6} {r['n']:5d} {r['sigma_dx_m']:9.4f} {r['sigma_dy_m']:9.4f} {r['sigma_dtheta_rad']:8.4f} "
                     f"{r['density_v']:7.4f} {r['density_vy']:7.4f} {r['density_w']:7.4f}")
    g = report["odometry"]["sigma_growth_exponent"]
    lines.append(f"  sigma ~ T^p: p_dx {g['dx']:.2f} p_dy {g['dy']:.2f} p_dtheta {g['dtheta']:.2f} (0.5 = white noise)")
    lines.append("  scale truth/commanded: " + ", ".join(
        f"{k} fwd {v['forward']:.3f} turn {v['turn']:.3f}" for k, v in report["odometry"]["scale_truth_over_cmd"].items()))
    lines.append(f"  start state (first {START_WINDOW_S:g} s: truth turn, cost from rest / moving): " + ", ".join(
        f"{k} {v['truth_turn_rad']:+.3f} rad {v['cost_rest']:.1f}/{v['cost_moving']:.1f} -> {'rest' if v['at_rest'] else 'moving'}"
        for k, v in report["odometry"].get("start_state", {}).items()))
    lat = report.get("measurement_latency")
    if lat:
        lines.append(f"camera latency (image before stamp): {1000 * lat['latency_s']:.1f} ms pooled over {lat['n']} "
                     "measurements; per observer " + ", ".join(f"{k} {1000 * v:.0f}" for k, v in lat["per_observer_s"].items()))
    lines.append("range-bearing: residual = corrected - truth-predicted (sigma = 1.4826 MAD); depth model: "
                 "measured = bias + scale r cos(bearing - axis), r_sig0 = sigma of a constant bias alone; "
                 "bend: the bearing response is a cubic in the bearing")
    lines.append(f"  {'observer/target':<16} {'n':>5} {'depth':>5} {'scale':>6} {'axis':>7} {'r_bias m':>9} "
                 f"{'r_sig m':>8} {'r_sig0 m':>8} {'b_bias rad':>10} {'b_sig rad':>9} {'bend':>4} {'gross>0.5m':>10}")
    for k, r in report["range_bearing"].items():
        lines.append(f"  {k:<16} {r['n']:5d} {'yes' if r['range_is_depth'] else 'no':>5} {r['range_scale']:6.3f} "
                     f"{r['range_axis_rad']:7.3f} {r['range_bias_m']:9.4f} {r['sigma_range_m']:8.4f} "
                     f"{r['constant_bias_sigma_range_m']:8.4f} {r['bearing_bias_rad']:10.4f} "
                     f"{r['sigma_bearing_rad']:9.4f} {'yes' if any(r.get('bearing_curve', ())) else 'no':>4} "
                     f"{r['gross_range_fraction']:10.3f}")
    if report["malformed_rows"]:
        lines.append(f"malformed rows skipped: {len(report['malformed_rows'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m fleetloc.tools.identify_mrclam_noise", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset_dir", nargs="?", default=None,
                    help=f"MRCLAM dataset directory or sample:mrclam6 (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    ap.add_argument("--out", type=Path, help="write the NoiseParams JSON here (default: print the summary only)")
    ap.set_defaults(func=_run)
    return run_parsed(ap.parse_args(argv))  # bad input: one line, exit status 2 (as every fleetloc command)


def _run(args: argparse.Namespace) -> int:
    args.dataset_dir = args.dataset_dir or data_default(MRCLAM_DS6)
    params, report = identify(args.dataset_dir)
    print(summary(report))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(params.to_json())
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
