"""When the server steps: its estimate rate, lowered by itself under overload, and how far behind it is.

The worker alternates draining the intake and stepping the estimator (transports.server). A step's
cost grows with the fleet (each update re-eliminates the Bayes tree's root clique, a 3N x 3N dense
problem; each step publishes N estimates), and a step costs about the same whether it applies 10
observations or 1,000. At the asked rate `rate_hz` a fleet too large for the machine would step back
to back and still fall behind: the observations wait in the intake's channels longer and longer. So
the pacer keeps the share of wall time spent stepping at most `busy_max`: the period between two
step starts is

    period = min(max(1 / rate_hz, cost / busy_max), MAX_PERIOD_S),   cost = EWMA of step durations [s]

which lowers the step (and estimate) rate while steps are expensive, leaves the rest of the time to
the intake (decoding, admission, the log), and batches more observations per update, so each update's
fixed cost is shared by more of them. It goes back to rate_hz as soon as steps are cheap again. The
period never exceeds MAX_PERIOD_S: a step's cost also grows with the observations it applies, so a
load that needs more than busy_max of the worker would otherwise lengthen the period without end
(longer period, bigger batch, longer step); past it the server steps at least once a second and
falls behind, which the data age says.

Behind: the age of the estimates' data, `wall now - newest stamp applied` [s], measured at the end of
each step. At the asked rate it is the reorder delay plus about one period; a server that falls
behind sees it grow. `Pace` is what the status line shows: the rate asked and the rate stepped, the
data age, and whether the server degraded its rate.
"""

from __future__ import annotations

from dataclasses import dataclass

#: the share of the worker's wall time steps may take before the rate is lowered (the rest drains the
#: intake: on a loaded 2-core machine, decoding and admitting 5k obs/s takes about a third of a core)
BUSY_MAX = 0.6
#: the longest period between two steps [s] (at least one estimate a second; module docstring)
MAX_PERIOD_S = 1.0
#: weight of the newest step in the cost average (about the last 5 steps)
SMOOTHING = 0.2


@dataclass(frozen=True)
class Pace:
    """The step schedule at one instant: asked and stepped rates [Hz], the last step's wall cost [s],
    the age of the estimates' data [s] (None before a step applied data), and `degraded`: the rate
    was lowered below the asked one."""

    asked_hz: float
    step_hz: float
    cost_s: float
    behind_s: float | None

    @property
    def degraded(self) -> bool:
        return self.step_hz < 0.95 * self.asked_hz

    def line(self) -> str:
        """The status line's part: rate, and when degraded by how much and how far behind."""
        age = "" if self.behind_s is None else f" data age {self.behind_s * 1e3:.0f} ms"
        if not self.degraded:
            return f"steps {self.step_hz:.0f} Hz{age}"
        return (f"BEHIND: steps {self.step_hz:.1f} Hz of {self.asked_hz:g} asked (step {self.cost_s * 1e3:.0f} ms)"
                f"{age}")


class StepPacer:
    """The worker's step schedule (module docstring). Times are the caller's: monotonic seconds for
    the schedule, wall nanoseconds for the data age."""

    def __init__(self, rate_hz: float, busy_max: float = BUSY_MAX) -> None:
        if not rate_hz > 0 or not 0 < busy_max <= 1:
            raise ValueError(f"StepPacer(rate_hz={rate_hz!r}, busy_max={busy_max!r}): rate > 0, busy_max in (0, 1]")
        self.asked_period = 1.0 / rate_hz
        self.busy_max = busy_max
        self.cost_s = 0.0
        self._next: float | None = None
        self._behind_s: float | None = None
        self._steps = 0

    @property
    def period(self) -> float:
        """Seconds between two step starts now."""
        return min(max(self.asked_period, self.cost_s / self.busy_max), max(MAX_PERIOD_S, self.asked_period))

    def due(self, now: float) -> bool:
        """Whether a step is due at `now` (the first one period after the pacer was first asked)."""
        return now >= self.next_at(now)

    def next_at(self, now: float) -> float:
        """When the next step is due (monotonic s)."""
        if self._next is None:
            self._next = now + self.asked_period
        return self._next

    def stepped(self, started: float, ended: float, wall_ns: int, applied_ns: int | None) -> None:
        """A step ran from `started` to `ended` (monotonic s); `applied_ns` the newest stamp it has
        applied (None: none yet), `wall_ns` the wall clock at its end."""
        cost = max(0.0, ended - started)
        self.cost_s = cost if self._steps == 0 else (1.0 - SMOOTHING) * self.cost_s + SMOOTHING * cost
        self._steps += 1
        self._next = started + self.period
        if applied_ns is not None:
            self._behind_s = max(0.0, (wall_ns - applied_ns) * 1e-9)

    def pace(self) -> Pace:
        return Pace(1.0 / self.asked_period, 1.0 / self.period, self.cost_s, self._behind_s)
