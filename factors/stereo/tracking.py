"""Robot names R0, R1, ... kept over frames (data association of the seed's Fig. 9).

Each frame's localized positions (supervisor frame) are assigned to the known names by the Hungarian
method (scipy.optimize.linear_sum_assignment) on Euclidean distance to each name's last position,
with a gate: a pair farther than `gate_m` is not a match. An unmatched position gets the next new
name; a name unseen for more than `max_missed` frames is retired (names are never reused).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist


@dataclass
class RobotNamer:
    gate_m: float = 0.15
    max_missed: int = 10
    prefix: str = "R"
    _last: dict[str, np.ndarray] = field(default_factory=dict)
    _missed: dict[str, int] = field(default_factory=dict)
    _next: int = 0

    @property
    def active(self) -> list[str]:
        return list(self._last)

    def update(self, positions_m: np.ndarray) -> list[str]:
        """Names for the (N, 2) positions of one frame, in their order."""
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        names = list(self._last)
        out: list[str | None] = [None] * len(pos)
        if names and len(pos):
            cost = cdist(pos, np.array([self._last[n] for n in names]))
            rows, cols = linear_sum_assignment(np.where(cost <= self.gate_m, cost, 1e6))
            for i, j in zip(rows, cols):
                if cost[i, j] <= self.gate_m:
                    out[i] = names[j]
        for i, name in enumerate(out):
            if name is None:
                name = out[i] = f"{self.prefix}{self._next}"
                self._next += 1
            self._last[name] = pos[i]
            self._missed[name] = 0
        for name in names:
            if name not in out:
                self._missed[name] += 1
                if self._missed[name] > self.max_missed:
                    del self._last[name], self._missed[name]
        return out  # type: ignore[return-value]
