"""Object detector of the DMLS front-end (seed 000): image -> boxes, labels, scores.

The Detector robot's CNN gives the Pawn's bounding box, whose horizontal pixel extent
``x_min .. x_max`` selects the costmap region of search (docs/architecture.md §6). Any ONNX detector
exported in one of the common SSD / MobileNetV2 layouts (`detector_layouts`) runs here with
onnxruntime on the CPU; `default_detector()` loads the small model shipped in ``models/`` (trained
on rendered scenes by ``tools/train_detector.py``; its measured recall/precision are in the json
beside it).

Pre-processing: the RGB uint8 image is resized (cv2, INTER_AREA when shrinking) to the model's
fixed input size (or `input_size`, or kept as is for a fully dynamic input), laid out NHWC or NCHW
and given the model's element type (uint8 as is; float scaled linearly from 0..255 to
`input_range`, default 0..1). Boxes come back in pixels of the **original** image, clipped to it.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import cv2
import numpy as np

from fleetloc.factors.dmls.detector_layouts import DetectorError, OutputInfo, decode, resolve_layout
from fleetloc.factors.errors import ValidationError

__all__ = ["LABELS", "Detection", "Detector", "DetectorError", "OnnxDetector", "default_detector",
           "DEFAULT_MODEL", "box_iou"]

#: Classes of the shipped model.
LABELS = ("pawn", "adversary", "docking_station")
#: The shipped model and its metadata json (same stem).
DEFAULT_MODEL = Path(__file__).with_name("models") / "dmls_detector.onnx"
#: Label names that mean "no object" (dropped).
_BACKGROUND = {"background", "__background__", "bg"}
_ELEMENT_TYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(float16)": np.float16}


@dataclass(frozen=True)
class Detection:
    """One box in pixel coordinates of the input image (x to the right, y down, edges in pixels)."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    label: str
    score: float

    def __post_init__(self) -> None:
        for field in ("x_min", "y_min", "x_max", "y_max", "score"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValidationError(field, value, "must be a finite number")
        if self.x_max < self.x_min or self.y_max < self.y_min:
            raise ValidationError("box", (self.x_min, self.y_min, self.x_max, self.y_max),
                                  "needs x_min <= x_max and y_min <= y_max")

    @property
    def width(self) -> float:
        return self.x_max - self.x_min

    @property
    def height(self) -> float:
        return self.y_max - self.y_min

    @property
    def center_x(self) -> float:
        return 0.5 * (self.x_min + self.x_max)

    def iou(self, other: "Detection | Sequence[float]") -> float:
        """Intersection over union with another box (a Detection or x_min, y_min, x_max, y_max)."""
        b = (other.x_min, other.y_min, other.x_max, other.y_max) if isinstance(other, Detection) else other
        return box_iou((self.x_min, self.y_min, self.x_max, self.y_max), b)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two (x_min, y_min, x_max, y_max) boxes; 0 when both are empty."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


class Detector(Protocol):
    """Anything that turns an HxWx3 uint8 RGB image into detections."""

    def detect(self, image: np.ndarray) -> list[Detection]: ...


def check_image(image: object) -> np.ndarray:
    """The image as an HxWx3 uint8 array, or ValidationError naming its shape/dtype."""
    if not isinstance(image, np.ndarray):
        raise ValidationError("image", type(image).__name__, "must be a numpy array (HxWx3 uint8 RGB)")
    desc = f"shape {image.shape}, dtype {image.dtype}"
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValidationError("image", desc, "must have shape HxWx3 (RGB)")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValidationError("image", desc, "is empty")
    if image.dtype != np.uint8:
        raise ValidationError("image", desc, "must be uint8 (0..255)")
    return image


def _labels_from(raw: object, source: str) -> dict[int, str]:
    """A class-id -> name map from a sequence (index = id) or a mapping; background names dropped."""
    if isinstance(raw, Mapping):
        items = [(int(k), v) for k, v in raw.items()]
    elif isinstance(raw, Sequence) and not isinstance(raw, str):
        items = list(enumerate(raw))
    else:
        raise ValidationError("labels", raw, f"({source}) must be a sequence (index = class id) or a mapping id -> name")
    out: dict[int, str] = {}
    for k, v in items:
        if v is None or str(v).lower() in _BACKGROUND:
            continue
        if not isinstance(v, str) or not v:
            raise ValidationError("labels", raw, f"({source}) names must be non-empty strings or None")
        out[k] = v
    return out


def _sidecar(model_path: Path) -> dict:
    """The metadata json beside the model (same stem), or {}."""
    path = model_path.with_suffix(".json")
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DetectorError(f"{path}: unreadable model metadata ({exc})") from exc


class OnnxDetector:
    """An ONNX detector run with onnxruntime on the CPU (see the module docstring for the maths).

    Parameters
    ----------
    model_path: the .onnx file.
    labels: class id -> name, as a sequence (index = id; ``None``/"background" entries are dropped)
        or a mapping. Default: the model's metadata property ``labels`` (json), else ``labels`` in
        the json beside the model, else the id as a string (raw SSD: column 0 taken as background).
        Detections whose class id `labels` does not name are dropped.
    score_threshold: minimum score kept (0..1).
    input_size: (width, height) in pixels fed to a model with a dynamic input; must equal a fixed one.
    layout: "auto" (by output names, then shapes), "tf", "torchvision" or "ssd".
    input_layout: "NCHW"/"NHWC" when the model's input shape does not tell (channel axis dynamic).
    input_range: (lo, hi) that 0..255 maps to for float inputs (default from metadata, else 0..1).
    nms_iou_threshold: class-wise NMS overlap for the raw SSD layout.
    max_detections: at most this many detections, best first.
    threads: onnxruntime intra-op threads (1 keeps a shared machine calm and results repeatable).
    """

    def __init__(self, model_path: str | Path, *, labels: Sequence[str | None] | Mapping[int, str] | None = None,
                 score_threshold: float = 0.5, input_size: tuple[int, int] | None = None, layout: str = "auto",
                 input_layout: str | None = None, input_range: tuple[float, float] | None = None,
                 nms_iou_threshold: float = 0.45, max_detections: int = 100, threads: int = 1) -> None:
        import onnxruntime as ort

        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise DetectorError(f"{self.model_path}: detector model file not found")
        if not (0.0 <= score_threshold <= 1.0):
            raise ValidationError("score_threshold", score_threshold, "must be in [0, 1]")
        if not (0.0 < nms_iou_threshold <= 1.0):
            raise ValidationError("nms_iou_threshold", nms_iou_threshold, "must be in (0, 1]")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(self.model_path), sess_options=opts,
                                                 providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise DetectorError(f"{self.model_path}: not a loadable ONNX model ({exc})") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        side = _sidecar(self.model_path)
        outputs = [OutputInfo(o.name, tuple(d if isinstance(d, int) else None for d in o.shape), o.type)
                   for o in self._session.get_outputs()]
        self.layout = resolve_layout(outputs, layout)
        self._init_input(input_size, input_layout)
        rng = input_range or side.get("input_range") or (json.loads(meta["input_range"]) if "input_range" in meta else None)
        self.input_range = (0.0, 1.0) if rng is None else (float(rng[0]), float(rng[1]))
        if labels is not None:
            self.labels = _labels_from(labels, "labels argument")
        elif "labels" in meta:
            self.labels = _labels_from(json.loads(meta["labels"]), "model metadata")
        elif "labels" in side:
            self.labels = _labels_from(side["labels"], "metadata json")
        else:
            self.labels = None
        if self.labels == {}:
            raise ValidationError("labels", labels, "names no class: every detection would be dropped")
        self.score_threshold = float(score_threshold)
        self.nms_iou_threshold = float(nms_iou_threshold)
        self.max_detections = int(max_detections)

    def _init_input(self, input_size: tuple[int, int] | None, input_layout: str | None) -> None:
        """Channel order, element type and spatial size from the model's first input."""
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise DetectorError(f"{self.model_path}: expected one image input, model has "
                                f"{[i.name for i in inputs]}")
        spec = inputs[0]
        shape = [d if isinstance(d, int) else None for d in spec.shape]
        if len(shape) not in (3, 4):
            raise DetectorError(f"input {spec.name}{spec.shape}: expected an image tensor [1,H,W,3], [1,3,H,W] or [3,H,W]")
        self._batched = len(shape) == 4
        hw = shape[1:] if self._batched else shape
        if input_layout is None:
            if hw[0] == 3 and hw[2] != 3:
                input_layout = "NCHW"
            elif hw[2] == 3:
                input_layout = "NHWC"
            else:
                raise DetectorError(f"input {spec.name}{spec.shape}: cannot tell the channel axis; pass input_layout='NCHW' or 'NHWC'")
        if input_layout not in ("NCHW", "NHWC"):
            raise ValidationError("input_layout", input_layout, "must be 'NCHW' or 'NHWC'")
        self.input_layout = input_layout
        if spec.type not in _ELEMENT_TYPES:
            raise DetectorError(f"input {spec.name}: element type {spec.type} not supported (uint8, float, float16)")
        self._input_name, self._input_dtype = spec.name, _ELEMENT_TYPES[spec.type]
        h, w = (hw[1], hw[2]) if input_layout == "NCHW" else (hw[0], hw[1])
        if input_size is not None:
            iw, ih = int(input_size[0]), int(input_size[1])
            if iw < 1 or ih < 1 or (w is not None and w != iw) or (h is not None and h != ih):
                raise ValidationError("input_size", input_size, f"model input {spec.name} is {spec.shape} "
                                      f"({input_layout}); give (width, height) matching its fixed axes")
            w, h = iw, ih
        self.input_size = None if w is None or h is None else (w, h)  # None: image fed at its own size

    def _prepare(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """Resized, laid-out, typed tensor and its (width, height)."""
        h0, w0 = image.shape[:2]
        w, h = self.input_size or (w0, h0)
        if (w, h) != (w0, h0):
            image = np.ascontiguousarray(image)  # cv2 wants C order (a BGR->RGB view is not)
            interp = cv2.INTER_AREA if w < w0 and h < h0 else cv2.INTER_LINEAR
            image = cv2.resize(image, (w, h), interpolation=interp)
        x: np.ndarray = image
        if self._input_dtype != np.uint8:
            lo, hi = self.input_range
            x = (image.astype(np.float32) * np.float32((hi - lo) / 255.0) + np.float32(lo)).astype(self._input_dtype)
        if self.input_layout == "NCHW":
            x = x.transpose(2, 0, 1)
        if self._batched:
            x = x[None]
        return np.ascontiguousarray(x), (w, h)

    def _label(self, class_id: int) -> str | None:
        if self.labels is None:
            return str(class_id)
        return self.labels.get(class_id)

    def detect(self, image: np.ndarray) -> list[Detection]:
        """Detections in pixels of `image` (HxWx3 uint8 RGB), best score first."""
        image = check_image(image)
        h0, w0 = image.shape[:2]
        tensor, input_wh = self._prepare(image)
        names = [o.name for o in self._session.get_outputs()]
        values = dict(zip(names, self._session.run(None, {self._input_name: tensor})))
        boxes, class_ids, scores = decode(self.layout, values, input_wh)
        boxes = boxes * np.array([w0, h0, w0, h0], dtype=np.float64)
        if class_ids is None:
            boxes, class_ids, scores = self._suppress(boxes, scores)
        found: list[Detection] = []
        for box, cid, score in zip(boxes, class_ids, scores):
            label = self._label(int(cid))
            if label is None or not score >= self.score_threshold or not np.all(np.isfinite(box)):
                continue
            x0, y0 = float(np.clip(box[0], 0, w0)), float(np.clip(box[1], 0, h0))
            x1, y1 = float(np.clip(box[2], 0, w0)), float(np.clip(box[3], 0, h0))
            if x1 > x0 and y1 > y0:
                found.append(Detection(x0, y0, x1, y1, label, float(score)))
        found.sort(key=lambda d: -d.score)
        return found[: self.max_detections]

    def _suppress(self, boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw SSD: per class column, threshold then cv2.dnn.NMSBoxes; background columns skipped."""
        out_boxes, out_ids, out_scores = [], [], []
        xywh = np.column_stack([boxes[:, 0], boxes[:, 1], boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
        for c in range(scores.shape[1]):
            if (self.labels is None and c == 0) or (self.labels is not None and c not in self.labels):
                continue
            col = scores[:, c]
            cand = np.flatnonzero(col >= self.score_threshold)
            if cand.size == 0:
                continue
            keep = cv2.dnn.NMSBoxes(xywh[cand].tolist(), col[cand].tolist(), self.score_threshold,
                                    self.nms_iou_threshold, top_k=self.max_detections)
            keep = cand[np.asarray(keep, dtype=np.int64).reshape(-1)]
            out_boxes.append(boxes[keep])
            out_ids.append(np.full(keep.size, c, dtype=np.int64))
            out_scores.append(col[keep])
        if not out_boxes:
            return np.zeros((0, 4)), np.zeros(0, dtype=np.int64), np.zeros(0)
        return np.concatenate(out_boxes), np.concatenate(out_ids), np.concatenate(out_scores)


def default_detector(*, score_threshold: float | None = None) -> OnnxDetector:
    """The shipped model (``models/dmls_detector.onnx``) with the threshold stated in its json."""
    side = _sidecar(DEFAULT_MODEL)
    thr = score_threshold if score_threshold is not None else float(side.get("score_threshold", 0.5))
    return OnnxDetector(DEFAULT_MODEL, score_threshold=thr)
