"""A team calibrates from its own first session: `fleetloc calibrate LOG_DIR` on a real serve +
simulate log, then `fleetloc serve --noise-params calib.json` runs with that model (the estimates it
publishes are those of its observations passed through the model, not of the raw ones)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from fleetloc.datasets.mrclam_noise import NoiseParams
from fleetloc.datasets.sim_team import SimNoise
from fleetloc.tools.cli import main
from fleetloc.transports.log_source import load_log
from fleetloc.transports.mcap_log import read_estimates
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.zenoh_session import free_tcp_endpoint

CLI = [sys.executable, "-m", "fleetloc.tools.cli"]


def serve_and_simulate(log_dir, *serve_args: str, seed: int = 0, duration_s: float = 40.0) -> str:
    """A real `fleetloc serve` on a free loopback port, a 4-robot `fleetloc simulate` into it, then
    SIGTERM (a clean stop); the server's stderr."""
    endpoint = free_tcp_endpoint()
    err = log_dir.parent / f"{log_dir.name}.stderr"
    with err.open("w") as fh:
        server = subprocess.Popen([*CLI, "serve", "--listen", endpoint, "--log-dir", str(log_dir), "--status-every-s",
                                   "0", *serve_args], stderr=fh)
        try:
            deadline = time.monotonic() + 30
            while "fleetloc serve: fleet" not in err.read_text() and time.monotonic() < deadline:
                assert server.poll() is None, err.read_text()
                time.sleep(0.1)
            sim = subprocess.run([*CLI, "simulate", "--connect", endpoint, "--robots", "4", "--duration-s",
                                  str(duration_s), "--speed", "8", "--seed", str(seed)], capture_output=True, text=True,
                                 timeout=120)
            assert sim.returncode == 0 and "all acknowledged" in sim.stderr, sim.stderr[-2000:]
        finally:
            server.terminate()
            server.wait(timeout=60)
    assert server.returncode == 0, err.read_text()
    return err.read_text()


@pytest.fixture(scope="module")
def first_session(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("team") / "log"
    serve_and_simulate(log_dir)
    return log_dir


def test_calibrate_on_a_server_log_identifies_the_simulated_noise(first_session, tmp_path, capsys):
    out = tmp_path / "calib.json"
    assert main(["calibrate", str(first_session), "--out", str(out), "--mode", "relative"]) == 0
    assert "wrote" in capsys.readouterr().err
    params = NoiseParams.load(out)  # what --noise-params takes
    assert {r for r, *_ in params.odom_scale} == {"r0", "r1", "r2", "r3"}
    assert {o for o, _, _ in params.per_observer} == {"r0", "r1", "r2", "r3"}
    truth = SimNoise()  # what `fleetloc simulate` draws its white noise with
    assert 0.6 * truth.sigma_v < params.odom_sigma_v < 1.6 * truth.sigma_v
    for _, _, m in params.per_observer:
        assert 0.6 * truth.sigma_range_m < m.sigma_range_m < 1.6 * truth.sigma_range_m, m
        assert 0.6 * truth.sigma_bearing_rad < m.sigma_bearing_rad < 1.8 * truth.sigma_bearing_rad, m
        assert abs(m.bearing_bias_rad) < 0.01 and abs(m.range_bias_m) < 0.05, m  # the simulator has none
    # landmarks mode needs the map the graph was given, which a simulate log does not hold: said so
    assert main(["calibrate", str(first_session), "--out", str(tmp_path / "x.json")]) == 2
    assert "no landmark map" in capsys.readouterr().err


def test_a_server_started_with_a_calibration_file_uses_it(first_session, tmp_path):
    calib = tmp_path / "calib.json"
    assert main(["calibrate", str(first_session), "--out", str(calib), "--mode", "relative"]) == 0
    log_dir = tmp_path / "second"
    err = serve_and_simulate(log_dir, "--noise-params", str(calib), seed=3, duration_s=20.0)
    assert f"noise model {calib}" in err
    config, auto = read_sessions(log_dir)[-1].config
    assert json.loads(config.input_noise) == json.loads(calib.read_text())  # logged with the configuration
    published = [e for _, e in read_estimates(log_dir) if e.linked]
    assert len(published) >= 8

    def reproduced(run) -> int:
        """How many published estimates `run`'s live path gives bit for bit."""
        return sum(any(tuple(run.live[e.robot].xyt[i]) == e.xyt
                       for i in np.nonzero(run.live[e.robot].stamps_ns == e.stamp_ns)[0]) for e in published)

    assert reproduced(load_log(log_dir)) == len(published)  # the logged model, applied on replay
    raw = load_log(log_dir, dataclasses.replace(config, input_noise=None), auto_reference=auto)
    assert reproduced(raw) == 0  # the robots' own sigmas and no calibration give other estimates
    calibrated = next(o for o in load_log(log_dir).observations if o.KIND == "range_bearing")
    model = NoiseParams.load(calib).correlated().range_bearing(calibrated.robot, "robot")
    assert calibrated.sigma_range_m == model.sigma_range_m != SimNoise().sigma_range_m
