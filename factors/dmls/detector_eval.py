"""Recall and precision of a detector against ground-truth boxes (per class, IoU threshold).

Matching per image and class, greedily by descending score (the PASCAL VOC rule): a detection is a
true positive if its best still-unmatched ground-truth box of the same class has IoU >= `iou_min`
(default 0.5); one that matches none but overlaps an `ignore` box (too little of the object in
view) by IoU >= IGNORE_IOU_MIN = 0.3 counts neither way; any other detection (a duplicate of an
already matched box included) is a false positive. An unmatched non-ignore box is a miss.

    recall    = TP / (TP + FN)        precision = TP / (TP + FP)

Edge errors of the true positives (detected minus true x_min / x_max, pixels) are kept too: the
DMLS region of search uses exactly those two numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Protocol, Sequence

import numpy as np

from fleetloc.factors.dmls.detector import Detection, box_iou


#: A detection overlapping an `ignore` box by this IoU counts neither as right nor as wrong.
IGNORE_IOU_MIN = 0.3


class TruthBox(Protocol):
    """What matching needs of a ground-truth box (datasets.scenarios.dmls_detector_scenes.GroundTruthBox)."""

    label: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    ignore: bool


@dataclass
class ClassTally:
    """Counts of one class over many images, and the true positives' edge errors [px]."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    ignored: int = 0
    iou: list[float] = field(default_factory=list)
    dx_min_px: list[float] = field(default_factory=list)
    dx_max_px: list[float] = field(default_factory=list)

    @property
    def recall(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else None

    @property
    def precision(self) -> float | None:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else None

    def summary(self) -> dict:
        """JSON-ready: counts, recall, precision, mean IoU and edge-error statistics of the TPs."""
        def stats(v: list[float]) -> dict:
            a = np.abs(np.asarray(v, float))
            return {"mean_abs_px": float(a.mean()) if a.size else None,
                    "p95_abs_px": float(np.percentile(a, 95)) if a.size else None}
        return {"tp": self.tp, "fp": self.fp, "fn": self.fn, "ignored_detections": self.ignored,
                "recall": self.recall, "precision": self.precision,
                "mean_iou": float(np.mean(self.iou)) if self.iou else None,
                "x_min_err": stats(self.dx_min_px), "x_max_err": stats(self.dx_max_px)}


def _xyxy(b) -> tuple[float, float, float, float]:
    return (b.x_min, b.y_min, b.x_max, b.y_max)


def match_image(detections: Sequence[Detection], truth: Sequence[TruthBox], labels: Iterable[str],
                tallies: dict[str, ClassTally], iou_min: float = 0.5) -> None:
    """Add one image's matches to `tallies` (one ClassTally per label, created when missing)."""
    for label in labels:
        tally = tallies.setdefault(label, ClassTally())
        gts = [g for g in truth if g.label == label]
        used = [False] * len(gts)
        for det in sorted((d for d in detections if d.label == label), key=lambda d: -d.score):
            ious = [box_iou(_xyxy(det), _xyxy(g)) for g in gts]
            free = [k for k, g in enumerate(gts) if not g.ignore and not used[k] and ious[k] >= iou_min]
            if free:
                k = max(free, key=lambda j: ious[j])
                used[k] = True
                tally.tp += 1
                tally.iou.append(ious[k])
                tally.dx_min_px.append(det.x_min - gts[k].x_min)
                tally.dx_max_px.append(det.x_max - gts[k].x_max)
            elif any(g.ignore and ious[k] >= IGNORE_IOU_MIN for k, g in enumerate(gts)):
                tally.ignored += 1
            else:
                tally.fp += 1
        tally.fn += sum(1 for k, g in enumerate(gts) if not g.ignore and not used[k])
