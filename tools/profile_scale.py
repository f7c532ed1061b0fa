"""Where the estimator's time goes as the fleet grows: the server's estimator alone, in process, with a
wall timer around each phase (`python -m fleetloc.tools.profile_scale --robots 10,100 --duration-s 30`).

The simulated team of `fleetloc bench scale` (datasets.sim_team: 20 Hz odometry, each robot measuring
its nearest visible robot at 5 Hz), fed unpaced to a FusionCore built as `fleetloc serve` builds it
(bounded graph with --lag-s, GraphConfig.newest_in_root), stepped every 1/rate_hz of DATA time to the
server's watermark rule, every robot's estimate with covariance after each step. Phases (wall
seconds, the process alone; run nothing beside it): iSAM2 updates, the marginalising updates and the
re-rooting update after each, the one joint marginal of the root per update, marginals read key by
key, the latest poses read after each update. CPU per observation is the whole loop's. --no-root runs
gtsam's default ordering instead (what the server ran before newest_in_root), for the comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np


class PhaseTimers:
    """Wall time of named phases, by wrapping methods of classes for the duration of a run."""

    def __init__(self) -> None:
        self.times: dict[str, list[float]] = defaultdict(list)
        self._undo: list[tuple[type, str, Callable]] = []

    def wrap(self, cls: type, name: str, phase: str | Callable[[tuple], str]) -> None:
        original = getattr(cls, name)
        times = self.times

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                times[phase(args) if callable(phase) else phase].append(time.perf_counter() - t0)

        setattr(cls, name, timed)
        self._undo.append((cls, name, original))

    def restore(self) -> None:
        for cls, name, original in reversed(self._undo):
            setattr(cls, name, original)
        self._undo.clear()

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: {"calls": len(v), "total_s": float(np.sum(v)), "mean_ms": float(np.mean(v) * 1e3),
                    "max_ms": float(np.max(v) * 1e3)} for k, v in sorted(self.times.items())}


def profile(robots: int, duration_s: float, *, lag_s: float = 10.0, rate_hz: float = 25.0, root: bool = True,
            seed: int = 0) -> dict:
    """One fleet size (module docstring): CPU per observation, step-time percentiles, the phases."""
    from fleetloc.datasets.sim_team import simulate_team
    from fleetloc.estimator import backend, bounded, shared_graph, timeline
    from fleetloc.estimator.fusion import FusionCore
    from fleetloc.estimator.graph_config import GraphConfig

    scene = simulate_team(robots, duration_s, odom_hz=20.0, meas_hz=5.0, max_targets=1, seed=seed,
                          arena_m=max(6.0, 2.0 * robots ** 0.5))
    cfg = GraphConfig(reference_robot="r0", reference_pose=scene.initial_poses["r0"], lag_s=lag_s, newest_in_root=root)
    core = FusionCore(cfg)
    seq: dict[str, int] = {}
    observations = []
    for obs in scene.observations:  # numbered as each robot's client would
        seq[obs.robot] = seq.get(obs.robot, -1) + 1
        observations.append(dataclasses.replace(obs, boot_id="profile", seq=seq[obs.robot]))
    timers = PhaseTimers()
    timers.wrap(bounded.FixedLag, "update", lambda a: "marginalising update" if a[0]._due else (
        "re-rooting update" if a[1].size() == 0 else "iSAM2 update"))
    timers.wrap(backend.FixedLagBackend, "joint", lambda a: "joint marginal (root)" if len(a[1]) > 2 else "joint marginal (pair)")
    timers.wrap(backend.FixedLagBackend, "marginal", "marginal key by key")
    timers.wrap(timeline.Timeline, "read_latest", "latest poses")
    timers.wrap(shared_graph.SharedGraph, "flush", "flush (all of an update)")
    period = int(1e9 / rate_hz)
    publish = lambda robots_: [core.estimate(r) for r in sorted(robots_)]  # noqa: E731 - what the server computes
    steps = []
    try:
        t, i = observations[0].stamp_ns + period, 0
        c0 = time.process_time()
        while i < len(observations):
            while i < len(observations) and observations[i].stamp_ns <= t:
                core.accept(observations[i])
                i += 1
            w = core.proposed_watermark(t)
            s0 = time.perf_counter()
            if w is not None:
                core.step(w, publish=publish)
            steps.append(time.perf_counter() - s0)
            t += period
        cpu = time.process_time() - c0
    finally:
        timers.restore()
    warm = np.array(steps[len(steps) // 3:]) * 1e3
    return {"robots": robots, "observations": len(observations), "cpu_s": cpu,
            "cpu_us_per_obs": cpu / len(observations) * 1e6, "linked": len(core.graph.linked),
            "step_ms_p50": float(np.percentile(warm, 50)), "step_ms_p99": float(np.percentile(warm, 99)),
            "step_ms_max": float(warm.max()), "newest_in_root": root, "phases": timers.summary()}


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.bench_scale import fleet_sizes

    p = argparse.ArgumentParser(prog="python -m fleetloc.tools.profile_scale", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=fleet_sizes, default=[10, 50, 100], help="fleet sizes (default 10,50,100)")
    p.add_argument("--duration-s", type=float, default=30.0, help="seconds of data per fleet size (default 30)")
    p.add_argument("--lag-s", type=float, default=10.0, help="the graph's window [s] (default 10)")
    p.add_argument("--no-root", action="store_true", help="gtsam's default ordering (newest_in_root off)")
    p.add_argument("--json", metavar="OUT.json", help="also write the results here")
    args = p.parse_args(argv)
    out = []
    for n in args.robots:
        r = profile(n, args.duration_s, lag_s=args.lag_s, root=not args.no_root)
        out.append(r)
        print(f"{n} robots: {r['cpu_us_per_obs']:.0f} us/obs, step p50 {r['step_ms_p50']:.1f} ms p99 "
              f"{r['step_ms_p99']:.0f} ms max {r['step_ms_max']:.0f} ms", flush=True)
        for name, ph in r["phases"].items():
            print(f"    {name:28s} {ph['calls']:6d} calls {ph['total_s']:7.2f} s  mean {ph['mean_ms']:7.2f} ms  "
                  f"max {ph['max_ms']:7.1f} ms", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
