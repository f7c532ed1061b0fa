"""The seed's experiments on the simulated scenes (datasets.scenarios.stereo), scored against truth.

- learning: the model from `n_learning` images (Section 3: 30);
- sweep (Fig. 10): recognition over camera tilts x lighting levels x random poses;
- clutter: the robot among other-colour objects and same-colour other-shape objects; false
  detections = accepted blobs that are not a robot (IoU < 0.5 with every robot's truth mask);
- positions (Fig. 11): the robot drives a tour of the 50 known positions, stopping at each; E_i of
  the first frame there (single shot; also with SGBM disparities, factors.stereo.sgbm, as an
  ablation) and of the fused graph (smoothed) at the same stamp;
- runs (Table 1, Fig. 12): 5 runs of a rectangular path, stereo at 1 Hz; E_j of vision vs encoders
  (the paper's eq. (7)) and of vision, encoders and the fused graph vs truth;
- three robots (Fig. 9): three robots moving at once, names R0.. kept over frames.
E = 100 |p_est - p_true| / |p_true| with positions in the supervisor frame (eqs. (6), (7)).
Recognition counts every robot instance in the left and the right image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fleetloc.datasets.scene.robots import SMALL_ROBOT_RADIUS_M
from fleetloc.datasets.scene.world import World
from fleetloc.datasets.scenarios import stereo as sc
from fleetloc.factors.stereo.frontend import FrameResult, StereoFrontend
from fleetloc.tools.experiments.stereo_fusion import fuse
from fleetloc.factors.stereo.localization import LocalizationConfig, Localized, StereoPairError
from fleetloc.factors.stereo.sgbm import localize_sgbm
from fleetloc.factors.stereo.model import RobotModel, learn_model
from fleetloc.factors.stereo.recognition import Detection

SUPERVISOR = "supervisor"


@dataclass(frozen=True)
class ExperimentConfig:
    n_learning: int = 30
    sweep_tilts_deg: tuple[float, ...] = (25.0, 30.0, 35.0)
    sweep_lights: tuple[float, ...] = (1.0, 0.6, 0.4, 0.2)
    sweep_poses: int = 5                  # per (tilt, light) cell
    clutter_scenes: int = 20
    frames_per_position: int = 3
    dwell_s: float = 1.5
    runs: int = 5
    run_frame_hz: float = 1.0
    three_robot_frames: int = 20


def err_pct(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """E = 100 |est - truth| / |truth| row-wise."""
    est, truth = np.atleast_2d(est), np.atleast_2d(truth)
    return 100.0 * np.linalg.norm(est - truth, axis=1) / np.linalg.norm(truth, axis=1)


def score_image(dets: tuple[Detection, ...], truth_masks: list[np.ndarray]) -> tuple[int, int]:
    """(robot instances recognised, false detections): IoU >= 0.5 is a hit."""
    hit, false = [False] * len(truth_masks), 0
    for det in dets:
        m = det.full_mask(truth_masks[0].shape) if truth_masks else None
        best = -1
        for k, t in enumerate(truth_masks):
            iou = (m & t).sum() / max((m | t).sum(), 1)
            if iou >= 0.5:
                best = k
        if best >= 0:
            hit[best] = True
        else:
            false += 1
    return sum(hit), false


class Runner:
    """Holds the head, noise, the drawn calibration error, the learnt model and the rng."""

    def __init__(self, seed: int, head: sc.StereoHead = sc.StereoHead(), noise: sc.StereoNoise = sc.StereoNoise(),
                 config: ExperimentConfig = ExperimentConfig(), progress=None, size_gate: bool = True) -> None:
        self.rng = np.random.default_rng(seed)
        self.head, self.noise, self.config = head, noise, config
        self.calib_error = noise.draw_calibration_error(self.rng)
        self.progress = progress or (lambda it, label, total: it)
        self.model: RobotModel | None = None
        self.refused_pairs = 0  # rectified pairs the front-end refused as not rectified (should stay 0)
        self.loc_config = LocalizationConfig(robot_radius_m=SMALL_ROBOT_RADIUS_M if size_gate else None)

    def frontend(self, head: sc.StereoHead | None = None, identify=None, exact: bool = False) -> StereoFrontend:
        """A fresh front-end; `exact` gives it the true calibration instead of the drawn error."""
        calib = (head or self.head).calibration(**({} if exact else self.calib_error))
        return StereoFrontend(self.model, calib, SUPERVISOR, config=self.loc_config, identify=identify)

    def process(self, fe: StereoFrontend, stamp_ns: int, left, right) -> FrameResult:
        """fe.process, with a refused pair (StereoPairError) counted and seen as an empty frame."""
        try:
            return fe.process(stamp_ns, left.image, right.image)
        except StereoPairError:
            self.refused_pairs += 1
            return FrameResult(stamp_ns, (), (), (), (), ())

    def pair(self, world: World, head: sc.StereoHead | None = None, noisy: bool = True):
        return sc.render_pair(head or self.head, world, self.rng, self.noise.pixel_sigma if noisy else 0.0)

    def learn(self) -> RobotModel:
        images, backgrounds = sc.learning_set(self.head, self.rng, self.config.n_learning, self.noise.pixel_sigma)
        self.model = learn_model(images, backgrounds)
        return self.model

    # ------------------------------------------------------------------ Fig. 10 and clutter
    def random_pose(self) -> tuple[float, float, float]:
        return (float(self.rng.uniform(*sc.AREA_FORWARD_M)), float(self.rng.uniform(*sc.AREA_LEFT_M)),
                float(self.rng.uniform(-math.pi, math.pi)))

    def sweep(self) -> dict:
        cells, total, hits, false, placed, placed_ok = [], 0, 0, 0, 0, 0
        grid = [(t, light) for t in self.config.sweep_tilts_deg for light in self.config.sweep_lights]
        for tilt, light in self.progress(grid, "sweep", len(grid)):
            head = replace(self.head, tilt_deg=tilt)
            c_hit = c_n = 0
            for _ in range(self.config.sweep_poses):
                xyt = self.random_pose()
                left, right = self.pair(World(objects=sc.robot("r0", xyt), light=light), head)
                res = self.process(self.frontend(head), 0, left, right)
                for dets, r in ((res.left, left), (res.right, right)):
                    h, f = score_image(dets, [r.mask("r0")])
                    c_hit, c_n, false = c_hit + h, c_n + 1, false + f
                placed += len(res.named)
                placed_ok += sum(1 for _, loc in res.named if math.dist(loc.xy_m, xyt[:2]) < 0.05)
            cells.append({"tilt_deg": tilt, "light": light, "instances": c_n, "recognised": c_hit})
            total, hits = total + c_n, hits + c_hit
        return {"instances": total, "recognised": hits, "recognition_rate": hits / total,
                "false_detections_per_image": false / total, "localized_pairs": placed,
                "localized_within_5cm": placed_ok, "cells": cells}

    def clutter(self) -> dict:
        images = hits = false = false_same = wrong_positions = 0
        for _ in self.progress(range(self.config.clutter_scenes), "clutter", self.config.clutter_scenes):
            xyt = self.random_pose()
            light = float(self.rng.uniform(0.2, 1.0))
            world = sc.clutter_world(self.rng, xyt, light=light)
            left, right = self.pair(world)
            res = self.process(self.frontend(), 0, left, right)
            for dets, r in ((res.left, left), (res.right, right)):
                h, f = score_image(dets, [r.mask("r0")])
                same = [r.mask(f"same/{n}") for n in ("box", "ball", "post")]
                _, f_not_same = score_image(dets, [r.mask("r0")] + same)
                images, hits, false = images + 1, hits + h, false + f
                false_same += f - f_not_same
            wrong_positions += sum(1 for _, loc in res.named if math.dist(loc.xy_m, xyt[:2]) > 0.05)
        return {"images": images, "recognised": hits, "recognition_rate": hits / images,
                "false_detections_per_image": false / images, "false_detections": false,
                "false_detections_on_same_colour_objects": false_same, "pairs": images // 2,
                "false_localizations": wrong_positions}

    # ------------------------------------------------------------------ Fig. 11: 50 known positions
    def positions(self, noisy: bool = True) -> dict:
        """Fig. 11; noisy=False: noise-free images and the exact calibration (the method's own error)."""
        pts = sc.known_positions()
        start = (pts[0][0], pts[0][1], 0.0)
        cmds, dwell = sc.tour_commands(pts, start, self.config.dwell_s)
        # the robot is placed at the known positions (the seed's setup): no actuation error here
        d = sc.drive("s0", start, cmds, replace(self.noise, actuation_sigma=0.0), self.rng)
        frames = []
        for i, (t0, t1) in enumerate(dwell):
            for j in range(self.config.frames_per_position):
                t = t0 + (j + 0.5) * (t1 - t0) / self.config.frames_per_position
                frames.append((i, j, _on_grid(d, t)))
        fe = self.frontend(identify=lambda name, xy: "s0", exact=not noisy)
        results, obs = {}, []
        sgbm = np.full(len(pts), np.nan)
        for i, j, stamp in self.progress(frames, "positions" if noisy else "noise-free", len(frames)):
            xyt = sc.pose_at(d, stamp)
            left, right = self.pair(World(objects=sc.robot("r0", xyt)), noisy=noisy)
            res = self.process(fe, stamp, left, right)
            results[(i, j)] = (res, xyt, left)
            obs.extend(res.observations)
            if j == 0 and res.named:  # the SGBM ablation on the same detection
                alt = localize_sgbm(left.image, right.image, res.named[0][1].left, fe.calib, fe.config)
                sgbm[i] = err_pct(np.array(alt.xy_m), xyt[:2])[0] if isinstance(alt, Localized) else np.nan
        single = np.full(len(pts), np.nan)
        all_frames, nees, disparity_err = [], [], []
        for (i, j), (res, xyt, left) in results.items():
            if not res.named:
                continue
            loc = res.named[0][1]
            e = float(err_pct(np.array(loc.xy_m), xyt[:2])[0])
            all_frames.append(e)
            if j == 0:
                single[i] = e
            r = np.array(loc.xy_m) - xyt[:2]
            nees.append(float(r @ np.linalg.solve(loc.cov_2x2, r)))
            disparity_err.extend(_disparity_errors(loc.edges_uvd, left.depth, self.head))
        out = {"positions": pts.tolist(), "single_shot_err_pct": single.tolist(),
               "single_shot_mean_err_pct": float(np.nanmean(single)), "single_shot_std_err_pct": float(np.nanstd(single)),
               "localized": int(np.isfinite(single).sum()), "all_frames_mean_err_pct": float(np.mean(all_frames)),
               "single_shot_nees_mean": float(np.mean(nees)),
               "single_shot_sgbm_err_pct": sgbm.tolist(), "single_shot_sgbm_mean_err_pct": float(np.nanmean(sgbm)),
               "single_shot_sgbm_std_err_pct": float(np.nanstd(sgbm)), "sgbm_localized": int(np.isfinite(sgbm).sum()),
               "disparity_err_std_px": float(np.std(disparity_err)),
               "disparity_err_mean_px": float(np.mean(disparity_err))}
        if noisy:
            fused = fuse(obs + d.odometry + sc.stand_still(SUPERVISOR, int(d.stamps_ns[0]), int(d.stamps_ns[-1])),
                         SUPERVISOR)
            first = {stamp: k for k, (_, stamp) in enumerate(fused.keys)}
            f_err = np.full(len(pts), np.nan)
            f_online = np.full(len(pts), np.nan)
            for (i, j), (res, xyt, _) in results.items():
                if j == 0 and res.named and res.stamp_ns in first:
                    k = first[res.stamp_ns]
                    f_err[i] = err_pct(fused.smoothed[k], xyt[:2])[0]
                    f_online[i] = err_pct(fused.online[k], xyt[:2])[0]
            out.update({"fused_err_pct": f_err.tolist(), "fused_mean_err_pct": float(np.nanmean(f_err)),
                        "fused_std_err_pct": float(np.nanstd(f_err)), "fused_localized": int(np.isfinite(f_err).sum()),
                        "fused_online_mean_err_pct": float(np.nanmean(f_online)),
                        "fused_online_linked": int(np.isfinite(f_online).sum()), "graph_stats": fused.stats})
        return out

    # ------------------------------------------------------------------ Table 1, Fig. 12
    def runs(self) -> list[dict]:
        corners = np.array([[0.9, -0.3], [1.6, -0.3], [1.6, 0.2], [0.9, 0.2]])
        out = []
        for run in self.progress(range(self.config.runs), "runs", self.config.runs):
            d = sc.drive("s0", (*corners[0], 0.0), sc.rectangle_commands(corners), self.noise, self.rng)
            step = max(1, int(round(20.0 / self.config.run_frame_hz)))
            idx = list(range(step, len(d.stamps_ns), step))
            fe = self.frontend(identify=lambda name, xy: "s0")
            obs, rows = [], []
            for k in idx:
                left, right = self.pair(World(objects=sc.robot("r0", d.truth_xyt[k])))
                res = self.process(fe, int(d.stamps_ns[k]), left, right)
                obs.extend(res.observations)
                if res.named:
                    rows.append((k, res.named[0][1].xy_m))
            fused = fuse(obs + d.odometry + sc.stand_still(SUPERVISOR, int(d.stamps_ns[0]), int(d.stamps_ns[-1])),
                         SUPERVISOR)
            ks = np.array([k for k, _ in rows])
            vision = np.array([xy for _, xy in rows]).reshape(-1, 2)
            truth, enc = d.truth_xyt[ks, :2], d.encoder_xyt[ks, :2]
            at = {stamp: k for k, (_, stamp) in enumerate(fused.keys)}
            sel = [at[int(d.stamps_ns[k])] for k in ks]
            fz, fo = fused.smoothed[sel], fused.online[sel]
            e_ve = err_pct(vision, enc)
            out.append({"run": run + 1, "frames": len(idx), "localized": len(rows),
                        "vision_err_pct": float(np.mean(err_pct(vision, truth))),
                        "fused_err_pct": float(np.nanmean(err_pct(fz, truth))),
                        "fused_online_err_pct": float(np.nanmean(err_pct(fo, truth))),
                        "encoder_err_pct": float(np.mean(err_pct(enc, truth))),
                        "vision_vs_encoder_err_pct": float(np.mean(e_ve)), "vision_vs_encoder_std_pct": float(np.std(e_ve)),
                        "trajectory": {"truth": d.truth_xyt[:, :2].tolist(), "encoder": d.encoder_xyt[:, :2].tolist(),
                                       "vision": vision.tolist(), "fused": fz.tolist()}})
        return out

    # ------------------------------------------------------------------ Fig. 9: three robots
    def three_robots(self) -> dict:
        n = self.config.three_robot_frames
        plans = {"s0": ((0.85, 0.2, 0.0), [(n + 1.0, 0.04, 0.0)]),
                 "s1": ((1.65, 0.0, math.pi), [(n + 1.0, 0.03, 0.0)]),
                 "s2": ((1.3, -0.4, 0.0), [(n + 1.0, 0.06, 0.5)])}
        drives = {r: sc.drive(r, start, cmds, self.noise, self.rng) for r, (start, cmds) in plans.items()}
        stamps = drives["s0"].stamps_ns[20:20 * n + 1:20]

        def identify(name, xy):  # the one-time check-in: nearest robot at the first sighting
            return min(drives, key=lambda r: math.dist(xy, sc.pose_at(drives[r], current[0])[:2]))

        current = [0]
        fe = self.frontend(identify=identify)
        obs, seen, pairs, errs, frames = [], 0, set(), [], []
        for stamp in self.progress(stamps, "three robots", len(stamps)):
            current[0] = int(stamp)
            truth = {r: sc.pose_at(dv, stamp) for r, dv in drives.items()}
            objs = sum((sc.robot(r, xyt) for r, xyt in truth.items()), ())
            left, right = self.pair(World(objects=objs))
            res = self.process(fe, int(stamp), left, right)
            obs.extend(res.observations)
            frames.append((res, truth, left.image))
            for name, loc in res.named:
                near = min(truth, key=lambda r: math.dist(loc.xy_m, truth[r][:2]))
                pairs.add((name, near))
                errs.append(float(err_pct(np.array(loc.xy_m), truth[near][:2])[0]))
                seen += 1
        end = int(stamps[-1])
        odo = [o for dv in drives.values() for o in dv.odometry if o.stamp_ns <= end]
        fused = fuse(obs + odo + sc.stand_still(SUPERVISOR, int(stamps[0]) - 10**9, end), SUPERVISOR)
        f_err = [err_pct(fused.smoothed[k], sc.pose_at(drives[t], s)[:2])[0] for k, (t, s) in enumerate(fused.keys)]
        names = sorted({p[0] for p in pairs})
        consistent = len(pairs) == len(names) == len({p[1] for p in pairs}) == len(drives)
        return {"frames": len(stamps), "robot_frames": len(stamps) * len(drives), "localized": seen,
                "names": {n_: [p[1] for p in pairs if p[0] == n_] for n_ in names}, "names_consistent": consistent,
                "mean_err_pct": float(np.mean(errs)) if errs else None,
                "fused_mean_err_pct": float(np.nanmean(f_err)) if f_err else None, "_frames": frames}


def _on_grid(d: sc.Drive, t_s: float) -> int:
    """The odometry stamp nearest t_s seconds after the drive's start."""
    target = d.stamps_ns[0] + int(t_s * 1e9)
    return int(d.stamps_ns[int(np.argmin(np.abs(d.stamps_ns - target)))])


def _disparity_errors(edges_uvd: np.ndarray, depth: np.ndarray, head: sc.StereoHead) -> list[float]:
    """Fitted minus true disparity at each silhouette edge. Edges come in (left, right) pairs per row
    (localization.silhouette_edges): the robot pixel is at u + 0.5 for a left edge, u - 0.5 for a
    right one; the true disparity is fx B / depth there (true fx and B)."""
    rig = head.rig()
    out = []
    for k, (u, v, d) in enumerate(edges_uvd):
        z = depth[int(v), int(round(u + 0.5 if k % 2 == 0 else u - 0.5))]
        if np.isfinite(z):
            out.append(float(d - rig.left.fx * rig.baseline_m / z))
    return out


__all__ = ["ExperimentConfig", "FrameResult", "Runner", "err_pct", "score_image"]
