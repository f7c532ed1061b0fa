"""Equality of identified models up to floating-point noise.

An identification is a long chain of numpy/scipy reductions and iterative fits: the same data gives
the same model bit for bit on one build, but not across numpy/BLAS builds (a reduction's summation
order differs; MRCLAM's side-slip sigma moved by 2e-9 relative between two). The committed models
must be what the data gives, not the bits one build gives: equal to 1e-6 relative."""

from __future__ import annotations

import dataclasses
import math

REL = 1e-6


def assert_close(got, want, rel: float = REL, path: str = "") -> None:
    """Recursive equality of dataclasses, dicts, sequences and scalars; floats to `rel` relative."""
    if dataclasses.is_dataclass(got) and not isinstance(got, type):
        assert type(got) is type(want), (path, type(got), type(want))
        for f in dataclasses.fields(got):
            assert_close(getattr(got, f.name), getattr(want, f.name), rel, f"{path}.{f.name}")
    elif isinstance(got, dict):
        assert isinstance(want, dict) and got.keys() == want.keys(), (path, sorted(got), sorted(want))
        for k in got:
            assert_close(got[k], want[k], rel, f"{path}[{k!r}]")
    elif isinstance(got, (list, tuple)):
        assert isinstance(want, (list, tuple)) and len(got) == len(want), (path, got, want)
        for i, (a, b) in enumerate(zip(got, want)):
            assert_close(a, b, rel, f"{path}[{i}]")
    elif isinstance(got, float) and isinstance(want, (float, int)) and not isinstance(want, bool):
        assert math.isclose(got, want, rel_tol=rel, abs_tol=1e-15), (path, got, want)
    else:
        assert got == want, (path, got, want)
