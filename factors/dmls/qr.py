"""The paper's baseline: the Pawn's pose from a QR code on its side (OpenCV QRCodeDetector + solvePnP).

1. `cv2.QRCodeDetector().detectAndDecode(grey)` finds and decodes one code: its four corners in the
   image (top-left, top-right, bottom-right, bottom-left of the upright code) and the payload, which
   names the face of the Pawn it is on ("fleetloc:pawn:<face>", faces front/left/back/right). A code
   partly out of view, too small or too oblique is not decoded: the baseline then reports "not
   detected" (the paper's failure at the field-of-view edges).
2. `cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)` with the code's corners in its own frame
   (side s: (-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0); x right, y up, z out of
   the face towards the viewer) gives cam_T_code.
3. Into the Detector's body frame with the camera's mounting (`body_R_cam`, `body_t_cam`): the face's
   outward normal n = body_R_cam R_code e_z; its yaw atan2(n_y, n_x) minus the face's own outward yaw
   in the Pawn's frame (front 0, left pi/2, back pi, right -pi/2) is the Pawn's heading; the Pawn's
   centre is the code's centre moved inwards by the face's distance from the centre (half the
   Pawn's length or width).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fleetloc.factors.base import Vec3
from fleetloc.factors.errors import ValidationError

PAYLOAD_PREFIX = "fleetloc:pawn:"


@dataclass(frozen=True)
class QrTarget:
    """The QR layout on the Pawn: code side [m], each face's outward yaw and its distance from the
    Pawn's centre [m]."""

    side_m: float
    face_yaw_rad: dict
    face_offset_m: dict


@dataclass(frozen=True)
class QrResult:
    status: str  # "ok" | "not_detected" | "unknown_payload" | "pnp_failed"
    pose_xyt: Vec3 | None = None
    face: str | None = None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def qr_pose(image: np.ndarray, K: np.ndarray, body_R_cam: np.ndarray, body_t_cam: np.ndarray,
            target: QrTarget, dist: np.ndarray | None = None) -> QrResult:
    """The Pawn's (x, y, phi) in the Detector's body frame from one image (module docstring)."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValidationError("image", getattr(image, "shape", type(image).__name__), "must be an HxWx3 uint8 RGB array")
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    text, pts, _ = cv2.QRCodeDetector().detectAndDecode(grey)
    if not text or pts is None:
        return QrResult("not_detected", reason="no QR code decoded")
    if not text.startswith(PAYLOAD_PREFIX) or text[len(PAYLOAD_PREFIX):] not in target.face_yaw_rad:
        return QrResult("unknown_payload", reason=f"payload {text!r} is not a Pawn face")
    face = text[len(PAYLOAD_PREFIX):]
    s = target.side_m
    obj = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]], dtype=np.float64)
    img = np.asarray(pts, dtype=np.float64).reshape(4, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, dtype=np.float64),
                                  np.zeros(5) if dist is None else dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return QrResult("pnp_failed", face=face, reason="solvePnP found no pose")
    r_code, _ = cv2.Rodrigues(rvec)
    normal = body_R_cam @ r_code[:, 2]
    centre = body_R_cam @ tvec.ravel() + np.asarray(body_t_cam, dtype=float)
    face_yaw = math.atan2(normal[1], normal[0])
    phi = math.remainder(face_yaw - target.face_yaw_rad[face], 2 * math.pi)
    horiz = np.array([math.cos(face_yaw), math.sin(face_yaw)])
    xy = centre[:2] - horiz * target.face_offset_m[face]
    return QrResult("ok", (float(xy[0]), float(xy[1]), phi), face)
