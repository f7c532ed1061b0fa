"""Containment of a failed estimator step: the observations that broke it are quarantined, the core rebuilt.

Why a rebuild: when iSAM2 fails an update (an indeterminate system, a numerical breakdown) it has
already taken the new values and factors into its state, so the same ISAM2 object fails every later
update ("key already exists", `map::at`). gtsam has no rollback, and a copy of the Bayes tree before
every update would cost more than the update. A failed step is rare (factors.bounds refuses the
inputs known to cause one), so containment rebuilds instead: a fresh FusionCore replays the
session's apply sequence (the write-ahead log, or the server's memory of it) with the suspects
excluded. That is the same work a restart of the server does, minus the restart.

Suspects: the measurements and landmarks whose factors were in the failed update
(SharedGraph.pending_sources), or, when there were none (an update of odometry alone, or a
marginalisation), every observation the step applied. The rule is deterministic, so a replay of
the log meets the same failure at the same step and quarantines the same observations: replay stays
equal to live, and a server recovering on a log that holds such an observation does not fail.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from fleetloc.factors import Observation
from fleetloc.factors.errors import FleetlocError, clip, one_line

MessageId = tuple[str, str, int]  # (robot, boot_id, seq)


class StepFailed(FleetlocError):
    """An estimator step could not be applied; the core that raised it is unusable (rebuild it).

    suspects: the observations to quarantine (see the module docstring); watermark_ns: the step."""

    def __init__(self, suspects: frozenset[MessageId], cause: BaseException, watermark_ns: int) -> None:
        self.suspects = suspects
        self.cause = cause
        self.watermark_ns = watermark_ns
        self.why = clip(one_line(f"{type(cause).__name__}: {cause}"), 200)
        self.event_index: int | None = None  # set by apply_events: the failed step's place in the sequence
        super().__init__(f"the estimator step to {watermark_ns} failed ({self.why}); "
                         f"{len(suspects)} observation(s) quarantined")


@dataclass
class Quarantine:
    """Observations the graph must not apply, with why (message id -> one-line reason)."""

    reasons: dict[MessageId, str] = field(default_factory=dict)

    def __contains__(self, message_id: MessageId) -> bool:
        return message_id in self.reasons

    def __len__(self) -> int:
        return len(self.reasons)

    def add(self, failed: StepFailed, only: set[MessageId] | None = None) -> set[MessageId]:
        """Quarantine a failed step's suspects (`only` those, when given); returns the new ones."""
        new = (set(failed.suspects) if only is None else set(only)) - self.reasons.keys()
        for message_id in new:
            self.reasons[message_id] = self.reason(failed.why)
        return new

    @staticmethod
    def reason(why: str) -> str:
        """The refusal reason of an observation quarantined because a step failed with `why`."""
        return f"quarantined: the estimator could not apply it ({why})"

    def with_also(self, ids) -> "Quarantine":
        """A copy that also holds `ids` (a trial of containment's bisection)."""
        return Quarantine({**self.reasons, **{m: "trial" for m in ids}})


#: rebuilds one containment may make (bisections included) before it gives up and raises
MAX_REBUILDS = 32


def apply_events(events: Iterable[Observation | int], core, publish: Callable[[set[str]], None] | None = None,
                 *, stop_after: int | None = None) -> int:
    """Feed a log's apply sequence to `core` the way the server did: observations to accept, step
    watermarks (ints) to step, with `publish(robots)` where the server published. Returns the number
    of observations applied. Raises StepFailed as the core does, with `event_index` set to the
    position of the step that failed; `stop_after`: stop after the event at that position."""
    n = 0
    for i, event in enumerate(events):
        if isinstance(event, int):
            try:
                core.step(event, publish=publish)
            except StepFailed as failed:
                failed.event_index = i
                raise
        else:
            core.accept(event)
            n += 1
        if i == stop_after:
            break
    return n


def replay_contained(events: Callable[[], Iterable[Observation | int]], make_core: Callable[[Quarantine], object],
                     quarantine: Quarantine, *,
                     publish_for: Callable[[object], Callable[[set[str]], None] | None] | None = None,
                     on_quarantine: Callable[[StepFailed, set[MessageId]], None] | None = None,
                     ) -> tuple[object, int]:
    """A core rebuilt from `events()` (called again for each attempt) that contains its failed steps.

    Each attempt makes a core with `make_core(quarantine)` and applies the events (publishing through
    `publish_for(core)` when given). A StepFailed's new suspects are narrowed by bisection (`isolate`)
    to the one that still fails the step alone, which is quarantined (`on_quarantine` is told), and
    the next attempt starts over; a second culprit in the same step is found by the next attempt.
    A failure with no new suspect is not any observation's doing, and more than MAX_REBUILDS
    rebuilds mean containment is not converging: either is raised. Returns (core, observations applied)."""
    rebuilds = 0
    while True:
        core = make_core(quarantine)
        publish = publish_for(core) if publish_for is not None else None
        try:
            return core, apply_events(events(), core, publish)
        except StepFailed as failed:
            suspects = set(failed.suspects) - quarantine.reasons.keys()
            rebuilds += 1
            if not suspects or rebuilds > MAX_REBUILDS:
                raise
            culprits, trials = isolate(events, make_core, quarantine, suspects, failed.event_index)
            rebuilds += trials
            new = quarantine.add(failed, only=culprits)
            if on_quarantine is not None:
                on_quarantine(failed, new)


def isolate(events: Callable[[], Iterable[Observation | int]], make_core: Callable[[Quarantine], object],
            quarantine: Quarantine, suspects: set[MessageId], event_index: int) -> tuple[set[MessageId], int]:
    """The suspect that fails the step at `event_index` with the others held back, found by halving:
    replay up to that step with one half of the candidates quarantined as a trial; if the step still
    fails, the culprit is in the other half, else in this one. log2(k) partial replays for k
    suspects (an update holds a step's new measurements: a handful to tens). Returns (the
    culprit(s), the trial replays made)."""
    candidates = sorted(suspects)
    trials = 0
    while len(candidates) > 1:
        kept, held = candidates[: len(candidates) // 2], candidates[len(candidates) // 2:]
        trials += 1
        try:
            apply_events(events(), make_core(quarantine.with_also(held)), stop_after=event_index)
        except StepFailed:
            candidates = kept  # it fails without `held`: a culprit is among `kept`
        else:
            candidates = held
    return set(candidates), trials
