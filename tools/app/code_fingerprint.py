"""A fingerprint of the fleetloc code this process runs, so that a Dask worker running other code
(an older install, a checkout changed under a running report) refuses its task instead of returning
results that differ from the caller's (tools.app.cluster)."""

from __future__ import annotations

import functools
import hashlib
import importlib
from pathlib import Path

#: the packages whose files decide a replay's numbers: the code, and the noise models and maps they load
PACKAGES = ("fleetloc", "fleetloc.estimator", "fleetloc.factors", "fleetloc.transports", "fleetloc.datasets",
            "fleetloc.tools")
SUFFIXES = (".py", ".json", ".yaml", ".onnx")


@functools.cache
def code_fingerprint() -> str:
    """SHA-256 (first 16 hex digits) over every .py, .json, .yaml and .onnx file of PACKAGES, by their
    path inside the package and their bytes: equal on two machines exactly when they run the same code
    and data files (bytecode caches, tests and documents do not count). Computed once per process."""
    digest = hashlib.sha256()
    for name in PACKAGES:
        root = Path(importlib.import_module(name).__path__[0])
        for f in sorted(p for p in root.rglob("*") if p.suffix in SUFFIXES and "__pycache__" not in p.parts):
            digest.update(f"{name}/{f.relative_to(root).as_posix()}\0".encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()[:16]
