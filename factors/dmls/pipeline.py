"""DMLS single shot on the Detector: image + costmap + handshake -> the Pawn's pose -> RelativePose.

Steps (seed 000 section 4, maths in docs/architecture.md §6):
1. detection: the highest-scoring box labelled `label` (score >= min_score) from any
   `factors.dmls.detector.Detector` (the ONNX CNN, or an oracle in simulation);
2. region of search and centre (factors.dmls.ros, factors.dmls.locate): r_P in the Detector's frame;
3. handshake (factors.dmls.handshake): d = |r_P| sent to the Pawn, which answers r_D;
4. closed form (factors.dmls.heading): (x_P, y_P, phi) with its covariance, after the |r_D| ~ |r_P|
   consistency check.
Every failure is an explicit `DmlsResult.status` with a reason; `pose_xyt` is set only for "ok".

Noise model for the covariance: each robot's centre is a costmap measurement with isotropic standard
deviation sigma_c = sqrt(res^2 / 12 + sigma_lidar^2) (cell quantization, uniform over a cell, and the
lidar range noise), the same on both sides; `heading.solve_handshake` propagates it through the closed
form and the geometry of the handshake (distance, bearings).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fleetloc.factors.base import Mat3, Vec3
from fleetloc.factors.dmls.footprint import Footprint
from fleetloc.factors.dmls.handshake import HandshakeReply, HandshakeRequest
from fleetloc.factors.dmls.heading import solve_handshake
from fleetloc.factors.dmls.locate import Located, locate_in_ros
from fleetloc.factors.dmls.ros import CostmapLike, LinearRoS, WedgeRoS, check_costmap
from fleetloc.factors.errors import ValidationError
from fleetloc.factors.relative_pose import RelativePose


@dataclass(frozen=True)
class DmlsParams:
    pawn_footprint: Footprint
    label: str = "pawn"
    min_score: float = 0.0  # on top of the detector's own threshold (0: take what it reports)
    centre: str = "footprint"  # or "cell": the paper's nearest lethal cell
    distance_tolerance_m: float = 0.15  # the Pawn's search band around d
    sigma_lidar_m: float = 0.01
    image_size: tuple[int, int] | None = None  # (width, height) the camera gives, checked when set

    def sigma_centre_m(self, resolution_m: float) -> float:
        return math.sqrt(resolution_m ** 2 / 12.0 + self.sigma_lidar_m ** 2)


@dataclass(frozen=True)
class DmlsResult:
    status: str  # "ok" | "not_detected" | a locate status | a handshake status | "inconsistent"
    reason: str = ""
    pose_xyt: Vec3 | None = None
    cov_3x3: Mat3 | None = None
    r_p: tuple[float, float] | None = None
    r_d: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def check_image(image: object, image_size: tuple[int, int] | None) -> np.ndarray:
    """An HxWx3 uint8 image (of `image_size` = (W, H) when given), else ValidationError."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValidationError("image", getattr(image, "shape", type(image).__name__), "must be an HxWx3 uint8 RGB array")
    if image_size is not None and (image.shape[1], image.shape[0]) != tuple(image_size):
        raise ValidationError("image", image.shape, f"must be {image_size[0]}x{image_size[1]} (the calibrated camera)")
    return image


def pick_detection(detections: Sequence, label: str, min_score: float):
    """The highest-scoring detection with `label` and score >= min_score, or None."""
    best = None
    for d in detections:
        if d.label == label and d.score >= min_score and (best is None or d.score > best.score):
            best = d
    return best


def single_shot(image: np.ndarray, detections: Sequence, costmap: CostmapLike, ros: LinearRoS | WedgeRoS,
                handshake: Callable[[HandshakeRequest], HandshakeReply], params: DmlsParams, *,
                detector_id: str, stamp_ns: int) -> DmlsResult:
    """One DMLS localisation of the Pawn (module docstring). Bad inputs raise ValidationError."""
    check_image(image, params.image_size)
    if image.shape[1] != ros.image_width_px:
        raise ValidationError("image", image.shape, f"width differs from the RoS calibration ({ros.image_width_px} px)")
    check_costmap(costmap)
    det = pick_detection(detections, params.label, params.min_score)
    if det is None:
        return DmlsResult("not_detected", f"no '{params.label}' box with score >= {params.min_score}")
    box = (float(det.x_min), float(det.y_min), float(det.x_max), float(det.y_max))
    found = locate_in_ros(costmap, ros, box[0], box[2], params.pawn_footprint, centre=params.centre)
    if not isinstance(found, Located):
        return DmlsResult(found.status, found.reason, box=box)
    r_p = found.centre_xy
    d = math.hypot(*r_p)
    reply = handshake(HandshakeRequest(detector_id, stamp_ns, d, params.distance_tolerance_m))
    if not reply.ok:
        return DmlsResult(reply.status, reply.reason or f"the Pawn answered {reply.status}", r_p=r_p, box=box)
    sigma = params.sigma_centre_m(float(costmap.resolution_m))
    try:
        hp = solve_handshake(r_p, reply.r_d, sigma, sigma)
    except ValidationError as exc:
        return DmlsResult("inconsistent", str(exc), r_p=r_p, r_d=reply.r_d, box=box)
    return DmlsResult("ok", "", hp.pose_xyt, hp.cov_3x3, r_p, reply.r_d, box)


def to_relative_pose(result: DmlsResult, *, robot: str, target: str, stamp_ns: int, seq: int = 0,
                     boot_id: str = "0") -> RelativePose:
    """The graph observation of an "ok" result (the Pawn `target` in the Detector `robot`'s frame)."""
    if not result.ok or result.pose_xyt is None or result.cov_3x3 is None:
        raise ValidationError("result", result.status, "only an 'ok' DMLS result is a relative pose")
    return RelativePose(robot=robot, target=target, stamp_ns=stamp_ns, seq=seq, boot_id=boot_id,
                        pose_xyt=result.pose_xyt, cov_3x3=result.cov_3x3)
