"""kill -9 of the server during a stream, twice, then restart: nothing acknowledged is lost and the
recovered estimate equals the uninterrupted replay of the same observations (within 1e-6)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np

from live_helpers import FLEET, clients, final_xyt, scene, wait_until
from fleetloc.transports.log_source import load_log
from fleetloc.transports.mcap_read import log_files, read_observations
from fleetloc.transports.streamer import robots_of, stream
from fleetloc.transports.zenoh_session import free_tcp_endpoint


def _start_server(endpoint: str, log_dir, ref_pose, stderr) -> subprocess.Popen:
    pose = ",".join(f"{v:.17g}" for v in ref_pose)
    return subprocess.Popen([sys.executable, "-m", "fleetloc.tools.serve", "--fleet", FLEET, "--listen", endpoint,
                             "--log-dir", str(log_dir), "--reference-robot", "r0", f"--reference-pose={pose}",
                             "--status-every-s", "0"], stdout=subprocess.DEVNULL, stderr=stderr)


def test_kill_9_during_a_stream_loses_nothing_and_recovers_exactly(tmp_path):
    sc = scene(n=3, duration_s=16.0, seed=4)
    robots = robots_of(sc.observations)
    endpoint, log_dir = free_tcp_endpoint(), tmp_path / "log"
    errlog = open(tmp_path / "server.err", "wb")
    proc = _start_server(endpoint, log_dir, sc.initial_poses["r0"], errlog)
    kills = 0
    try:
        cs = clients(endpoint, robots)  # retries until the server listens
        done = threading.Event()
        t = threading.Thread(target=lambda: (stream(sc.observations, cs, speed=4.0), done.set()))
        t.start()
        rng = np.random.default_rng(7)
        for k in range(2):  # two kills at random points of the stream, each of a server that is up
            assert wait_until(lambda: len(log_files(log_dir)) == k + 1, 30.0)
            time.sleep(float(rng.uniform(0.3, 1.2)))
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            kills += 1
            proc = _start_server(endpoint, log_dir, sc.initial_poses["r0"], errlog)
        t.join(60)
        assert done.is_set()
        assert all(c.wait_acked(60.0, resend_every_s=1.0) for c in cs.values()), {r: c.unacked for r, c in cs.items()}
        per_robot = {r: sum(o.robot == r for o in sc.observations) for r in robots}

        def settled():
            snap = cs["r0"].snapshot(timeout_s=1.0)
            return snap if set(snap) == set(robots) and all(snap[r].n_obs == per_robot[r] for r in robots) else None

        assert wait_until(lambda: settled() is not None, 30.0, 0.2)
        snap = settled()
        for c in cs.values():
            c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        errlog.close()
    assert kills == 2 and proc.returncode == 0, (tmp_path / "server.err").read_text()[-2000:]
    assert len(log_files(log_dir)) == 3  # one file per server run: the kills really happened mid-log
    logged = list(read_observations(log_dir))
    ids = {(o.robot, o.seq) for o in logged}
    assert len(logged) == len(ids) == len(sc.observations)  # every observation logged once: none lost
    run = load_log(log_dir)  # the uninterrupted path: the same observations, in order, in one process
    replayed = final_xyt(run.core, robots)
    for r in robots:
        assert np.allclose(snap[r].xyt, replayed[r], atol=1e-6), (r, snap[r].xyt, replayed[r])
