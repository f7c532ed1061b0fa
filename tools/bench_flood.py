"""`fleetloc bench flood`: fairness under a flood, the normal robots' latency calm vs flooded.

Two live runs (tools/bench_load.run_live: a real `fleetloc serve` process, paced publisher processes
and an estimate listener, all on 127.0.0.1), the same simulated team of --robots normal robots
(odometry at --odom-hz, a measurement of the nearest visible robot at --meas-hz) in both:
  1. calm:  the normal robots alone;
  2. flood: the same, plus --flooders robots (ids flood0, flood1, ...) publishing valid odometry (stamps =
     wall time, a fresh seq each) as fast as one publisher process can put it, from t0 to the end of
     the load, each on its own Zenoh session, RELIABLE with congestion control BLOCK like RobotClient.
Latency of a normal robot's observation = wall time at which the first estimate of its robot that
includes it arrives, minus the wall time of its put (bench_load.latencies_ms); calm_p99_ms and
flood_p99_ms are the 99th percentiles over all normal robots' observations of each run. lost_normal =
normal observations sent in the flood run and not included in their robot's last estimate.
rss_peak_mb = the flood run's largest server RSS (sampled every second).

Separating the flooder from the server on one machine: in deployment the flooder is another robot's
computer; here it shares the 2 cores with the server, and a flooder taking CPU the server needs would
measure the machine, not the server's fairness. So the flooder process runs at nice --flooder-nice
(default 19): it gets every cycle the server and the paced robots leave, and puts as fast as it can
with them (flood_sent_obs_s says what it reached). The server, the paced publishers and the listener
run at the default priority in both runs, so calm and flood differ only by the flood.

Both runs use the server's defaults (transports/server.py ServerOptions, transports/budget.py: a
2,000-sample channel, 1,000 obs/s and 1 MB/s per robot, 1,200 obs/s shared max-min by the fleet);
--serve-arg adds `fleetloc serve` options to both (e.g. --serve-arg=--fleet-rate-hz=inf to see the
fleet share's part).

The run passes (exit 0, "holds": true) when lost_normal is 0, flood_p99_ms <= 2 x calm_p99_ms and
rss_peak_mb < 300.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from fleetloc.tools.bench_load import add_team_args, bench_main, latencies_ms, prepare, run_live
from fleetloc.tools.commands import non_negative_int, positive_int

KEYS = ("calm_p99_ms", "flood_p99_ms", "rss_peak_mb", "lost_normal")
#: the must-show bounds: flood p99 at most this times the calm p99, peak RSS under this many MB
P99_RATIO_MAX, RSS_MAX_MB = 2.0, 300.0


def register(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("flood", help="fairness: normal robots' latency and server memory beside flooders",
                                    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_team_args(p, duration_s=30.0, keep="both runs' logs")
    p.add_argument("--flooders", type=positive_int, default=10,
                   help="robots publishing at maximum rate in the flood run (default 10)")
    p.add_argument("--flooder-nice", type=non_negative_int, default=19,
                   help="niceness of the flooder process (default 19; see the description)")
    p.add_argument("--serve-arg", action="append", default=[], metavar="ARG",
                   help="extra `fleetloc serve` argument for both runs, repeatable (e.g. --serve-arg=--robot-rate-hz=500)")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------- flooder
def flood_payload(robot: str) -> bytes:
    """A valid odometry payload of `robot` standing still, with %d slots for stamp_ns, seq, start_ns
    (bytes %-formatting: the flooder spends its time putting, not encoding)."""
    from fleetloc.factors import codec
    from fleetloc.factors.odometry import Odometry

    sentinel = (7_000_000_000_000_000_001, 7_000_000_000_000_000_002, 7_000_000_000_000_000_000)
    obs = Odometry(robot=robot, stamp_ns=sentinel[0], start_ns=sentinel[2], boot_id="flood", seq=sentinel[1],
                   twist=(0.0, 0.0, 0.0), twist_psd_3x3=((1e-4, 0, 0), (0, 1e-4, 0), (0, 0, 1e-4)))
    text = codec.encode(obs).replace(b"%", b"%%")
    for v in sentinel:
        text = text.replace(str(v).encode(), b"%d")
    assert text.count(b"%d") == 3, text
    return text


def flooder_main(argv: list[str]) -> int:
    """Child process: N flooding robots, each its own Zenoh session, putting valid odometry as fast as
    the process can from t0 for duration_s; writes {"sent", "rate_obs_s", "refusals", "retryable"} to
    OUT.json (refusal messages received on the flooders' rejected topics). argv: ENDPOINT T0_NS
    DURATION_S N NICE OUT.json"""
    import zenoh

    from fleetloc.transports.zenoh_keys import FleetKeys
    from fleetloc.transports.zenoh_session import SessionOptions, open_session

    endpoint, t0, duration_s, n, nice, out = argv
    os.nice(int(nice))
    keys = FleetKeys("bench")
    robots = [f"flood{i}" for i in range(int(n))]
    sessions = [open_session(SessionOptions(mode="client", connect=(endpoint,)), retry_s=30.0) for _ in robots]
    refusals = {"refusals": 0, "retryable": 0}
    lock = threading.Lock()

    def on_refusal(sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        with lock:
            refusals["refusals"] += 1
            refusals["retryable"] += bool(d.get("retryable"))

    subs = [s.declare_subscriber(keys.rejected(r), on_refusal) for s, r in zip(sessions, robots)]
    pubs = [s.declare_publisher(keys.obs(r, "odometry"), congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE) for s, r in zip(sessions, robots)]
    templates = [flood_payload(r) for r in robots]
    deadline = time.monotonic() + 10.0
    while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.01)
    while time.time_ns() < int(t0):
        time.sleep(0.005)
    end = int(t0) + int(float(duration_s) * 1e9)
    seq, prev, sent = 0, time.time_ns() - 1_000_000, 0
    start = time.time_ns()
    now = start
    while now < end:
        for _ in range(64):  # the clock read per put is what bounds the stamps' resolution, not the rate
            now = max(time.time_ns(), prev + 1)
            for pub, template in zip(pubs, templates):
                pub.put(template % (now, seq, prev))
            prev, seq = now, seq + 1
        sent += 64 * len(pubs)
    wall = (time.time_ns() - start) * 1e-9
    time.sleep(1.0)  # the last refusal notices
    for sub in subs:
        sub.undeclare()
    for s in sessions:
        s.close()
    with lock:
        Path(out).write_text(json.dumps({"sent": sent, "rate_obs_s": sent / wall, **refusals}))
    return 0


# ---------------------------------------------------------------------------------------------- the run
def _percentiles_ms(live) -> tuple[float | None, float | None]:
    """(p50, p99) latency [ms] of the paced (normal) robots' observations of one run."""
    lat = latencies_ms(live.sent_by, live.estimates)
    return (float(np.percentile(lat, 50)), float(np.percentile(lat, 99))) if len(lat) else (None, None)


def run(args: argparse.Namespace) -> int:
    work, scene = prepare(args, "flood")
    common = dict(publishers=args.publishers, rate_hz=args.rate_hz, lag_s=args.lag_s, serve_args=tuple(args.serve_arg))
    print("bench flood: calm run ...", file=sys.stderr, flush=True)
    calm = run_live(work / "calm", scene, **common)

    def flooder(t0: int, endpoint: str, server_args: list[str]) -> list:
        return [subprocess.Popen([sys.executable, "-m", "fleetloc.tools.bench_flood", "flooder", endpoint, str(t0),
                                  str(args.duration_s), str(args.flooders), str(args.flooder_nice),
                                  str(work / "flood" / "flooder.json")],
                                 stdout=subprocess.DEVNULL, stderr=open(work / "flooder.err", "wb"))]

    print(f"bench flood: flood run ({args.flooders} flooders) ...", file=sys.stderr, flush=True)
    (work / "flood").mkdir(parents=True, exist_ok=True)
    flood = run_live(work / "flood", scene, side_procs=flooder, **common)
    if flood.side[0].wait(60) != 0:
        raise SystemExit(f"the flooder failed: see {work / 'flooder.err'}")
    fl = json.loads((work / "flood" / "flooder.json").read_text())
    (calm_p50, calm_p99), (flood_p50, flood_p99) = _percentiles_ms(calm), _percentiles_ms(flood)
    rss_peak = max(m for _, m in flood.rss)
    result = {"calm_p99_ms": calm_p99, "flood_p99_ms": flood_p99, "rss_peak_mb": rss_peak,
              "lost_normal": flood.sent - flood.received(),
              "p99_ratio": flood_p99 / calm_p99 if calm_p99 and flood_p99 is not None else None,
              "calm_p50_ms": calm_p50, "flood_p50_ms": flood_p50,
              "calm_rss_peak_mb": max(m for _, m in calm.rss), "rss_end_mb": flood.rss[-1][1],
              "lost_calm": calm.sent - calm.received(), "sent_normal": flood.sent,
              "flooders": args.flooders, "flood_sent": fl["sent"], "flood_sent_obs_s": fl["rate_obs_s"],
              "flood_refusal_messages": fl["refusals"], "flood_refusals_retryable": fl["retryable"],
              "calm_server_cpu_s": calm.cpu_s, "flood_server_cpu_s": flood.cpu_s,
              "flood_server_cpu_s_by_thread": flood.cpu_by_thread,
              "separation": f"flooder process at nice {args.flooder_nice}; server, paced publishers and listener "
                            "at the default priority in both runs", "flooder_nice": args.flooder_nice,
              "robots": args.robots, "odom_hz": args.odom_hz, "meas_hz": args.meas_hz,
              "duration_s": args.duration_s, "lag_s": args.lag_s, "publishers": args.publishers,
              "serve_args": list(args.serve_arg),
              "flood_rss_series_mb": [[round(t, 1), round(m, 1)] for t, m in flood.rss]}
    result["holds"] = bool(result["lost_normal"] == 0 and result["p99_ratio"] is not None
                           and result["p99_ratio"] <= P99_RATIO_MAX and rss_peak < RSS_MAX_MB)
    print(json.dumps({k: result[k] for k in KEYS + ("p99_ratio", "calm_p50_ms", "flood_p50_ms", "calm_rss_peak_mb",
                                                    "flood_sent_obs_s", "flood_refusal_messages", "holds")}, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if result["holds"] else 1


def main() -> int:
    return bench_main("flood", register, {"flooder": flooder_main})


if __name__ == "__main__":
    sys.exit(main())
