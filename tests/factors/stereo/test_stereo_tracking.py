"""R0, R1, R2 keep their names across frames; stereo positions fused with odometry in the SharedGraph."""

from __future__ import annotations

import math

import numpy as np

from fleetloc.datasets.scenarios import stereo as sc
from fleetloc.factors import RelativePosition
from fleetloc.factors.base import diag
from fleetloc.tools.experiments.stereo_fusion import fuse
from fleetloc.factors.stereo.tracking import RobotNamer


def test_names_are_kept_across_frames_in_any_order_and_through_a_missed_frame():
    namer = RobotNamer(gate_m=0.15, max_missed=2)
    start = np.array([[1.0, 0.2], [1.2, 0.0], [1.4, -0.2]])
    assert namer.update(start) == ["R0", "R1", "R2"]
    step = np.array([[0.04, 0.0], [0.03, 0.01], [-0.04, 0.0]])  # 0.2 m apart, never crossing
    rng = np.random.default_rng(0)
    for k in range(1, 15):
        pos = start + k * step
        order = rng.permutation(3)
        if k == 7:  # R1 not seen in this frame
            order = order[order != 1]
        names = namer.update(pos[order])
        assert names == [f"R{i}" for i in order]
    # a robot appearing far from every known one gets the next name; a vanished one is retired
    assert namer.update(np.array([[0.5, 0.5]])) == ["R3"]
    for _ in range(3):
        namer.update(np.array([[0.5, 0.5]]))
    assert namer.active == ["R3"]


def test_stereo_and_encoder_odometry_fuse_in_the_shared_graph():
    rng = np.random.default_rng(1)
    corners = np.array([[0.9, -0.3], [1.6, -0.3], [1.6, 0.2], [0.9, 0.2]])
    d = sc.drive("s0", (0.9, -0.3, 0.0), sc.rectangle_commands(corners), sc.StereoNoise(), rng)
    ks = list(range(20, len(d.stamps_ns), 20))
    sigma = 0.01
    z = d.truth_xyt[ks, :2] + rng.normal(0, sigma, (len(ks), 2))
    obs = [RelativePosition(robot="supervisor", boot_id="stereo", stamp_ns=int(d.stamps_ns[k]), seq=i, target="s0",
                            xy_m=tuple(map(float, z[i])), cov_2x2=diag(sigma, sigma)) for i, k in enumerate(ks)]
    still = sc.stand_still("supervisor", int(d.stamps_ns[0]), int(d.stamps_ns[-1]))
    fused = fuse(obs + d.odometry + still, "supervisor")
    assert fused.stats.get("islands_merged") == 1 and fused.stats.get("factor_relative_position") == len(ks)
    truth = d.truth_xyt[ks, :2]
    meas_err = np.linalg.norm(z - truth, axis=1).mean()
    smooth_err = np.linalg.norm(fused.smoothed - truth, axis=1).mean()
    assert np.all(np.isfinite(fused.smoothed))
    assert smooth_err < 0.8 * meas_err          # odometry between frames removes part of the white noise
    assert math.isnan(fused.online[0, 0])       # not linked at the first frame (one point fixes no frame)
