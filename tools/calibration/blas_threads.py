"""One BLAS thread while the calibration runs.

Its linear algebra is many small banded factorisations and solves; OpenBLAS's threads cost more
than they give there, and on a loaded machine they spin (measured: a 447-row band of width 22,
3 s a factorisation with the default threads, milliseconds with one). threadpoolctl is not a
dependency, so the two OpenBLAS builds numpy and scipy bring are set through their own
`*_set_num_threads` entry points, found in the loaded libraries; where none is found nothing changes.
"""

from __future__ import annotations

import ctypes
from contextlib import contextmanager
from typing import Iterator

_SETTERS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
            ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
            ("openblas_set_num_threads", "openblas_get_num_threads"))


def _libraries() -> list[tuple[object, object]]:
    import numpy  # noqa: F401  (load both BLAS builds before looking for them)
    import scipy.linalg  # noqa: F401

    found = []
    try:
        paths = sorted({line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower() and ".so" in line})
    except OSError:
        return found
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _SETTERS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                found.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return found


@contextmanager
def single_blas_thread() -> Iterator[None]:
    libs = _libraries()
    before = [int(get()) for _, get in libs]
    for set_, _ in libs:
        set_(1)
    try:
        yield
    finally:
        for (set_, _), n in zip(libs, before):
            set_(n)
