"""The README's Python client runs as printed: against a real `fleetloc serve` on 127.0.0.1, in a
process of its own, and docs/connect.md shows the same code."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from fleetloc.transports.zenoh_session import free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[2]
README_ENDPOINT = "tcp/127.0.0.1:7557"


def _python_block(path: Path) -> str:
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)
    assert blocks, f"{path.name}: no python example"
    return blocks[0]


def test_the_readme_client_runs_against_a_live_server() -> None:
    code = _python_block(ROOT / "README.md")
    assert code == _python_block(ROOT / "docs" / "connect.md")  # one example, shown twice, never drifting
    assert README_ENDPOINT in code
    endpoint = free_tcp_endpoint()  # the README's port may be taken here: the same code on a free one
    server = subprocess.Popen([sys.executable, "-m", "fleetloc.tools.cli", "serve", "--listen", endpoint, "--no-log",
                               "--duration-s", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)  # the server's session is open before the client's first put
        run = subprocess.run([sys.executable, "-c", code.replace(README_ENDPOINT, endpoint)], capture_output=True,
                             text=True, timeout=60)
    finally:
        server.terminate()
        _, err = server.communicate(timeout=30)
    assert run.returncode == 0, run.stderr[-2000:]
    m = re.fullmatch(r"r1 at x=(-?[\d.]+) m, y=(-?[\d.]+) m, theta=(-?[\d.]+) rad, (\d+) observations\n", run.stdout)
    assert m, run.stdout
    x, y, theta, n = float(m[1]), float(m[2]), float(m[3]), int(m[4])
    # 3 s at 0.2 m/s turning at 0.1 rad/s from the reference pose (0, 0, 0): an arc of 0.6 m, 0.3 rad
    assert n == 30 and abs(theta - 0.3) < 1e-6 and abs(x - 0.591) < 0.005 and abs(y - 0.089) < 0.005, run.stdout
    assert "robot r1 sets the reference frame" in err
