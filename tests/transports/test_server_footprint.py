"""The server's import footprint: nothing heavy it does not use (its memory is a measured target)."""

from __future__ import annotations

import subprocess
import sys


def test_server_does_not_import_scipy_or_plotting():
    code = ("import sys, fleetloc.tools.serve, fleetloc.transports.server; "
            "print(sorted(m for m in ('scipy', 'matplotlib', 'torch', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stdout
