"""What the long commands show of work in progress: tqdm bars on stderr (or nothing), and the
output of tasks that ran on a cluster's workers, printed here once they are done."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable


def progress_bar(enabled: bool, unit: str = "obs") -> Callable[[Iterable, str, int], Iterable] | None:
    """None when not `enabled`, else wrap(iterable, label, total): the iterable with a bar labelled
    `label` counting `unit`s (thousands shown as k), cleared when done."""
    if not enabled:
        return None
    from tqdm import tqdm

    def wrap(iterable: Iterable, label: str, total: int) -> Iterable:
        return tqdm(iterable, desc=f"{label:>13}", total=total, unit=unit, unit_scale=True, leave=False,
                    mininterval=0.5, file=sys.stderr)

    return wrap


def print_outputs(batch) -> None:
    """What each task of a tools.app.cluster Batch printed on its worker (stderr, then stdout), in the
    plan's order; nothing for an in-process batch, whose tasks printed as they ran."""
    for outcome in batch.outcomes:
        sys.stderr.write(outcome.stderr)
        sys.stdout.write(outcome.stdout)
    sys.stdout.flush()
