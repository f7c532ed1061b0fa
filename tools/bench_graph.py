"""In-process load benchmark of SharedGraph: N robots x (odometry + inter-robot measurement) rates.

    python -m fleetloc.tools.bench_graph --robots 20 --odom-hz 20 --meas-hz 5 --duration-s 300 --json OUT.json

The load: datasets.sim_team's seeded team (noise stated there), each robot publishing odometry at
`--odom-hz` and, at `--meas-hz`, range-bearing to `--targets-per-tick` of the robots it sees (chosen at
random; 0 keeps every visible robot), robot r0 the reference robot with its start pose known.
Observations are fed in stamp order; every `--flush-ms` of data time the graph makes one update
(`flush()`) and each robot's latest pose is read (`estimate(robot, t)`; with `--read-cov` also its
marginal covariance). One batch's latency is the wall time of processing its observations, the
flush and the reads (p50_ms, p99_ms over batches; obs_p50_ms, obs_p99_ms over observations, each
counted with its batch's latency): in real time an observation then waits at most flush-ms plus that
latency for the estimate that includes it. On a shared machine wall time includes waiting for a core, so each
batch's thread CPU time (cpu_p50_ms, cpu_p99_ms) and the CPU real-time factor are reported too, with
the load average. Every `--sample-s` of data time the process's resident memory
(/proc/self/statm) and the number of iSAM2 variables are sampled. Accuracy: each robot's online
estimate at 1 Hz against truth (estimator.metrics.evaluate: ATE without alignment).

Each mode runs in its own fresh process (so one mode's freed memory does not flatter the other's
RSS), generating the same scene from the same seed; the scene list is kept alive and gc-frozen
before feeding (the live server does not hold its input), so RSS growth is the graph's.
Modes: `default` (GraphConfig(), unbounded iSAM2), `bounded` (GraphConfig(lag_s=...,
marginalize_every_s=...): flush() marginalises when due) and `deferred` (the same graph, driven as a
server would: flush(marginalize=False), read the estimates, then marginalize() in the idle time
before the next flush; its cost is counted in throughput and CPU, not in the batch latency, and
reported as marginalize_p50_ms / marginalize_max_ms).
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import replace

import numpy as np

from fleetloc.tools.commands import add_command


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def team_scene(robots: int, duration_s: float, odom_hz: float, meas_hz: float, targets_per_tick: int, seed: int):
    """The simulated team with at most `targets_per_tick` robot measurements per robot and tick."""
    from fleetloc.datasets.sim_team import simulate_team

    scene = simulate_team(robots, duration_s, odom_hz, meas_hz, seed=seed)
    if targets_per_tick <= 0:
        return scene
    rng = np.random.default_rng(seed + 1)
    by_tick: dict[tuple[str, int], list] = {}
    for o in scene.observations:
        if o.KIND != "odometry":
            by_tick.setdefault((o.robot, o.stamp_ns), []).append(o)
    chosen = set()
    for group in by_tick.values():
        for i in rng.choice(len(group), size=min(targets_per_tick, len(group)), replace=False):
            chosen.add(id(group[int(i)]))
    scene.observations = [o for o in scene.observations if o.KIND == "odometry" or id(o) in chosen]
    return scene


def run_mode(mode: str, args: argparse.Namespace) -> dict:
    """Feed the scene through one SharedGraph; latencies, throughput, memory and accuracy."""
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
    from fleetloc.estimator.types import Trajectory

    scene = team_scene(args.robots, args.duration_s, args.odom_hz, args.meas_hz, args.targets_per_tick, args.seed)
    cfg = GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"])
    if mode in ("bounded", "deferred"):
        cfg = replace(cfg, lag_s=args.lag_s, marginalize_every_s=args.marginalize_every_s)
    deferred = mode == "deferred"
    robots = sorted(scene.initial_poses)
    gc.collect()
    gc.freeze()
    graph = SharedGraph(cfg)
    flush_ns = int(args.flush_ms * 1e6)
    sample_ns = int(args.sample_s * 1e9)
    eval_ns = 1_000_000_000
    obs = scene.observations
    n = len(obs)
    latencies: list[float] = []
    cpu: list[float] = []
    batch: list[int] = []
    idle: list[float] = []  # deferred mode: marginalize() after the batch's estimates were read
    samples: list[dict] = []
    per_robot = {r: [] for r in robots}
    next_flush = scene.start_ns + flush_ns
    next_sample = scene.start_ns
    next_eval = scene.start_ns + eval_ns
    rss_start = _rss_mb()
    load_start = os.getloadavg()[0]
    i = 0
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    limit = args.wall_limit_s
    stopped_at_s = None
    while i < n or next_flush <= scene.end_ns:
        t0, c0, i0 = time.perf_counter(), time.thread_time(), i
        while i < n and obs[i].stamp_ns <= next_flush:
            graph.process(obs[i])
            i += 1
        graph.flush(marginalize=not deferred)
        for r in robots:
            e = graph.estimate(r, next_flush, with_cov=args.read_cov)
            if next_flush >= next_eval and e is not None and e.linked:
                per_robot[r].append(e)
        latencies.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        batch.append(i - i0)
        if deferred:
            t1 = time.perf_counter()
            if graph.marginalize():
                idle.append(time.perf_counter() - t1)
        if next_flush >= next_eval:
            next_eval += eval_ns
        if next_flush >= next_sample:
            samples.append({"data_s": (next_flush - scene.start_ns) * 1e-9, "wall_s": time.perf_counter() - wall0,
                            "rss_mb": _rss_mb(), "isam2_variables": graph.variable_count()})
            next_sample += sample_ns
        next_flush += flush_ns
        if limit and time.perf_counter() - wall0 > limit:
            stopped_at_s = (next_flush - scene.start_ns) * 1e-9
            break
    wall = time.perf_counter() - wall0
    cpu_s = time.process_time() - cpu0
    processed = i
    lat = np.array(latencies) * 1e3
    lat_cpu = np.array(cpu) * 1e3
    per_obs = np.repeat(lat, batch)  # each observation's batch latency
    rss = [s["rss_mb"] for s in samples]
    warm = [s["rss_mb"] for s in samples if s["data_s"] >= args.warmup_s] or rss
    trajs = {r: Trajectory.from_estimates(v) for r, v in per_robot.items() if v}
    acc = evaluate(trajs, scene.truth)
    data_s = (min(next_flush, scene.end_ns) - scene.start_ns) * 1e-9
    return {
        "mode": mode, "config": {"lag_s": cfg.lag_s, "marginalize_every_s": cfg.marginalize_every_s,
                                 "keyframe_s": cfg.keyframe_s, "window_s": cfg.window_s},
        "observations": processed, "data_s": data_s, "wall_s": wall, "stopped_at_data_s": stopped_at_s,
        "realtime_factor": data_s / wall, "throughput_obs_s": processed / wall, "flushes": len(latencies),
        "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()), "obs_p50_ms": float(np.percentile(per_obs, 50)),
        "obs_p99_ms": float(np.percentile(per_obs, 99)), "cpu_s": cpu_s,
        "marginalize_calls": len(idle), "marginalize_p50_ms": float(np.percentile(idle, 50)) * 1e3 if idle else None,
        "marginalize_max_ms": float(np.max(idle)) * 1e3 if idle else None, "realtime_factor_cpu": data_s / cpu_s,
        "cpu_p50_ms": float(np.percentile(lat_cpu, 50)), "cpu_p99_ms": float(np.percentile(lat_cpu, 99)),
        "cpu_max_ms": float(lat_cpu.max()), "load_avg_start": load_start, "load_avg_end": os.getloadavg()[0],
        "rss_start_mb": rss_start, "rss_end_mb": _rss_mb(), "rss_after_warmup_mb": warm[0],
        "rss_max_after_warmup_mb": max(warm),
        "isam2_variables_end": graph.variable_count(), "ate_rmse_m": acc["ate_rmse_m"],
        "heading_rmse_deg": acc["heading_rmse_deg"], "nees": acc["nees"], "coverage": acc["coverage"],
        "graph_stats": dict(graph.diagnostics().stats), "samples": samples,
    }


def _child(mode: str, args: argparse.Namespace, queue) -> None:
    queue.put(run_mode(mode, args))


def run_bench(args: argparse.Namespace) -> dict:
    """Every requested mode in its own spawned process, one after the other."""
    ctx = mp.get_context("spawn")
    out: dict = {"robots": args.robots, "odom_hz": args.odom_hz, "meas_hz": args.meas_hz,
                 "targets_per_tick": args.targets_per_tick, "duration_s": args.duration_s, "flush_ms": args.flush_ms,
                 "seed": args.seed, "read_cov": args.read_cov, "modes": {}}
    for mode in args.modes:
        if args.in_process:
            out["modes"][mode] = run_mode(mode, args)
            continue
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(mode, args, q))
        p.start()
        out["modes"][mode] = q.get()
        p.join()
    return out


def _summary(out: dict) -> str:
    rows = [f"{'mode':8} {'obs/s':>7} {'x RT':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'cpu x RT':>8} "
            f"{'cpu p99':>7} {'RSS start':>9} {'warm':>7} {'end':>7} {'vars':>6} {'ATE m':>7} {'load':>5}"]
    for m, r in out["modes"].items():
        ate = f"{r['ate_rmse_m']:.4f}" if r["ate_rmse_m"] is not None else "-"
        rows.append(f"{m:8} {r['throughput_obs_s']:7.0f} {r['realtime_factor']:6.2f} {r['p50_ms']:7.2f} "
                    f"{r['p99_ms']:7.2f} {r['max_ms']:7.1f} {r['realtime_factor_cpu']:8.2f} {r['cpu_p99_ms']:7.2f} "
                    f"{r['rss_start_mb']:9.1f} {r['rss_after_warmup_mb']:7.1f} {r['rss_end_mb']:7.1f} "
                    f"{r['isam2_variables_end']:6d} {ate:>7} {r['load_avg_end']:5.1f}")
    return "\n".join(rows)


MODES = ("default", "bounded", "deferred")


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise argparse.ArgumentTypeError(f"unknown mode(s) {unknown} in {text!r}; choose from {', '.join(MODES)}")
    return modes


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    from fleetloc.estimator.shared_graph import GraphConfig
    from fleetloc.tools.commands import Parser, non_negative_float, non_negative_int, positive_float, team_size

    p = p or Parser(prog="python -m fleetloc.tools.bench_graph", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=team_size, default=20, help="simulated robots, at least 2 (default 20)")
    p.add_argument("--odom-hz", type=positive_float, default=20.0, help="odometry rate per robot in Hz (default 20)")
    p.add_argument("--meas-hz", type=positive_float, default=5.0,
                   help="robot measurement ticks per robot per second (default 5)")
    p.add_argument("--targets-per-tick", type=non_negative_int, default=1,
                   help="robot measurements per robot per measurement tick (0: every visible robot; default 1)")
    p.add_argument("--duration-s", type=positive_float, default=300.0, help="seconds of data (default 300)")
    p.add_argument("--flush-ms", type=positive_float, default=50.0,
                   help="data time in ms between two flushes (default 50)")
    p.add_argument("--lag-s", type=positive_float, default=10.0,
                   help="GraphConfig.lag_s of the bounded and deferred modes (default 10)")
    p.add_argument("--marginalize-every-s", type=positive_float, default=GraphConfig.marginalize_every_s,
                   help="GraphConfig.marginalize_every_s of the bounded and deferred modes (default %(default)s)")
    p.add_argument("--modes", type=_modes, default=list(MODES),
                   help="comma-separated, default all: default (unbounded), bounded (lag_s; flush marginalises "
                        "when due), deferred (lag_s; flush(marginalize=False), then marginalize() after the "
                        "estimates: outside the latency)")
    p.add_argument("--sample-s", type=positive_float, default=10.0,
                   help="data time in seconds between memory samples (default 10)")
    p.add_argument("--warmup-s", type=non_negative_float, default=60.0,
                   help="data time after which the window is full: rss_after_warmup_mb is sampled there (default 60)")
    p.add_argument("--read-cov", action="store_true",
                   help="read each robot's covariance at every flush too (default: poses only)")
    p.add_argument("--wall-limit-s", type=non_negative_float, default=0.0,
                   help="stop a mode after this wall time in seconds (default 0: never)")
    p.add_argument("--seed", type=non_negative_int, default=1, help="simulation seed (default 1)")
    p.add_argument("--in-process", action="store_true",
                   help="run the modes in this process (for profiling; default: one fresh process per mode)")
    p.add_argument("--json", metavar="OUT.json", help="also write the results here (default: printed only)")
    return p


def run(args: argparse.Namespace) -> int:
    from fleetloc.tools.commands import check_writable_file

    if args.json:
        check_writable_file("--json", args.json)
    out = run_bench(args)
    print(_summary(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


def register(subparsers) -> None:
    add_command(subparsers, "graph", "in-process SharedGraph load: latency, throughput, memory (default vs "
                "bounded)", __doc__, build_parser, run)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
