"""`fleetloc bench scale`: what one server costs as the fleet grows, as a curve over fleet sizes.

For each N of --robots, one after the other:
  1. a live run of `fleetloc bench load`'s kind (tools.bench_load.run_live: N simulated robots paced on
     the wall clock, --publishers publisher processes, a `fleetloc serve` with the write-ahead log and
     the bounded-cost graph, this process listening to every estimate), with nothing beside it: no
     in-process baseline competing with the server for the machine's cores;
  2. after the server stopped, the estimator alone: the server's own log replayed in this process,
     unpaced (tools.bench_load.inprocess_cpu_s: the same observations and the same steps as the server
     made, every robot's estimate with covariance after each step, as the server computes them to
     publish), so its CPU is the estimator's work without Zenoh, decoding, logging or publishing, and
     without the machine's other load from this run.
The server's CPU per observation is split into the estimator's (step 2) and the transport's (the rest:
server CPU during the load minus step 2). Both are CPU microseconds per observation received.

Per N (JSON "runs"): sent, received, lost; p50/p99 latency [ms] (put of an observation -> first
estimate that includes it); throughput [obs/s]; the server's CPU [s] and by thread; estimator alone
[s]; RSS [MB] sampled every second (series and start/end after warm-up); the estimate rate the robots
saw [Hz per robot]. The table (printed and, with --markdown, written) and the plot (--plot: cost per
observation, p99 latency and RSS over time against N) come from the same run; "ratio_to_first" divides
each N's estimator CPU per observation by the smallest N's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.commands import positive_float

#: how often the server prints its status line into its stderr file [s] (kept: "server_status")
STATUS_EVERY_S = 5.0
#: the server's options beside bench load's: its status line every STATUS_EVERY_S, and no fleet-wide
#: budget (its default, 1200 obs/s shared by the fleet, would refuse most of what 100 robots send: this
#: bench measures what the estimator holds, the budget is a protection a deployment sizes to it)
SERVE_ARGS = ("--status-every-s", str(STATUS_EVERY_S), "--fleet-rate-hz", "inf")
#: the table's columns: (JSON key, header, format)
COLUMNS = (("robots", "robots", "{:d}"), ("offered_obs_s", "offered obs/s", "{:.0f}"),
           ("throughput_obs_s", "throughput obs/s", "{:.0f}"), ("p50_ms", "p50 ms", "{:.0f}"),
           ("p99_ms", "p99 ms", "{:.0f}"), ("server_us_per_obs", "server CPU us/obs", "{:.0f}"),
           ("estimator_alone_us_per_obs", "estimator alone us/obs", "{:.0f}"),
           ("transport_us_per_obs", "transport us/obs", "{:.0f}"), ("estimate_hz", "estimates Hz/robot", "{:.1f}"),
           ("degraded", "server said", "{}"),
           ("rss_start_mb", "RSS start MB", "{:.0f}"), ("rss_end_mb", "RSS end MB", "{:.0f}"), ("lost", "lost", "{:d}"))


def fleet_sizes(text: str) -> list[int]:
    """--robots: comma-separated fleet sizes, each at least 2 (a robot alone measures nobody)."""
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated whole numbers, e.g. 10,20,50") from None
    if not sizes or min(sizes) < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: every fleet size must be at least 2")
    return sorted(set(sizes))


def register(bench_subparsers) -> None:
    from fleetloc.tools.bench_load import add_pacing_args

    p = bench_subparsers.add_parser("scale", help="server cost against fleet size: CPU per observation, latency, memory",
                                    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=fleet_sizes, default=[10, 20, 50, 100, 200],
                   help="comma-separated fleet sizes, run one after the other (default 10,20,50,100,200)")
    p.add_argument("--duration-s", type=positive_float, default=60.0, help="seconds of load per fleet size (default 60)")
    add_pacing_args(p)
    p.add_argument("--json", metavar="OUT.json", help="also write the results here")
    p.add_argument("--plot", metavar="OUT.png", help="also draw cost, p99 latency and RSS against N here")
    p.add_argument("--markdown", metavar="OUT.md", help="also write the table here (markdown)")
    p.add_argument("--keep", metavar="DIR", help="keep each run's server log in DIR/N (default: temporary folders)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.commands import check_writable_file

    for option in ("json", "plot", "markdown"):
        if getattr(args, option):
            check_writable_file(f"--{option}", getattr(args, option))
    runs = []
    for n in args.robots:
        try:
            runs.append(measure(args, n))
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - one fleet size failing keeps the others' numbers
            print(f"bench scale: {n} robots failed: {exc}", file=sys.stderr, flush=True)
            continue
        print(table([runs[-1]], markdown=False, header=len(runs) == 1), file=sys.stderr, flush=True)
        write(args, runs)  # after each N: a later one failing or hanging loses nothing measured
    if not runs:
        raise FleetlocError("bench scale: no fleet size could be measured")
    print(table(runs, markdown=True))
    return 0 if all(r["lost"] == 0 for r in runs) and len(runs) == len(args.robots) else 1


def write(args: argparse.Namespace, runs: list[dict]) -> None:
    """The JSON, markdown table and plot of the runs so far (ratio_to_first: to the smallest N's)."""
    first = runs[0]["estimator_alone_us_per_obs"]
    for r in runs:
        r["ratio_to_first"] = r["estimator_alone_us_per_obs"] / first if first else None
    result = {"runs": runs, "machine": machine(), "how": HOW,
              "options": {k: getattr(args, k) for k in ("duration_s", "odom_hz", "meas_hz", "publishers", "lag_s",
                                                        "rate_hz", "seed")}}
    if args.markdown:
        Path(args.markdown).write_text(table(runs, markdown=True) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    if args.plot:
        plot(runs, args.plot, result["machine"])


#: how the JSON's numbers were separated (written into it)
HOW = ("server_us_per_obs: the `fleetloc serve` process's CPU (user + system, /proc) from the first due put "
       "until the last estimates arrived, per observation received. estimator_alone_us_per_obs: the server's "
       "write-ahead log replayed in the bench process after the server stopped (never beside it), unpaced, the "
       "same steps and every robot's estimate with covariance after each, per observation. transport_us_per_obs: "
       "the difference (Zenoh, decoding, logging, publishing; it also holds the estimator's extra cost under the "
       "live run's load). The runs of different N follow each other; nothing else of this bench runs beside one.")


def measure(args: argparse.Namespace, n: int) -> dict:
    """One fleet size: the live run, then the estimator alone on its log (module docstring)."""
    import tempfile

    from fleetloc.datasets.sim_team import simulate_team
    from fleetloc.tools.bench_load import inprocess_cpu_s, live_numbers, run_live

    work = Path(args.keep) / str(n) if args.keep else Path(tempfile.mkdtemp(prefix=f"fleetloc-scale-{n}-"))
    print(f"bench scale: {n} robots x {args.duration_s:g} s ...", file=sys.stderr, flush=True)
    scene = simulate_team(n, args.duration_s, odom_hz=args.odom_hz, meas_hz=args.meas_hz, max_targets=1,
                          seed=args.seed, arena_m=max(6.0, 2.0 * n ** 0.5))
    live = run_live(work, scene, publishers=args.publishers, rate_hz=args.rate_hz, lag_s=args.lag_s,
                    serve_args=SERVE_ARGS)
    out = {"robots": n, **live_numbers(live, args.duration_s), "offered_obs_s": len(scene.observations) / args.duration_s,
           "server_status": status_lines(work / "server.err")}
    alone = inprocess_cpu_s(work / "log")
    received = max(out["received"], 1)
    estimates = len(live.estimates) / max(len(live.sent_by), 1) / live.wall_s
    out.update({"estimator_alone_cpu_s": alone,
                "server_us_per_obs": out["server_cpu_s"] / received * 1e6,
                "estimator_alone_us_per_obs": alone / received * 1e6,
                "transport_us_per_obs": (out["server_cpu_s"] - alone) / received * 1e6,
                "estimate_hz": estimates, "loadavg_1m_after": machine()["loadavg_1_5_15"][0],
                "degraded": degraded(out["server_status"]),
                "rss_series_mb": [[round(t, 1), round(m, 1)] for t, m in live.rss]})
    return out


def degraded(lines: list[str]) -> str:
    """What the status lines said of the pace: "kept rate", or "BEHIND x/y" (lines that said the server
    lowered its rate, of all)."""
    behind = sum("BEHIND" in line for line in lines)
    return f"BEHIND {behind}/{len(lines)}" if behind else "kept rate"


def status_lines(path: Path) -> list[str]:
    """The server's status lines (`fleetloc serve --status-every-s`), in order: what it said about its
    own pace while the load ran ("BEHIND: steps X Hz of Y asked ..." when it lowered its rate)."""
    if not path.exists():
        return []
    return [line.strip() for line in path.read_text(errors="replace").splitlines() if " received " in line]


def machine() -> dict:
    """The machine the run was on: cores and the load average when it ended (other work on it)."""
    import os

    return {"cpus": os.cpu_count(), "loadavg_1_5_15": list(os.getloadavg())}


def table(runs: list[dict], *, markdown: bool, header: bool = True) -> str:
    """The scale table, one row per N (markdown, or aligned text)."""
    heads = [h for _, h, _ in COLUMNS]
    rows = [[("-" if r.get(k) is None else f.format(r[k])) for k, _, f in COLUMNS] for r in runs]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)] if header else []
        return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths))] if header else []
    return "\n".join(lines + ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows])


def plot(runs: list[dict], path: str, machine_info: dict) -> None:
    """Three panels against N: CPU per observation (server, estimator alone, transport), p50/p99
    latency, and each N's server RSS over the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([r["robots"] for r in runs])
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4.6))
    for key, label in (("server_us_per_obs", "server (all threads)"), ("estimator_alone_us_per_obs", "estimator alone"),
                       ("transport_us_per_obs", "transport (server - estimator)")):
        a.plot(n, [r[key] for r in runs], "o-", label=label)
    a.set(xlabel="robots", ylabel="CPU us per observation", title="cost per observation (flat = linear in N)")
    a.set_ylim(bottom=0)
    a.legend()
    for key, label in (("p50_ms", "p50"), ("p99_ms", "p99")):
        b.plot(n, [r[key] if r[key] is not None else np.nan for r in runs], "o-", label=label)
    b.axhline(100.0, color="grey", ls=":", label="100 ms")
    b.set(xlabel="robots", ylabel="latency put -> estimate [ms]", title="latency", yscale="log")
    b.legend()
    for r in runs:
        t, m = zip(*r["rss_series_mb"]) if r["rss_series_mb"] else ((), ())
        c.plot(t, m, label=f"{r['robots']} robots")
    c.set(xlabel="s since the first put", ylabel="server RSS [MB]", title="memory over the run")
    c.legend()
    fig.suptitle(f"fleetloc bench scale ({machine_info['cpus']} cores, load average at the end "
                 f"{machine_info['loadavg_1_5_15'][0]:.1f})")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    from fleetloc.tools.bench_load import bench_main

    return bench_main("scale", register, {})


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FleetlocError as exc:
        sys.exit(f"fleetloc: error: {exc}")
