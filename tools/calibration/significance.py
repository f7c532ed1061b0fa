"""Standard errors of the calibration parameters and which of them the data determine.

The parameters' covariance is the inverse of the Schur complement S of the pose block in the
normal equations (gauss_newton.schur_solve), at the solution, with every sigma inflated for its time
correlation (correlation.Inflation.row_factors): independent factors for correlated errors would
claim more information than the log holds. A parameter is

* fixed (never estimated): Param.why_fixed says why (e.g. not in the output model);
* not identified: its standard error is more than NOT_IDENTIFIED times its prior's sd, i.e. the
  log holds less than (1/0.5^2 - 1) = 3x the information of the weak prior that keeps it at nominal
  (a log too short, a sensor that saw too little, a motion that does not excite it): it keeps its
  nominal value, and the report names it and gives both numbers;
* not significant: within one standard error of nominal (as the truth-based identification
  decides, datasets.tiers_identify.SIGNIFICANCE): nominal kept;
* applied otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleetloc.tools.calibration.gauss_newton import schur_solve
from fleetloc.tools.calibration.solver import Evaluator, Solution

NOT_IDENTIFIED = 0.5
SIGNIFICANCE = 1.0


@dataclass(frozen=True)
class Estimate:
    """One parameter: estimate, standard error (NaN when fixed), nominal, whether applied, and why not."""

    name: str
    value: float
    se: float
    nominal: float
    applied: bool
    why: str

    @property
    def used(self) -> float:
        """The value the output model takes."""
        return self.value if self.applied else self.nominal


def standard_errors(ev: Evaluator, sol: Solution, row_factors: np.ndarray | None = None) -> np.ndarray:
    """sd of every parameter (NaN for fixed ones), sigmas scaled per raw row by `row_factors`."""
    lin = ev.linearise(sol, row_factors)
    _, _, (_, _, s, _) = schur_solve(lin)
    se = np.full(len(sol.theta), np.nan)
    if len(ev.free_idx):
        se[ev.free_idx] = np.sqrt(np.maximum(np.diag(np.linalg.inv(s)), 0.0))
    return se


def judge(ev: Evaluator, theta: np.ndarray, se: np.ndarray) -> tuple[Estimate, ...]:
    """Each parameter's verdict (module docstring)."""
    out = []
    for i, p in enumerate(ev.problem.params):
        v, e = float(theta[i]), float(se[i])
        if not p.free:
            out.append(Estimate(p.name, p.nominal, float("nan"), p.nominal, False, f"fixed: {p.why_fixed}"))
        elif e > NOT_IDENTIFIED * p.prior_sigma:
            out.append(Estimate(p.name, v, e, p.nominal, False,
                                f"not identified: the log determines it to +-{e:.3g}, not much better than the "
                                f"prior's +-{p.prior_sigma:.3g} (too short, or too little observed or excited)"))
        elif abs(v - p.nominal) <= SIGNIFICANCE * e:
            out.append(Estimate(p.name, v, e, p.nominal, False,
                                f"not significant: {v - p.nominal:+.3g} from nominal, within its standard error {e:.3g}"))
        else:
            out.append(Estimate(p.name, v, e, p.nominal, True, ""))
    return tuple(out)
