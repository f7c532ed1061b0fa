"""The seed-002 studies behind `fleetloc report homography` (each returns plain dicts, cm and %).

Noise, the same for every method: 1 px Gaussian pixel noise on every marker / LED detection, 3% false
blobs per camera frame, the go-forward/turn robot model of homography_motion, clock sync error 0
unless swept.

- single_step: the 20 cases of Fig. 9 (baseline 60/80/100/120 cm x angle 0-40 deg). Per case
  `n_tracks` boundary-controller tracks of C (25 s at 40 fps, from random starts inside the common
  FOV); each of `runs` runs takes one of them, draws fresh pixel noise, false blobs and camera-b phase,
  matches by timestamp, keeps 250 correspondences (the paper's "about 250 marker positions") and
  estimates; a refused estimate makes C track again (up to 2 retries, as in the hallway runs). Error:
  |t_est - t_true| of B in A's frame [cm] (runs refused after the retries are counted, not averaged;
  first-attempt refusals too), for our estimator and for the decomposition alone (the paper's).
- trajectory_study: Figs. 2-3 at one configuration: 50 point pairs on the common-FOV boundary,
  on a uniform grid, or random inside it; error |d_est - d_true| [cm] as the paper defines it.
- sync_sweep: the single-step runs at 70 cm / 30 deg with camera b's clock off by 0 ... 0.2 s.
- hallway: `simulate_hallway` runs, the three methods of homography_methods; the leap-frog EKF's and
  the fused graph's bearing sigma scale are chosen on separate tuning runs (other seeds).
- leapfrog_native: the leap-frog EKF in its own 160 cm formation, 5 movement pairs per role (Table III),
  under the paper's protocol (homography_leapfrog: bearings after each movement, blind-spot steps),
  with the physical rig's bearings ("rig", the headline) and with the paper's own simulated bearing
  noise (exact + N(0, 1 deg^2): "gaussian", the like-for-like check against Table III).
- rendered_check: the MSER path on frames rendered by datasets.scene (the other studies project the
  LED centre and add the stated pixel noise, which the rendered check shows to be conservative).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from fleetloc.tools.experiments import homography_methods as methods
from fleetloc.datasets.scenarios.homography_geometry import PairSetup, sample_points
from fleetloc.tools.experiments.homography_hallway import HallwayConfig, HallwayRun, simulate_hallway
from fleetloc.datasets.scenarios.homography_motion import DiffDrive, MotionNoise, RobotPath
from fleetloc.datasets.scenarios.homography_tracking import CameraView, TrackingConfig, drive_boundary, marker_tracks
from fleetloc.factors.homography.estimate import HomographyConfig, HomographyError, estimate_relative_pose
from fleetloc.factors.homography.tracks import match_by_time

BASELINES_CM = (60, 80, 100, 120)
ANGLES_DEG = (0, 10, 20, 30, 40)
SYNC_S = (0.0, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2)
SCALES = (1.0, 3.0, 10.0, 30.0, 100.0)
Progress = Callable[[Iterable, str, int], Iterable] | None


def _iter(progress: Progress, it, label: str, total: int):
    return progress(it, label, total) if progress else it


def _summary(errs: list[float], refused: int) -> dict:
    e = np.asarray(errs, dtype=float) * 100.0
    return {"mean_err_cm": float(e.mean()) if len(e) else None, "std_err_cm": float(e.std()) if len(e) else None,
            "median_err_cm": float(np.median(e)) if len(e) else None, "runs": len(e), "refused": refused}


def controller_tracks(setup: PairSetup, n: int, rng: np.random.Generator, duration_s: float = 25.0) -> list[RobotPath]:
    """n boundary-controller paths of C in the pair's common FOV (random starts inside it)."""
    poly = setup.common_fov()
    views = [CameraView.of(setup, setup.pose_a), CameraView.of(setup, setup.pose_b)]
    out = []
    for _ in range(n):
        start = sample_points(poly, "random", 1, rng, inset_m=0.1)[0]
        c = RobotPath("C", (float(start[0]), float(start[1]), float(rng.uniform(-math.pi, math.pi))), 0)
        drive_boundary(c, views, setup.marker_height_m, DiffDrive(), TrackingConfig(duration_s=duration_s), rng)
        out.append(c)
    return out


def _track_runs(setup: PairSetup, paths: list[RobotPath], runs: int, rng: np.random.Generator,
                tcfg: TrackingConfig, configs: dict[str, HomographyConfig], n_points: int = 250,
                retries: int = 2) -> dict:
    """Errors [m] of B's position in A's frame per estimator config over `runs` noisy track draws.
    A refused estimate makes C track again (the next controller track, fresh noise), up to `retries`
    times, as in the hallway runs; `first_refused` counts first attempts refused."""
    views = [CameraView.of(setup, setup.pose_a), CameraView.of(setup, setup.pose_b)]
    errs = {k: [] for k in configs}
    refused = dict.fromkeys(configs, 0)
    first = dict.fromkeys(configs, 0)
    z, cam = setup.marker_height_m, setup.camera
    for r in range(runs):
        done = set()
        for attempt in range(1 + retries):
            c = paths[(r + attempt) % len(paths)]
            ta, tb = marker_tracks(c, views, z, 0, c.t_ns, tcfg, rng)
            corr = match_by_time(ta, tb).subsample(n_points)
            for name, hcfg in configs.items():
                if name in done:
                    continue
                try:
                    res = estimate_relative_pose(corr.uv_a, corr.uv_b, cam, cam, z, hcfg, rng)
                except HomographyError:
                    first[name] += attempt == 0
                    refused[name] += attempt == retries
                    continue
                done.add(name)
                errs[name].append(math.hypot(res.a_T_b_xyt[0] - setup.pose_b[0], res.a_T_b_xyt[1] - setup.pose_b[1]))
            if len(done) == len(configs):
                break
    return {k: {**_summary(errs[k], refused[k]), "first_refused": first[k]} for k in configs}


OURS = HomographyConfig(n_bootstrap=0)
PAPER = HomographyConfig(refine=False, n_bootstrap=0)


def single_step(runs: int, seed: int, n_tracks: int = 8, progress: Progress = None) -> dict:
    """Fig. 9: {"<d_cm>_<angle>": {"mean_err_cm", ..., "decomposition_mean_err_cm", "overlap_m2"}}."""
    from fleetloc.datasets.scenarios.homography_geometry import polygon_area

    rng = np.random.default_rng(seed)
    cases = [(d, a) for d in BASELINES_CM for a in ANGLES_DEG]
    out = {}
    for d, a in _iter(progress, cases, "single step", len(cases)):
        setup = PairSetup(d / 100.0, float(a))
        paths = controller_tracks(setup, n_tracks, rng)
        res = _track_runs(setup, paths, runs, rng, TrackingConfig(), {"ours": OURS, "paper": PAPER})
        entry = dict(res["ours"])
        entry["decomposition_mean_err_cm"] = res["paper"]["mean_err_cm"]
        entry["decomposition_refused"] = res["paper"]["refused"]
        entry["overlap_m2"] = polygon_area(setup.common_fov())
        out[f"{d}_{a}"] = entry
    return out


def sync_sweep(runs: int, seed: int, d_cm: int = 70, angle_deg: int = 30, n_tracks: int = 8,
               progress: Progress = None) -> dict:
    """{"<sync_s>": {"mean_err_cm", ...}} at one configuration (C at 20 cm/s)."""
    rng = np.random.default_rng(seed + 1)
    setup = PairSetup(d_cm / 100.0, float(angle_deg))
    paths = controller_tracks(setup, n_tracks, rng)
    out = {}
    for sync in _iter(progress, SYNC_S, "sync sweep", len(SYNC_S)):
        res = _track_runs(setup, paths, runs, rng, TrackingConfig(sync_error_s=sync), {"ours": OURS})
        out[f"{sync:g}"] = res["ours"]
    return out


def trajectory_study(runs: int, seed: int, d_cm: int = 80, angle_deg: int = 20, n_points: int = 50,
                     progress: Progress = None) -> dict:
    """Figs. 2-3: {"boundary"|"uniform"|"random": {"mean_err_cm", "std_err_cm", ...}}, |d_est - d_true|."""
    rng = np.random.default_rng(seed + 2)
    setup = PairSetup(d_cm / 100.0, float(angle_deg))
    poly, cam, z = setup.common_fov(), setup.camera, setup.marker_height_m
    d_true = math.hypot(*setup.pose_b[:2])
    out = {}
    for kind in _iter(progress, ("boundary", "uniform", "random"), "trajectories", 3):
        errs, refused = [], 0
        for _ in range(runs):
            ua, ub = setup.project(setup.on_plane(sample_points(poly, kind, n_points, rng)), rng, 1.0)
            try:
                res = estimate_relative_pose(ua, ub, cam, cam, z, OURS, rng)
            except HomographyError:
                refused += 1
                continue
            errs.append(abs(math.hypot(*res.a_T_b_xyt[:2]) - d_true))
        out[kind] = _summary(errs, refused)
    out["config"] = {"d_cm": d_cm, "angle_deg": angle_deg, "n_points": n_points, "pixel_sigma_px": 1.0}
    return out


def _mean_err(run: HallwayRun, outcome: methods.MethodOutcome) -> float:
    return float(np.mean(list(outcome.err_m.values())))


def tune_scales(seed: int, n_runs: int = 6, length_m: float = 4.0, progress: Progress = None,
                noise: MotionNoise | None = None) -> dict:
    """Bearing sigma scale of the leap-frog EKF and of the fused graph, by mean final error on tuning runs
    (seeds disjoint from the evaluated ones). 6 runs, not fewer: the final error is dominated by the
    homography chain's own random walk, which does not depend on the scale. The fused graph's table is
    flat from 3 or 10 up (its bearings add little beside the homography steps), so its choice among
    those is noise and matters little; the leap-frog EKF's has a clear minimum."""
    noise = noise or MotionNoise()
    runs = [simulate_hallway(HallwayConfig(length_m=length_m, noise=noise), np.random.default_rng(10_000 + seed * 100 + i))
            for i in _iter(progress, range(n_runs), "tuning runs", n_runs)]
    table = {"leapfrog": {}, "fused": {}}
    for s in SCALES:
        table["leapfrog"][f"{s:g}"] = float(np.mean([_mean_err(r, methods.leapfrog(r, s)) for r in runs]))
        table["fused"][f"{s:g}"] = float(np.mean([_mean_err(r, methods.fused_graph(r, bearing_sigma_scale=s))
                                                  for r in runs]))
    best = {k: float(min(v, key=v.get)) for k, v in table.items()}
    return {"chosen": best, "mean_final_err_m": table, "runs": n_runs, "length_m": length_m}


def hallway(n_runs: int, seed: int, lengths_m: tuple[float, ...] = (7.2, 7.6, 8.0, 8.4, 8.8),
            scales: dict | None = None, progress: Progress = None,
            noise: MotionNoise | None = None) -> tuple[dict, list[HallwayRun]]:
    """Table II / IV: per run and per method the final errors of A and B, error rates, plus a summary.
    `noise`: the robot model (default MotionNoise(): odometry that knows the identified biases); the
    same runs (same seeds) with MotionNoise(calibrated=False) give every method odometry that reports
    the bare command, the paper's bias terms left as noise."""
    scales = scales or {"leapfrog": 1.0, "fused": 1.0}
    noise = noise or MotionNoise()
    rows, runs = [], []
    for i in _iter(progress, range(n_runs), "hallway runs", n_runs):
        length = lengths_m[i % len(lengths_m)]
        run = simulate_hallway(HallwayConfig(length_m=length, noise=noise), np.random.default_rng(seed * 1000 + i))
        runs.append(run)
        outs = {"homography": methods.homography_chaining(run),
                "leapfrog": methods.leapfrog(run, scales["leapfrog"]),
                "fused": methods.fused_graph(run, bearing_sigma_scale=scales["fused"])}
        row = {"run": i, "target_length_m": length, "path_length_m": {r: run.path_length_m(r) for r in ("A", "B")},
               "steps": len(run.steps), "refused_estimates": int(run.stats.get("homography_refused", 0)),
               "failed_steps": int(run.stats.get("homography_failed", 0)), "duration_s": (run.end_ns - 1e9) / 1e9}
        for name, o in outs.items():
            row[name] = {"err_cm": {r: 100 * e for r, e in o.err_m.items()},
                         "error_rate_pct": methods.error_rate_pct(run, o)}
        row["fused"]["sigma_cm"] = {r: 100 * v for r, v in outs["fused"].info["final_sigma_m"].items()}
        row["fused"]["sigma_rate_pct"] = {r: 100 * v / run.path_length_m(r)
                                          for r, v in outs["fused"].info["final_sigma_m"].items()}
        rows.append(row)
    summary = {}
    for name in ("homography", "leapfrog", "fused"):
        rates = [np.mean(list(r[name]["error_rate_pct"].values())) for r in rows]
        errs = [np.mean(list(r[name]["err_cm"].values())) for r in rows]
        summary[f"{name}_error_rate_pct"] = float(np.mean(rates))
        summary[f"{name}_error_rate_pct_max"] = float(np.max(rates))
        summary[f"{name}_mean_err_cm"] = float(np.mean(errs))
    # what the fused graph's own marginal expects (RMS over runs and robots): the error rate its inputs support
    summary["fused_expected_rms_error_rate_pct"] = float(np.sqrt(np.mean(
        [v ** 2 for r in rows for v in r["fused"]["sigma_rate_pct"].values()])))
    summary["bearing_sigma_scale"] = scales
    summary["runs"] = rows
    return summary, runs


def rendered_check(n_frames: int, seed: int, d_cm: int = 70, angle_deg: int = 30) -> dict:
    """The MSER path on rendered frames (datasets.scene): C's LED along a boundary-controller track,
    rendered in both cameras at n_frames instants (2 grey levels of pixel noise), detected by MSER in
    the single frame; detection error against the projected LED centre [px], and the homography
    estimate from those detections [cm]."""
    from fleetloc.datasets.scene.camera import Camera
    from fleetloc.datasets.scene.robots import led_robot
    from fleetloc.datasets.scene.world import World
    from fleetloc.factors.homography.detect import detect_marker

    rng = np.random.default_rng(seed + 3)
    setup = PairSetup(d_cm / 100.0, float(angle_deg))
    cam, z = setup.camera, setup.marker_height_m
    path = controller_tracks(setup, 1, rng)[0]
    stamps = np.linspace(0, path.t_ns, n_frames + 2)[1:-1].astype(np.int64)
    poses = path.poses_at(stamps)
    cams = [Camera.on_robot(cam.width, cam.height, 75.0, p, height_m=cam.height_m, forward_m=cam.forward_m,
                            pitch=cam.pitch_rad) for p in (setup.pose_a, setup.pose_b)]
    det = {0: [], 1: []}
    errs, missed = [], 0
    for xyt in poses:
        world = World(objects=led_robot("C", tuple(xyt), led_height_m=z))
        found = []
        for j, (sc, pose) in enumerate(zip(cams, (setup.pose_a, setup.pose_b))):
            blob = detect_marker(sc.render(world, rng=rng, pixel_noise_sigma=2.0).image)
            truth, _ = cam.project(pose, np.array([[xyt[0], xyt[1], z]]))
            if blob is None:
                missed += 1
                found.append(None)
                continue
            errs.append(math.hypot(blob.u - truth[0, 0], blob.v - truth[0, 1]))
            found.append((blob.u, blob.v))
        if all(f is not None for f in found):
            det[0].append(found[0])
            det[1].append(found[1])
    out = {"frames": n_frames, "detections": len(errs), "missed": missed,
           "mean_px_err": float(np.mean(errs)) if errs else None, "max_px_err": float(np.max(errs)) if errs else None}
    try:
        res = estimate_relative_pose(np.array(det[0]), np.array(det[1]), cam, cam, z, OURS, rng)
        out["homography_err_cm"] = 100 * math.hypot(res.a_T_b_xyt[0] - setup.pose_b[0], res.a_T_b_xyt[1] - setup.pose_b[1])
    except HomographyError as err:
        out["homography_err_cm"] = None
        out["refused"] = err.reason
    return out


def _leapfrog_trials(trials: int, seed: int, length_m: float, scale: float, bearing_noise: str,
                     progress: Progress, targets: str = "any", calibrated: bool = True) -> dict:
    from fleetloc.tools.experiments.homography_leapfrog import LeapfrogConfig, simulate_leapfrog
    from fleetloc.estimator.baselines.leapfrog_ekf import LeapfrogEKF

    errs: dict[str, list[float]] = {}
    rates, paths, stats = [], [], {}
    for i in _iter(progress, range(trials), f"leap-frog {bearing_noise}", trials):
        cfg = LeapfrogConfig(length_m=length_m, bearing_noise=bearing_noise, noise=MotionNoise(calibrated=calibrated))
        run = simulate_leapfrog(cfg, np.random.default_rng(20_000 + seed * 1000 + i))
        # the rig's systematic error repeats between two robots that stand still: their bearing once per
        # still period (as in the hallway runs); the Gaussian bearings are independent, all are taken
        obs = methods.static_bearings_once(run, run.observations) if bearing_noise == "rig" else run.observations
        ekf = LeapfrogEKF(dict(run.start_poses), run.schedule, initial_sigma=methods.START_SIGMA,
                          bearing_sigma_scale=scale, max_wait_s=120.0, targets=targets)
        for o in obs:
            ekf.process(o)
        ekf.finish()
        for k, v in list(run.stats.items()) + [(f"ekf_{k}", v) for k, v in ekf.stats.items()]:
            stats[k] = stats.get(k, 0) + int(v)
        for r in run.paths:
            t = run.truth(r, [run.end_ns])[0]
            e = math.hypot(*(np.asarray(ekf.estimate(r, run.end_ns).xyt[:2]) - t[:2]))
            errs.setdefault(r, []).append(100 * e)
            rates.append(100 * e / run.path_length_m(r))
            paths.append(run.path_length_m(r))
    return {"mean_err_cm": {r: float(np.mean(v)) for r, v in errs.items()}, "error_rate_pct": float(np.mean(rates)),
            "mean_path_m": float(np.mean(paths)), "bearing_sigma_scale": scale, "targets": targets,
            "odometry_bias_calibrated": calibrated,
            "per_trial": {k: v / max(1, trials) for k, v in stats.items()}}


def leapfrog_native(trials: int, seed: int, length_m: float = 8.0, scale: float = 1.0, progress: Progress = None) -> dict:
    """Table III: the leap-frog EKF in its own formation (homography_leapfrog, the paper's protocol): mean
    final error per robot. Top level: the physical rig (the bearing sigma scale chosen on the hallway
    tuning runs); "paper_sim_noise": the paper's simulated bearings (1 deg Gaussian, scale 1);
    "paper_sim_literal": those bearings, only the two standing robots' bearings of the mover (the
    paper's wording of Tully et al.) and odometry that does not know the 0.8 cm go-forward bias
    (reports the command, the bias in its variance): what it takes to reach the paper's Table III."""
    out = _leapfrog_trials(trials, seed, length_m, scale, "rig", progress)
    out["paper_sim_noise"] = _leapfrog_trials(trials, seed, length_m, 1.0, "gaussian", progress)
    out["paper_sim_literal"] = _leapfrog_trials(trials, seed, length_m, 1.0, "gaussian", progress, targets="mover",
                                                calibrated=False)
    out.update({"trials": trials, "length_m": length_m, "spacing_m": 1.6, "movement_pairs": 5,
                "paper_sim_mean_err_cm": {"R1": 18.8, "R2": 22.9, "R3": 14.8}})
    return out
