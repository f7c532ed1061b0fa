"""The progress bar of the long commands: tqdm on stderr, or nothing."""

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
