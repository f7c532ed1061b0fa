"""`fleetloc bench failover`: kill -9 the primary under the fleet load; how the hot standby takes over.

One run, all on 127.0.0.1, every part its own process:
  1. a Zenoh router (tools/secure_router.py with a plain router config, no TLS): robots, servers
     and this process all connect to it, so no robot's session depends on the server that dies;
  2. two `fleetloc serve --standby --mode client` processes (each its own log, both clients of the
     router): the first finds no primary and is the primary, the second follows its log stream as
     a hot standby;
  3. the simulated team of `fleetloc bench load` (datasets/sim_team.py, 20 robots by default) paced
     on the wall clock by --publishers processes (tools/bench_load.py's publishers, RobotClients);
  4. at --kill-at-s into the load, SIGKILL to the primary. This process listens to every estimate
     and to the server's liveliness token (fleetloc/<fleet>/server/alive).

Numbers (JSON keys):
  takeover_s            from the kill to the first estimate received after the router dropped the
                        primary's server token (the standby's; target <= 2 s)
  lost                  observations the publishers sent that are not in the final estimates
                        (sent - the sum of the robots' last n_obs; target 0)
  max_jump_m            the largest distance, over the robots, between the last position the primary
                        published and the first the standby published
  estimates_equal       whether every robot's first estimate from the standby equals the primary's
                        estimate of the same graph state (same stamp_ns and n_obs) within 1e-9 m
                        (estimates_max_diff_m: the largest difference in x, y [m] or theta [rad];
                        estimates_compared: robots for which the primary had published that state)
On a loaded machine takeover_s includes the standby's wait for a core: its worker notices the token's
DELETE at its next turn (at most 1/rate_hz after it), then publishes.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from fleetloc.tools.bench_load import (add_team_args, bench_main, paced_scene, prepare, publisher_procs, sent_times,
                                       serve_command)
from fleetloc.tools.commands import positive_float

KEYS = ("takeover_s", "lost", "max_jump_m", "estimates_equal", "estimates_max_diff_m", "estimates_compared")
#: two estimates of one graph state are equal when they differ by at most this [m, rad]
EQUAL_TOL = 1e-9


def register(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("failover", help="kill -9 the primary under load: standby takeover time, loss, "
                                                     "estimate jump", description=__doc__,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
    add_team_args(p, duration_s=30.0, keep="the servers' logs and stderr")
    p.add_argument("--kill-at-s", type=positive_float, default=None,
                   help="seconds into the load at which the primary is killed (default: half of --duration-s)")
    p.set_defaults(func=run)


class Listener:
    """Every estimate (robot, n_obs, stamp_ns, xyt, receive wall ns) and the server token's changes
    (PUT/DELETE, receive wall ns), from a client session on the router."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        from fleetloc.transports.zenoh_keys import FleetKeys
        from fleetloc.transports.zenoh_session import SessionOptions, open_session

        keys = FleetKeys("bench")
        self.lock = threading.Lock()
        self.estimates: list[tuple[str, int, int, tuple[float, float, float], int]] = []
        self.token: list[tuple[str, int]] = []
        self.session = open_session(SessionOptions(mode="client", connect=(endpoint,)), retry_s=30.0)
        self._subs = [self.session.declare_subscriber(keys.all_estimates, self._on_estimate),
                      self.session.liveliness().declare_subscriber(
                          keys.server_alive, lambda s: self._on_token("put" if s.kind == zenoh.SampleKind.PUT
                                                                      else "delete"), history=True)]

    def _on_estimate(self, sample) -> None:
        t = time.time_ns()
        d = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.estimates.append((d["robot"], d["n_obs"], d["stamp_ns"], tuple(d["xyt"]), t))

    def _on_token(self, kind: str) -> None:
        with self.lock:
            self.token.append((kind, time.time_ns()))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _wait_line(path: Path, text: str, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise SystemExit(f"bench failover: a process exited early: see {path}")
        time.sleep(0.05)
    raise SystemExit(f"bench failover: no {text!r} in {path} after {timeout_s:g} s")


def router_proc(work: Path, endpoint: str) -> subprocess.Popen:
    """A plain Zenoh router (no TLS, no ACL) listening on `endpoint`, ready when it returns."""
    from fleetloc.tools.secure_router import plain_router_config, start_router

    config = work / "router.json5"
    config.write_text(json.dumps(plain_router_config(endpoint)))
    return start_router(config, work / "router.out")


def takeover_numbers(listener: Listener, kill_ns: int) -> dict:
    """takeover_s, max_jump_m and the comparison of the standby's first estimates with the primary's
    (module docstring) from what the listener received."""
    with listener.lock:
        est, token = list(listener.estimates), list(listener.token)
    # the router drops the dead primary's token once it has handled everything that primary sent
    # (its data and its link's end come in order on one TCP stream): estimates received after the
    # token's DELETE are the standby's
    gone = [t for kind, t in token if kind == "delete" and t > kill_ns]
    if not gone:
        return {"takeover_s": None, "max_jump_m": None, "estimates_equal": False, "estimates_max_diff_m": None,
                "estimates_compared": 0}
    before = [e for e in est if e[4] < gone[0]]
    after = [e for e in est if e[4] >= gone[0]]
    first_after: dict[str, tuple] = {}
    for e in after:
        first_after.setdefault(e[0], e)
    last_before = {e[0]: e for e in before}
    by_state = {(e[0], e[1], e[2]): e for e in before}
    jumps, diffs = [], []
    for robot, e in first_after.items():
        if robot in last_before:
            jumps.append(float(np.hypot(*(np.subtract(e[3][:2], last_before[robot][3][:2])))))
        same = by_state.get((robot, e[1], e[2]))
        if same is not None:
            diffs.append(float(np.max(np.abs(np.subtract(e[3], same[3])))))
    first_t = min(e[4] for e in first_after.values()) if first_after else None
    return {"takeover_s": (first_t - kill_ns) / 1e9 if first_t is not None else None,
            "max_jump_m": max(jumps) if jumps else None,
            "estimates_equal": bool(diffs) and len(diffs) == len(first_after) and max(diffs) <= EQUAL_TOL,
            "estimates_max_diff_m": max(diffs) if diffs else None, "estimates_compared": len(diffs),
            "robots_after_takeover": len(first_after)}


def run(args: argparse.Namespace) -> int:
    from fleetloc.transports.zenoh_session import free_tcp_endpoint

    work, scene = prepare(args, "failover")
    kill_at_s = args.kill_at_s if args.kill_at_s is not None else args.duration_s / 2
    router_ep = free_tcp_endpoint()
    procs: dict[str, subprocess.Popen] = {}
    listener = None
    try:
        procs["router"] = router_proc(work, router_ep)
        for name, ready in (("primary", "this server is the primary"), ("standby", "following the primary")):
            cmd = serve_command(work / name, scene, args.rate_hz, args.lag_s,
                                ("--standby", "--mode", "client", "--connect", router_ep))
            procs[name] = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(work / f"{name}.err", "wb"))
            _wait_line(work / f"{name}.err", ready, procs[name])
        listener = Listener(router_ep)
        t0 = paced_scene(work, scene)
        pubs = publisher_procs(work, args.publishers, t0, router_ep)
        kill_ns = t0 + int(kill_at_s * 1e9)
        while time.time_ns() < kill_ns:
            time.sleep(0.01)
        kill_ns = time.time_ns()
        os.kill(procs["primary"].pid, signal.SIGKILL)
        print(f"bench failover: killed the primary (pid {procs['primary'].pid}) {kill_at_s:g} s into the load",
              file=sys.stderr, flush=True)
        for p in pubs:
            p.wait(args.duration_s + 120)
        sent_by = sent_times(work, args.publishers)
        sent = int(sum(len(v) for v in sent_by.values()))
        deadline = time.monotonic() + 30
        received = 0
        while time.monotonic() < deadline:  # the last estimates
            with listener.lock:
                last = {r: n for r, n, *_ in listener.estimates if r in sent_by}
            received = int(sum(last.values()))
            if received >= sent:
                break
            time.sleep(0.2)
        result = {**takeover_numbers(listener, kill_ns), "lost": sent - received, "sent": sent, "received": received,
                  "publishers_ok": all(p.returncode == 0 for p in pubs), "robots": args.robots,
                  "odom_hz": args.odom_hz, "meas_hz": args.meas_hz, "duration_s": args.duration_s,
                  "kill_at_s": kill_at_s, "token_events_s": [(k, (t - kill_ns) / 1e9) for k, t in listener.token], "rate_hz": args.rate_hz, "lag_s": args.lag_s, "work": str(work)}
    finally:
        if listener is not None:
            listener.close()
        for name in ("standby", "primary", "router"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(60)
                except subprocess.TimeoutExpired:
                    p.kill()
    print(json.dumps({k: result[k] for k in KEYS + ("sent", "received")}, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    ok = result["lost"] == 0 and result["takeover_s"] is not None and result["takeover_s"] <= 2.0
    return 0 if ok else 1


def main() -> int:
    return bench_main("failover", register, {})


if __name__ == "__main__":
    sys.exit(main())
