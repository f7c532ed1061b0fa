"""`fleetloc bench load`: the live service under a sustained fleet load, measured end to end.

One run, all on 127.0.0.1:
  1. the simulated team (datasets/sim_team.py: N robots, odometry at --odom-hz, each robot measuring
     its nearest visible robot at --meas-hz) is generated once and handed to the publishers;
  2. a `fleetloc serve` process (write-ahead log on, bounded-cost graph with --lag-s) and
     --publishers publisher processes, each owning a share of the robots (one RobotClient and Zenoh
     session per robot), paced on the wall clock (observation stamps = wall time);
  3. this process listens to every estimate. Latency of an observation = wall time at which the
     first estimate of its robot with n_obs > its index arrives, minus the wall time of its put.
  4. side by side, in the same run, an in-process baseline process feeds the same observations to a
     FusionCore built from the same `fleetloc serve` options, on the same wall-clock schedule (each
     observation when its put is due, a step every 1/rate_hz to the server's watermark rule, every
     robot's estimate with covariance after each step): no Zenoh, no decoding, no log, no
     publishing. overhead_vs_inprocess = server CPU seconds / baseline CPU seconds over the load;
     transport_cpu_s = their difference (what Zenoh, decoding, the log and publishing cost, in
     CPU seconds: unlike the ratio, it does not grow when the estimator gets faster).
     Both run under the same machine load, which matters on 2 cores: the same estimator work cost
     1.13x the CPU during the load than replayed alone afterwards (300 s run, machine otherwise
     idle), 1.65x with other work running. overhead_vs_inprocess_replay is the ratio to the server's
     own log replayed after the load, alone (no load beside it).
Resident memory of the server is sampled every second (start = after the first 10 s of load; end =
after the publishers have exited and the last estimates arrived; rss_load_end_mb = the last sample
while they ran; rss_peak_mb the largest).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from fleetloc.tools.commands import Parser, non_negative_int, positive_float, positive_int, team_size

KEYS = ("sent", "received", "lost", "p50_ms", "p99_ms", "throughput_obs_s", "rss_start_mb", "rss_end_mb",
        "overhead_vs_inprocess", "overhead_vs_inprocess_replay", "transport_cpu_s")


def register(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("load", help="sustained live load: loss, latency, memory, transport overhead",
                                    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_team_args(p, duration_s=300.0, keep="the server log and raw timings")
    p.add_argument("--wire", choices=("json", "ros2"), default="json",
                   help="json (default): the robots are RobotClients; ros2: a JSON run, then the same team as ROS 2 "
                        "robots over rmw_zenoh (tools/bench_ros2.py) to a `fleetloc serve --ros2`, one run after "
                        "the other (never side by side: they would share the 2 cores), and the ratio of their "
                        "server CPU per observation")
    p.add_argument("--startup-s", type=positive_float, default=None,
                   help="seconds the publishers get to load, prepare and connect before the load starts (default "
                        "8 s or a tenth of --duration-s, whichever is longer); a publisher still late sends its "
                        "backlog as a burst, which publishers_late_s shows")
    p.set_defaults(func=run)


def add_team_args(p: argparse.ArgumentParser, *, duration_s: float, keep: str) -> None:
    """The options of a paced simulated team and its live run (bench load, bench flood)."""
    p.add_argument("--robots", type=team_size, default=20, help="simulated robots, at least 2 (default 20)")
    p.add_argument("--duration-s", type=positive_float, default=duration_s,
                   help=f"seconds of load, paced on the wall clock (default {duration_s:g})")
    add_pacing_args(p)
    p.add_argument("--json", metavar="OUT.json", help="also write the results here (default: printed only)")
    p.add_argument("--keep", metavar="DIR", help=f"keep {keep} in DIR (default: a new temporary folder)")


def add_pacing_args(p: argparse.ArgumentParser) -> None:
    """The team's rates, its publishers and the server's graph window and estimate rate (every live bench)."""
    p.add_argument("--odom-hz", type=positive_float, default=20.0, help="odometry rate per robot in Hz (default 20)")
    p.add_argument("--meas-hz", type=positive_float, default=5.0,
                   help="rate in Hz at which each robot measures its nearest visible robot (default 5)")
    p.add_argument("--publishers", type=positive_int, default=2, help="publisher processes (default 2)")
    p.add_argument("--lag-s", type=positive_float, default=10.0,
                   help="bounded-cost window of the server's graph in seconds (default 10)")
    p.add_argument("--rate-hz", type=positive_float, default=25.0, help="server estimate rate in Hz (default 25)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed (default 0)")


def prepare(args: argparse.Namespace, name: str):
    """(work folder, simulated team) of a bench run from add_team_args' options; bad --json / --keep
    are one line before anything runs."""
    from fleetloc.datasets.sim_team import simulate_team
    from fleetloc.tools.commands import check_writable_dir, check_writable_file

    if args.json:
        check_writable_file("--json", args.json)
    if args.keep:
        check_writable_dir("--keep", args.keep)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix=f"fleetloc-{name}-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"bench {name}: generating {args.robots} robots x {args.duration_s:g} s ...", file=sys.stderr, flush=True)
    scene = simulate_team(args.robots, args.duration_s, odom_hz=args.odom_hz, meas_hz=args.meas_hz,
                          max_targets=1, seed=args.seed, arena_m=max(6.0, 2.0 * args.robots ** 0.5))
    return work, scene


# ---------------------------------------------------------------------------------------------- helpers
def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_by_thread(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of the process's live threads, summed by thread name (Linux /proc):
    where the server's time goes (the Python worker vs Zenoh's runtime threads)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        name = text[text.index("(") + 1:text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def latencies_ms(published: dict[str, np.ndarray], estimates: list[tuple[str, int, int]]) -> np.ndarray:
    """published[robot][k] = wall ns of the put of the robot's k-th observation; estimates =
    (robot, n_obs, receive wall ns) in arrival order. Observation k is in the first estimate with
    n_obs > k. Observations never included are left out (they count as lost elsewhere)."""
    out = []
    by_robot: dict[str, list[tuple[int, int]]] = {}
    for robot, n_obs, t in estimates:
        by_robot.setdefault(robot, []).append((n_obs, t))
    for robot, pub in published.items():
        rows = by_robot.get(robot, [])
        if not rows:
            continue
        n = np.maximum.accumulate(np.array([r[0] for r in rows]))
        t = np.array([r[1] for r in rows], dtype=np.int64)
        k = np.arange(len(pub))
        i = np.searchsorted(n, k + 1, side="left")  # first estimate with n_obs >= k + 1
        ok = i < len(n)
        out.append((t[i[ok]] - pub[ok]) / 1e6)
    return np.concatenate(out) if out else np.empty(0)


# ---------------------------------------------------------------------------------------------- publisher
def publisher_main(argv: list[str]) -> int:
    """Child process: publish this share of the robots, then dump the put times."""
    from fleetloc.transports.client import RobotClient
    from fleetloc.transports.streamer import stream

    scene_path, share, t0, endpoint, out = argv
    i, n = map(int, share.split("/"))
    observations = pickle.loads(Path(scene_path).read_bytes())
    robots = sorted({o.robot for o in observations})[i::n]
    mine = [o for o in observations if o.robot in set(robots)]
    clients = {r: RobotClient("bench", r, connect=(endpoint,), estimates_of=None, open_retry_s=30.0) for r in robots}
    times: dict[str, list[int]] = {r: [] for r in robots}
    stream(mine, clients, t0_wall_ns=int(t0), on_publish=lambda o, t: times[o.robot].append(t))
    ok = all(c.wait_acked(60.0) for c in clients.values())
    # the put times first: closing 100 sessions from a loaded machine can time out in Zenoh, and the
    # run's numbers must not be lost to that
    np.savez(out, **{r: np.array(v, dtype=np.int64) for r, v in times.items()})
    for c in clients.values():
        try:
            c.close()
        except Exception:  # noqa: BLE001 - zenoh.ZError "close operation timed out": the process ends anyway
            ok = False
    return 0 if ok else 1


# ---------------------------------------------------------------------------------------------- in-process baseline
def inprocess_main(argv: list[str]) -> int:
    """Child process: the estimator alone on the server's schedule (module docstring, step 4); writes
    {"cpu_s", "steps", "accepted"} to OUT.json. argv: SCENE.pkl T0_NS OUT.json SERVE_ARGS..."""
    from fleetloc.estimator.fusion import FusionCore
    from fleetloc.tools.serve import register as register_serve, server_options

    scene_path, t0, out, *serve_args = argv
    parser = argparse.ArgumentParser()
    register_serve(parser.add_subparsers(dest="cmd"))
    o = server_options(parser.parse_args(["serve", *serve_args]))
    seq: dict[str, int] = {}
    observations = []
    for obs in pickle.loads(Path(scene_path).read_bytes()):  # numbered as each robot's client would
        seq[obs.robot] = seq.get(obs.robot, -1) + 1
        observations.append(dataclasses.replace(obs, boot_id="inprocess", seq=seq[obs.robot]))
    core = FusionCore(o.graph, reorder_s=o.reorder_s, max_future_s=o.max_future_s, auto_reference=o.auto_reference)
    publish = lambda robots: [core.estimate(r) for r in sorted(robots)]  # noqa: E731 - what the server computes
    period_ns = int(1e9 / o.rate_hz)
    while time.time_ns() < int(t0):
        time.sleep(0.01)
    c0 = time.process_time()
    i, n, next_step = 0, len(observations), time.time_ns() + period_ns
    while i < n or core.buffered:
        now = time.time_ns()
        while i < n and observations[i].stamp_ns <= now:
            if core.admit(observations[i], now) == "accept":
                core.accept(observations[i])
            i += 1
        if now >= next_step:
            w = core.proposed_watermark(now, drain=i >= n)
            if w is not None:
                core.step(w, publish=publish)
            next_step = time.time_ns() + period_ns
        wake = min(next_step, observations[i].stamp_ns if i < n else next_step)
        time.sleep(max(0.0, (wake - time.time_ns()) * 1e-9))
    cpu = time.process_time() - c0
    Path(out).write_text(json.dumps({"cpu_s": cpu, "steps": core.counts["steps"], "accepted": core.counts["accepted"]}))
    return 0


# ---------------------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class LiveRun:
    """What one live run measured, raw (run_live; `fleetloc bench load` and `bench flood` derive their
    numbers from it). Times: wall clock; rss: (s since t0, server RSS in MB), one sample a second."""

    work: Path
    sent_by: dict[str, np.ndarray]  # robot -> wall ns of each put of the paced publishers
    estimates: list[tuple[str, int, int]]  # (robot, n_obs, receive wall ns), in arrival order
    rss: list[tuple[float, float]]
    rss_load_end_mb: float  # the last sample while the publishers ran
    cpu_s: float  # server CPU seconds (user + system) from t0 until the last estimates arrived
    cpu_by_thread: dict[str, float]
    wall_s: float  # from t0 until the publishers exited
    late_s: float  # the most any robot's first put came after its first stamp (a late start sends a burst)
    side: list  # the side processes (side_procs), still to be waited on or killed by the caller

    @property
    def sent(self) -> int:
        return int(sum(len(v) for v in self.sent_by.values()))

    def received(self) -> int:
        """Observations of the paced robots included in their last estimates (other robots ignored)."""
        last = {r: n for r, n, _ in self.estimates if r in self.sent_by}
        return int(sum(last.values()))


def paced_scene(work: Path, scene, startup_s: float = 8.0) -> int:
    """Write work/scene.pkl: `scene`'s observations with their stamps shifted so the first is due at
    t0 = now + startup_s (the publishers need a few seconds to load and connect); returns t0 [ns]."""
    t0 = time.time_ns() + int(startup_s * 1e9)
    shift = t0 - scene.observations[0].stamp_ns  # stamps = wall clock at their put
    observations = [dataclasses.replace(o, stamp_ns=o.stamp_ns + shift, **(
        {"start_ns": o.start_ns + shift} if getattr(o, "start_ns", None) is not None else {})) for o in scene.observations]
    (work / "scene.pkl").write_bytes(pickle.dumps(observations))
    return t0


def serve_command(log_dir: Path, scene, rate_hz: float, lag_s: float, args: tuple[str, ...] = ()) -> list[str]:
    """The `fleetloc serve` process of a bench run: fleet "bench", `scene`'s r0 the reference robot,
    its log in `log_dir`, `args` (the session's endpoints, more options) added."""
    ref = scene.initial_poses["r0"]
    return [sys.executable, "-m", "fleetloc.tools.serve", "--fleet", "bench", "--log-dir", str(log_dir),
            "--reference-robot", "r0", "--reference-pose=" + ",".join(f"{v:.17g}" for v in ref),
            "--rate-hz", str(rate_hz), "--status-every-s", "0", "--lag-s", str(lag_s), *args]  # lag 0: unbounded


def publisher_procs(work: Path, publishers: int, t0: int, endpoint: str, publisher: str = "publisher") -> list:
    """The publisher processes pacing work/scene.pkl from t0 on, each a share of the robots, their
    sessions connected to `endpoint`; each writes its put times to work/times<i>.npz (sent_times)."""
    return [subprocess.Popen([sys.executable, "-m", "fleetloc.tools.bench_load", publisher, str(work / "scene.pkl"),
                              f"{i}/{publishers}", str(t0), endpoint, str(work / f"times{i}.npz")])
            for i in range(publishers)]


def sent_times(work: Path, publishers: int) -> dict[str, np.ndarray]:
    """robot -> wall ns of each put, from the publishers' work/times<i>.npz."""
    sent_by = {}
    for i in range(publishers):
        with np.load(work / f"times{i}.npz") as z:
            sent_by.update({r: z[r] for r in z.files})
    return sent_by


def run_live(work: Path, scene, *, publishers: int, rate_hz: float, lag_s: float, serve_args: tuple[str, ...] = (),
             side_procs=None, publisher: str = "publisher", startup_s: float = 8.0) -> LiveRun:
    """One live run on 127.0.0.1 (module docstring, steps 2-3): a `fleetloc serve` process (log in
    work/log, `serve_args` added), `publishers` processes pacing `scene` (a simulate_team result, its
    stamps shifted so the first is due at t0 = now + startup_s) on the wall clock, this process listening to
    every estimate; returns when the publishers exited and the last estimates arrived (<= 30 s more).
    `publisher`: the child that paces them ("publisher": RobotClients; "ros2publisher": ROS 2 robots,
    tools.bench_ros2). startup_s: from now to t0, the publishers' time to get ready.
    side_procs(t0_ns, endpoint, server_args) -> [Popen]: further processes started before the
    publishers (the in-process baseline, flooders), handed back in LiveRun.side."""
    from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint, open_session

    work.mkdir(parents=True, exist_ok=True)
    t0 = paced_scene(work, scene, startup_s)  # the publishers load, prepare and connect meanwhile
    endpoint = free_tcp_endpoint()
    server_cmd = serve_command(work / "log", scene, rate_hz, lag_s, ("--listen", endpoint, *serve_args))
    server = subprocess.Popen(server_cmd, stdout=subprocess.DEVNULL, stderr=open(work / "server.err", "wb"))
    estimates: list[tuple[str, int, int]] = []
    lock = threading.Lock()

    def on_estimate(sample) -> None:
        t = time.time_ns()
        d = json.loads(sample.payload.to_bytes())
        with lock:
            estimates.append((d["robot"], d["n_obs"], t))

    side: list = []
    pubs: list = []
    listener = open_session(SessionOptions(mode="client", connect=(endpoint,)), retry_s=30.0)
    sub = listener.declare_subscriber("fleetloc/bench/*/estimate", on_estimate)
    try:
        side = list(side_procs(t0, endpoint, server_cmd[3:])) if side_procs else []
        pubs = publisher_procs(work, publishers, t0, endpoint, publisher)
        while time.time_ns() < t0:
            time.sleep(0.05)
        cpu0, threads0 = _cpu_s(server.pid), _cpu_by_thread(server.pid)
        rss: list[tuple[float, float]] = []
        # the publishers end after their stream and at most 60 s of waiting for acks; past that they hang
        # (e.g. in a session close) and are stopped, their put times already written
        give_up = time.monotonic() + scene.duration_s + 8.0 + 180.0
        while any(p.poll() is None for p in pubs):
            if time.monotonic() > give_up:
                for p in pubs:
                    p.kill()
                break
            rss.append(((time.time_ns() - t0) * 1e-9, _rss_mb(server.pid)))
            time.sleep(1.0)
            if server.poll() is not None:
                raise SystemExit(f"the server died: see {work / 'server.err'}")
        wall_s = (time.time_ns() - t0) * 1e-9
        sent_by = sent_times(work, publishers)
        sent = int(sum(len(v) for v in sent_by.values()))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # let the last estimates arrive
            with lock:
                last = {r: n for r, n, _ in estimates if r in sent_by}
            if sum(last.values()) >= sent:
                break
            time.sleep(0.2)
        cpu1, threads1 = _cpu_s(server.pid), _cpu_by_thread(server.pid)
        rss_load_end = rss[-1][1] if rss else float("nan")
        rss.append(((time.time_ns() - t0) * 1e-9, _rss_mb(server.pid)))
    except BaseException:
        for p in side:
            p.kill()
        raise
    finally:
        sub.undeclare()
        listener.close()
        server.send_signal(signal.SIGTERM)
        server.wait(60)
        for p in pubs:
            if p.poll() is None:
                p.kill()
    with lock:
        est = list(estimates)
    first_due = {}  # robot -> the wall time its first put was due (paced_scene's shift)
    for o in scene.observations:
        first_due.setdefault(o.robot, o.stamp_ns + t0 - scene.observations[0].stamp_ns)
    late_s = max(((int(v[0]) - first_due[r]) * 1e-9 for r, v in sent_by.items() if len(v)), default=0.0)
    return LiveRun(work, sent_by, est, rss, rss_load_end, cpu1 - cpu0,
                   {k: round(v - threads0.get(k, 0.0), 2) for k, v in threads1.items()}, wall_s, late_s, side)


def run(args: argparse.Namespace) -> int:
    work, scene = prepare(args, "load")
    if args.wire == "json":
        result = _load_run(args, work, scene)
        shown = KEYS + ("server_cpu_s", "inprocess_cpu_s", "publishers_late_s")
        print(json.dumps({k: result[k] for k in shown}, indent=2))
    else:
        from fleetloc.tools.bench_ros2 import SERVE_ARGS

        runs = {"json": _load_run(args, work / "json", scene),
                "ros2": _load_run(args, work / "ros2", scene, serve_args=SERVE_ARGS, publisher="ros2publisher")}
        per_obs = {w: r["server_cpu_s"] / max(r["received"], 1) * 1e6 for w, r in runs.items()}
        ratio = per_obs["ros2"] / per_obs["json"]
        result = {**runs, "server_cpu_us_per_obs": per_obs, "ros2_over_json_cpu_per_obs": ratio,
                  "lost": runs["json"]["lost"] + runs["ros2"]["lost"]}
        print(json.dumps({"server_cpu_us_per_obs": per_obs, "ros2_over_json_cpu_per_obs": ratio,
                          **{w: {k: r[k] for k in KEYS + ("server_cpu_s", "publishers_late_s")} for w, r in runs.items()}},
                         indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if result["lost"] == 0 else 1


def _load_run(args: argparse.Namespace, work: Path, scene, serve_args: tuple[str, ...] = (),
              publisher: str = "publisher") -> dict:
    """One live run with its in-process baseline (module docstring): the result's numbers."""
    work.mkdir(parents=True, exist_ok=True)

    def baseline(t0: int, endpoint: str, server_args: list[str]) -> list:
        return [subprocess.Popen([sys.executable, "-m", "fleetloc.tools.bench_load", "inprocess",
                                  str(work / "scene.pkl"), str(t0), str(work / "inprocess.json"), *server_args],
                                 stdout=subprocess.DEVNULL, stderr=open(work / "inprocess.err", "wb"))]

    startup_s = args.startup_s or max(8.0, args.duration_s / 10)
    live = run_live(work, scene, publishers=args.publishers, rate_hz=args.rate_hz, lag_s=args.lag_s,
                    side_procs=baseline, serve_args=serve_args, publisher=publisher, startup_s=startup_s)
    if live.late_s > 1.0:
        print(f"bench load: warning: a publisher started {live.late_s:.1f} s late (a loaded machine): its backlog went "
              "out as a burst; raise --startup-s", file=sys.stderr)
    if live.side[0].wait(120) != 0:
        raise SystemExit(f"the in-process baseline failed: see {work / 'inprocess.err'}")
    side = json.loads((work / "inprocess.json").read_text())
    inproc_s = inprocess_cpu_s(work / "log")
    cpu = live.cpu_s
    result = {**live_numbers(live, args.duration_s),
              "overhead_vs_inprocess": cpu / side["cpu_s"] if side["cpu_s"] > 0 else None,
              "overhead_vs_inprocess_replay": cpu / inproc_s if inproc_s > 0 else None,
              "inprocess_cpu_s": side["cpu_s"],
              "transport_cpu_s": cpu - side["cpu_s"], "inprocess_replay_cpu_s": inproc_s,
              "inprocess_steps": side["steps"], "inprocess_accepted": side["accepted"],
              "robots": args.robots, "odom_hz": args.odom_hz, "meas_hz": args.meas_hz,
              "duration_s": args.duration_s, "lag_s": args.lag_s, "publishers": args.publishers,
              "rss_series_mb": [[round(t, 1), round(m, 1)] for t, m in live.rss]}
    return result


def live_numbers(live: LiveRun, duration_s: float) -> dict:
    """What a live run measured at the server, from the robots' side (bench load, bench scale): sent,
    received, lost; latency percentiles [ms]; throughput [obs/s]; server RSS [MB] (start = the first
    sample after min(10 s, duration / 3) of load); server CPU seconds, overall and by thread; how late
    [s] the publishers' first put came (a late start sends a backlog as a burst)."""
    sent, received, rss = live.sent, live.received(), live.rss
    lat = latencies_ms(live.sent_by, live.estimates)
    warm = [m for t, m in rss if t >= min(10.0, duration_s / 3)]
    return {"sent": sent, "received": received, "lost": sent - received,
            "p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
            "p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
            "throughput_obs_s": sent / live.wall_s,
            "rss_start_mb": warm[0] if warm else None, "rss_end_mb": rss[-1][1],
            "rss_load_end_mb": live.rss_load_end_mb, "rss_peak_mb": max(m for _, m in rss),
            "server_cpu_s": live.cpu_s, "wall_s": live.wall_s, "server_cpu_s_by_thread": live.cpu_by_thread,
            "publishers_late_s": live.late_s}


def inprocess_cpu_s(log_dir: Path) -> float:
    """CPU seconds of feeding the logged observations to an in-process FusionCore the way the server
    did (same steps; every robot's estimate with covariance after each step, as the server computes
    them to publish), excluding reading the log."""
    from fleetloc.estimator.fusion import FusionCore
    from fleetloc.transports.wal import apply_events, read_config, wal_events

    cfg, auto = read_config(log_dir)
    events = list(wal_events(log_dir))
    core = FusionCore(cfg, auto_reference=auto and cfg.reference_robot is None)
    c0 = time.process_time()
    apply_events(events, core, publish=lambda robots: [core.estimate(r) for r in sorted(robots)])
    return time.process_time() - c0


def bench_main(name: str, register_bench, children: dict) -> int:
    """`python -m fleetloc.tools.bench_NAME`: a child process (`children[argv[1]](argv[2:])`, the
    processes a run starts) or `fleetloc bench NAME ARGS`."""
    if len(sys.argv) > 1 and sys.argv[1] in children:
        return children[sys.argv[1]](sys.argv[2:])
    p = Parser(prog="fleetloc bench")
    register_bench(p.add_subparsers(dest="bench", required=True))
    args = p.parse_args([name, *sys.argv[1:]])
    return args.func(args)


def main() -> int:
    from fleetloc.tools.bench_ros2 import ros2_publisher_main

    return bench_main("load", register, {"publisher": publisher_main, "ros2publisher": ros2_publisher_main,
                                         "inprocess": inprocess_main})


if __name__ == "__main__":
    sys.exit(main())
