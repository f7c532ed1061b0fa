"""OnnxDetector on tiny fixture models of each export layout, and its errors on bad input.

The fixtures (tests/factors/dmls/fixtures/*.onnx, built by make_fixtures.py with the `onnx` helper)
output fixed boxes with scores proportional to the image's brightest pixel.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

from fleetloc.factors.dmls.detector import Detection, DetectorError, OnnxDetector, box_iou
from fleetloc.factors.dmls.detector_layouts import OutputInfo, resolve_layout
from fleetloc.factors.errors import FleetlocError, ValidationError

FIX = Path(__file__).parent / "fixtures"
_spec = importlib.util.spec_from_file_location("dmls_fixtures", FIX / "make_fixtures.py")
_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_fixtures)
EXPECTED = _fixtures.EXPECTED

W, H = 640, 480
WHITE = np.full((H, W, 3), 255, np.uint8)


def _boxes(dets: list[Detection]) -> np.ndarray:
    return np.array([[d.x_min, d.y_min, d.x_max, d.y_max] for d in dets])


def test_tf_layout_nhwc_uint8_respects_num_detections_and_label_map():
    det = OnnxDetector(FIX / "tf_nhwc_uint8.onnx", labels=["background", "pawn", "adversary", "docking_station"])
    assert det.layout.kind == "tf" and det.input_layout == "NHWC" and det.input_size is None
    dets = det.detect(WHITE)
    e = EXPECTED["tf_nhwc_uint8"]
    # num_detections = 2: the third row (score 0.95) is not a detection
    assert [d.label for d in dets] == ["pawn", "docking_station"]
    want = np.array(e["boxes"][:2])[:, [1, 0, 3, 2]] * [W, H, W, H]
    np.testing.assert_allclose(_boxes(dets), want, atol=1e-3)
    np.testing.assert_allclose([d.score for d in dets], e["scores"][:2], atol=1e-6)


def test_tf_scores_follow_the_image_so_the_input_is_really_fed():
    det = OnnxDetector(FIX / "tf_nhwc_uint8.onnx", score_threshold=0.5)
    assert det.detect(np.zeros((H, W, 3), np.uint8)) == []
    grey = np.full((H, W, 3), 153, np.uint8)  # max = 0.6 of full scale: scores 0.54, 0.36
    dets = det.detect(grey)
    assert [d.label for d in dets] == ["1"]  # no labels given: the class id as text
    assert dets[0].score == pytest.approx(0.9 * 153 / 255, abs=1e-5)


def test_torchvision_layout_scales_pixel_boxes_from_model_input_to_image():
    det = OnnxDetector(FIX / "torchvision_nchw_float.onnx", labels={1: "pawn", 2: "adversary"})
    assert det.layout.kind == "torchvision" and det.input_layout == "NCHW" and det.input_size == (160, 120)
    dets = det.detect(WHITE)
    e = EXPECTED["torchvision_nchw_float"]
    # label 3 is not in the mapping and its score is under the threshold anyway; labels 1, 2 kept
    assert [d.label for d in dets] == ["pawn", "adversary"]
    np.testing.assert_allclose(_boxes(dets), np.array(e["boxes"][:2]) * (W / 160), atol=1e-4)
    # a float model sees 0..1: a white image gives the full constant scores
    np.testing.assert_allclose([d.score for d in dets], e["scores"][:2], atol=1e-6)


def test_torchvision_unmapped_class_is_dropped_and_threshold_applies():
    det = OnnxDetector(FIX / "torchvision_nchw_float.onnx", labels={2: "adversary", 3: "dock"}, score_threshold=0.1)
    assert [d.label for d in det.detect(WHITE)] == ["adversary", "dock"]


def test_raw_ssd_layout_found_by_shapes_with_classwise_nms():
    det = OnnxDetector(FIX / "ssd_nchw_float.onnx", labels=[None, "pawn", "adversary"])
    assert det.layout.kind == "ssd"  # outputs are named loc/conf: matched by shape
    dets = det.detect(WHITE)
    e = EXPECTED["ssd_nchw_float"]
    assert box_iou(e["boxes"][0], e["boxes"][1]) > 0.45  # rows 0, 1 really overlap
    # row 1 suppressed by row 0 (same class), row 2 kept (other class), row 3 is background
    assert [(d.label, round(d.score, 3)) for d in dets] == [("pawn", 0.9), ("adversary", 0.7)]
    np.testing.assert_allclose(_boxes(dets), np.array([e["boxes"][0], e["boxes"][2]]) * [W, H, W, H], atol=1e-3)


def test_raw_ssd_without_labels_skips_column_zero_and_nms_off_keeps_both():
    det = OnnxDetector(FIX / "ssd_nchw_float.onnx", nms_iou_threshold=1.0)
    labels = sorted((d.label, round(d.score, 3)) for d in det.detect(WHITE))
    assert labels == [("1", 0.8), ("1", 0.9), ("2", 0.7)]


def test_explicit_layout_must_fit():
    assert OnnxDetector(FIX / "ssd_nchw_float.onnx", layout="ssd").layout.kind == "ssd"
    with pytest.raises(DetectorError, match="'tf' layout"):
        OnnxDetector(FIX / "ssd_nchw_float.onnx", layout="tf")
    with pytest.raises(DetectorError, match="unknown"):
        OnnxDetector(FIX / "ssd_nchw_float.onnx", layout="yolo")


def test_resolve_layout_names_and_ambiguity():
    tv = [OutputInfo("boxes", (None, 4), "tensor(float)"), OutputInfo("labels", (None,), "tensor(int64)"),
          OutputInfo("scores", (None,), "tensor(float)")]
    assert resolve_layout(tv).kind == "torchvision"
    unnamed = [OutputInfo("o1", (None,), "tensor(float)"), OutputInfo("o2", (None, 4), "tensor(float)"),
               OutputInfo("o3", (None,), "tensor(int64)")]
    lay = resolve_layout(unnamed)
    assert (lay.kind, lay.boxes, lay.scores, lay.classes) == ("torchvision", "o2", "o1", "o3")
    # two [1,N,4] outputs: cannot tell boxes from 4-class scores
    with pytest.raises(DetectorError, match="fit none"):
        resolve_layout([OutputInfo("a", (1, None, 4), "tensor(float)"), OutputInfo("b", (1, None, 4), "tensor(float)")])


def test_missing_model_file():
    with pytest.raises(DetectorError, match="not found") as info:
        OnnxDetector(FIX / "no_such_model.onnx")
    assert isinstance(info.value, FleetlocError)


def test_not_an_onnx_file(tmp_path):
    bad = tmp_path / "junk.onnx"
    bad.write_bytes(b"this is not a protobuf")
    with pytest.raises(DetectorError, match="not a loadable ONNX model"):
        OnnxDetector(bad)


def test_outputs_that_fit_no_layout_are_named():
    with pytest.raises(DetectorError, match=r"logits\[1, 10\]"):
        OnnxDetector(FIX / "bad_outputs.onnx")


@pytest.mark.parametrize("image, reason", [
    (np.zeros((H, W), np.uint8), "HxWx3"),
    (np.zeros((H, W, 4), np.uint8), "HxWx3"),
    (np.zeros((H, W, 3), np.float32), "uint8"),
    (np.zeros((0, W, 3), np.uint8), "empty"),
    ([[0, 0, 0]], "numpy array"),
])
def test_bad_image_is_a_validation_error(image, reason):
    det = OnnxDetector(FIX / "torchvision_nchw_float.onnx")
    with pytest.raises(ValidationError, match=reason) as info:
        det.detect(image)
    assert info.value.field == "image"


def test_input_size_must_match_fixed_model_input():
    with pytest.raises(ValidationError, match="input_size"):
        OnnxDetector(FIX / "torchvision_nchw_float.onnx", input_size=(320, 240))
    # a dynamic-size model takes the requested size: same normalised boxes, any image size
    det = OnnxDetector(FIX / "tf_nhwc_uint8.onnx", input_size=(300, 300))
    assert det.input_size == (300, 300)
    assert det.detect(np.full((100, 200, 3), 255, np.uint8))[0].x_max == pytest.approx(0.4 * 200, abs=1e-3)


def test_labels_naming_nothing_and_non_contiguous_images():
    with pytest.raises(ValidationError, match="names no class"):
        OnnxDetector(FIX / "torchvision_nchw_float.onnx", labels=["background"])
    det = OnnxDetector(FIX / "torchvision_nchw_float.onnx")
    bgr = np.full((H, W, 3), 255, np.uint8)
    assert len(det.detect(bgr[..., ::-1])) == len(det.detect(bgr)) == 2


def test_labels_from_sidecar_json(tmp_path):
    model = tmp_path / "m.onnx"
    shutil.copy(FIX / "torchvision_nchw_float.onnx", model)
    model.with_suffix(".json").write_text('{"labels": [null, "pawn", "adversary", "docking_station"]}')
    assert [d.label for d in OnnxDetector(model).detect(WHITE)] == ["pawn", "adversary"]


def test_detection_validates_and_iou():
    a = Detection(0.0, 0.0, 10.0, 10.0, "pawn", 0.9)
    assert a.iou((5.0, 0.0, 15.0, 10.0)) == pytest.approx(50 / 150)
    assert a.width == 10.0 and a.center_x == 5.0
    with pytest.raises(ValidationError):
        Detection(10.0, 0.0, 0.0, 10.0, "pawn", 0.9)
    with pytest.raises(ValidationError):
        Detection(0.0, 0.0, float("nan"), 10.0, "pawn", 0.9)
