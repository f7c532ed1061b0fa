"""Output layouts of common SSD / MobileNetV2 ONNX detector exports, and their decoding.

Three layouts are recognised (docs/architecture.md §6, seed 000: any ONNX detector):

- ``"tf"`` — TensorFlow Object Detection API export: ``detection_boxes [1,N,4]`` as
  (ymin, xmin, ymax, xmax) normalised to [0, 1], ``detection_classes [1,N]`` (label-map ids, 1-based,
  stored as floats), ``detection_scores [1,N]`` and optionally ``num_detections [1]`` (only the first
  ``num_detections`` rows are valid). Already non-maximum suppressed by the model.
- ``"torchvision"`` — torchvision detection export: ``boxes [N,4]`` (x_min, y_min, x_max, y_max) in
  pixels of the tensor fed to the model, ``labels [N]`` (int64 class ids), ``scores [N]``; a leading
  batch axis of 1 is accepted. Already suppressed by the model.
- ``"ssd"`` — raw SSD head: ``boxes [1,N,4]`` (x_min, y_min, x_max, y_max) normalised to [0, 1]
  (the pytorch-ssd / MobileNetV2-SSDLite convention; values > 1.5 are taken as pixels of the model
  input) and per-class ``scores [1,N,C]``; column c is class id c. Class-wise non-maximum
  suppression is applied by the caller (`cv2.dnn.NMSBoxes`).

Every decoder returns ``(boxes, class_ids, scores)`` with ``boxes`` (K,4) float64 as
(x_min, y_min, x_max, y_max) **normalised to the model input** (0..1 across its width/height).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fleetloc.factors.errors import FleetlocError

#: Layout names accepted by `OnnxDetector(layout=...)`.
LAYOUTS = ("tf", "torchvision", "ssd")


class DetectorError(FleetlocError):
    """A detector model cannot be used: missing/unreadable file, unknown input or output layout."""


@dataclass(frozen=True)
class OutputInfo:
    """What the model declares about one output: name, shape (None = dynamic axis), element type."""

    name: str
    shape: tuple[int | None, ...]
    type: str  # onnxruntime type string, e.g. "tensor(float)", "tensor(int64)"


@dataclass(frozen=True)
class OutputLayout:
    """The output names a layout reads (None = not present)."""

    kind: str
    boxes: str
    scores: str
    classes: str | None = None
    count: str | None = None


def _describe(outputs: Sequence[OutputInfo]) -> str:
    return ", ".join(f"{o.name}{list(o.shape)}:{o.type}" for o in outputs)


def _find(outputs: Sequence[OutputInfo], *names: str) -> OutputInfo | None:
    """The output whose lower-cased name equals one of `names`, or else ends with one of them."""
    for o in outputs:
        if o.name.lower() in names:
            return o
    for o in outputs:
        if any(o.name.lower().endswith(n) for n in names):
            return o
    return None


def _rank_ok(o: OutputInfo, rank: int, last: int | None = None) -> bool:
    if len(o.shape) != rank:
        return False
    return last is None or o.shape[-1] in (None, last)


def _layout_by_names(outputs: Sequence[OutputInfo], kind: str | None) -> OutputLayout | None:
    """Match by the layouts' conventional output names (kind None tries them all in order)."""
    if kind in (None, "tf"):
        boxes = _find(outputs, "detection_boxes")
        scores = _find(outputs, "detection_scores")
        classes = _find(outputs, "detection_classes")
        if boxes and scores and classes and _rank_ok(boxes, 3, 4):
            count = _find(outputs, "num_detections")
            return OutputLayout("tf", boxes.name, scores.name, classes.name, count.name if count else None)
    boxes = _find(outputs, "boxes", "bboxes")
    scores = _find(outputs, "scores", "confidences")
    if boxes is None or scores is None:
        return None
    labels = _find(outputs, "labels", "classes")
    if kind in (None, "torchvision") and labels is not None and len(boxes.shape) in (2, 3) \
            and boxes.shape[-1] in (None, 4) and len(scores.shape) == len(boxes.shape) - 1:
        return OutputLayout("torchvision", boxes.name, scores.name, labels.name)
    if kind in (None, "ssd") and _rank_ok(boxes, 3, 4) and len(scores.shape) == 3:
        return OutputLayout("ssd", boxes.name, scores.name)
    return None


def _layout_by_shapes(outputs: Sequence[OutputInfo], kind: str | None) -> OutputLayout | None:
    """Match unnamed outputs by rank and element type (only where that is unambiguous)."""
    if kind in (None, "ssd") and len(outputs) == 2:
        a, b = outputs
        for boxes, scores in ((a, b), (b, a)):
            if _rank_ok(boxes, 3, 4) and len(scores.shape) == 3 and scores.shape[-1] not in (None, 4):
                return OutputLayout("ssd", boxes.name, scores.name)
    if kind in (None, "torchvision") and len(outputs) == 3:
        boxes = [o for o in outputs if len(o.shape) == 2 and o.shape[-1] in (None, 4) and "float" in o.type]
        ints = [o for o in outputs if len(o.shape) == 1 and "int" in o.type]
        floats = [o for o in outputs if len(o.shape) == 1 and "float" in o.type]
        if len(boxes) == 1 and len(ints) == 1 and len(floats) == 1:
            return OutputLayout("torchvision", boxes[0].name, floats[0].name, ints[0].name)
    return None


def resolve_layout(outputs: Sequence[OutputInfo], layout: str = "auto") -> OutputLayout:
    """The layout of a model's outputs: by conventional names first, then by unambiguous shapes.

    Raises DetectorError naming the outputs when they fit no layout (or not the requested one).
    """
    if layout != "auto" and layout not in LAYOUTS:
        raise DetectorError(f"layout={layout!r}: unknown; choose 'auto' or one of {', '.join(LAYOUTS)}")
    kind = None if layout == "auto" else layout
    found = _layout_by_names(outputs, kind) or _layout_by_shapes(outputs, kind)
    if found is None:
        wanted = "none of the layouts " + ", ".join(LAYOUTS) if kind is None else f"not the {kind!r} layout"
        raise DetectorError(
            f"model outputs [{_describe(outputs)}] fit {wanted}: expected TF OD API "
            "detection_boxes/detection_classes/detection_scores[/num_detections], torchvision "
            "boxes[N,4]/labels[N]/scores[N], or raw SSD boxes[1,N,4] + scores[1,N,C]")
    return found


def _shape_error(layout: OutputLayout, what: str, arr: np.ndarray) -> DetectorError:
    return DetectorError(f"{layout.kind} layout: output {what} has shape {arr.shape}, which that layout "
                         "does not allow")


def decode(layout: OutputLayout, values: dict[str, np.ndarray], input_wh: tuple[int, int]
           ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Model outputs -> (boxes (K,4) normalised xyxy, class ids (K,) int64 or None, scores).

    For "tf" and "torchvision" the result is one row per detection: ``class_ids (K,)`` and
    ``scores (K,)``. For "ssd" ``class_ids`` is None and ``scores`` is the full (N, C) matrix
    (suppression and class choice happen in the caller). ``input_wh`` is the size of the tensor fed
    to the model, in pixels, used to normalise pixel boxes.
    """
    w_in, h_in = input_wh
    boxes = np.asarray(values[layout.boxes], dtype=np.float64)
    scores = np.asarray(values[layout.scores], dtype=np.float64)
    if layout.kind == "tf":
        classes = np.asarray(values[layout.classes])
        if boxes.ndim != 3 or boxes.shape[0] != 1 or boxes.shape[2] != 4:
            raise _shape_error(layout, layout.boxes, boxes)
        boxes, scores, classes = boxes[0], scores.reshape(-1), classes.reshape(-1)
        if not (len(scores) == len(classes) == len(boxes)):
            raise DetectorError(f"tf layout: {len(boxes)} boxes, {len(classes)} classes, {len(scores)} scores")
        if layout.count is not None:
            n = int(np.asarray(values[layout.count]).reshape(-1)[0])
            boxes, scores, classes = boxes[:n], scores[:n], classes[:n]
        xyxy = boxes[:, [1, 0, 3, 2]]
        return xyxy, np.rint(classes).astype(np.int64), scores
    if layout.kind == "torchvision":
        labels = np.asarray(values[layout.classes])
        if boxes.ndim == 3 and boxes.shape[0] == 1:
            boxes, scores, labels = boxes[0], scores.reshape(-1), labels.reshape(-1)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise _shape_error(layout, layout.boxes, boxes)
        if not (len(scores) == len(labels) == len(boxes)):
            raise DetectorError(f"torchvision layout: {len(boxes)} boxes, {len(labels)} labels, {len(scores)} scores")
        return boxes / np.array([w_in, h_in, w_in, h_in], dtype=np.float64), labels.astype(np.int64), scores
    # raw SSD
    if boxes.ndim != 3 or boxes.shape[0] != 1 or boxes.shape[2] != 4:
        raise _shape_error(layout, layout.boxes, boxes)
    if scores.ndim != 3 or scores.shape[0] != 1 or scores.shape[1] != boxes.shape[1]:
        raise _shape_error(layout, layout.scores, scores)
    boxes = boxes[0]
    if boxes.size and np.nanmax(np.abs(boxes)) > 1.5:  # pixel boxes of the model input
        boxes = boxes / np.array([w_in, h_in, w_in, h_in], dtype=np.float64)
    return boxes, None, scores[0]
