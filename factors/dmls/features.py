"""Feature sharing (seed 000 section 6): a feature the Detector sees, delivered into the Pawn's frames.

The Detector finds a feature (a docking station, stairs) the way it finds the Pawn: its detection box
gives a region of search, the nearest lethal cluster there is the feature, its position is the mean of
that cluster's cells (factors.dmls.locate.locate_in_ros, centre="centroid"; the surface the lidar sees,
a few cm in front of a panel's centre): p_D in the Detector's body frame at stamp t.
With the shared graph's estimates in the reference frame,

    p_ref  = ref_T_detector(t) p_D                    (the Detector's estimated pose at t)
    p_odom = ref_T_odom(pawn)^-1 p_ref                (the Pawn's odometry frame: where it navigates)
    p_body = ref_T_pawn(t)^-1 p_ref                   (the Pawn's body frame at t)

so the Pawn can drive to a feature it never saw. Poses are (x, y, theta) tuples; gtsam.Pose2 does the
transforms.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fleetloc.factors.dmls.footprint import Footprint
from fleetloc.factors.dmls.locate import Located, NotLocated, locate_in_ros
from fleetloc.factors.dmls.pipeline import pick_detection
from fleetloc.factors.dmls.ros import CostmapLike, LinearRoS, WedgeRoS


@dataclass(frozen=True)
class SharedFeature:
    label: str
    in_detector_xy: tuple[float, float]
    in_reference_xy: tuple[float, float]
    in_pawn_odom_xy: tuple[float, float]
    in_pawn_body_xy: tuple[float, float] | None


def locate_feature(detections, costmap: CostmapLike, ros: LinearRoS | WedgeRoS, label: str, footprint: Footprint,
                   min_score: float = 0.0, centre: str = "centroid") -> Located | NotLocated:
    """The feature's position in the Detector's frame from its detection box and the costmap: by
    default the mean of its lethal cells (the surface the lidar sees: the paper uses only the first
    part of DMLS for features, their orientation does not matter)."""
    det = pick_detection(detections, label, min_score)
    if det is None:
        return NotLocated("not_detected", f"no '{label}' box with score >= {min_score}")
    return locate_in_ros(costmap, ros, det.x_min, det.x_max, footprint, centre=centre)


def share_feature(label: str, in_detector_xy, ref_T_detector, ref_T_odom_pawn, ref_T_pawn=None) -> SharedFeature:
    """The feature in the reference frame, the Pawn's odometry frame and (if given) its body frame."""
    p_d = np.asarray(in_detector_xy, dtype=float)
    p_ref = np.asarray(gtsam.Pose2(*ref_T_detector).transformFrom(p_d), dtype=float)
    p_odom = np.asarray(gtsam.Pose2(*ref_T_odom_pawn).transformTo(p_ref), dtype=float)
    p_body = None
    if ref_T_pawn is not None:
        b = np.asarray(gtsam.Pose2(*ref_T_pawn).transformTo(p_ref), dtype=float)
        p_body = (float(b[0]), float(b[1]))
    return SharedFeature(label, (float(p_d[0]), float(p_d[1])), (float(p_ref[0]), float(p_ref[1])),
                         (float(p_odom[0]), float(p_odom[1])), p_body)
