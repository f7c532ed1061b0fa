"""The DMLS paper's experiments (seed 000) in simulation: DMLS vs the QR baseline on the paper's
scenarios, and short missions fused in the shared iSAM2 graph (`run_dmls`; `fleetloc report dmls`
formats and writes its result).

- Scenarios 1, 2, 3.1-3.3, 4: per case, render the Detector's camera and both robots' costmaps,
  detect (the shipped CNN when its model exists, else the oracle box), run DMLS with the handshake
  over two real Zenoh peers on 127.0.0.1 (the Pawn serves a queryable), the paper-literal variant
  (linear calibrated RoS, nearest lethal cell), and the QR baseline on the same image.
- Fused: short missions of 10 handshakes with odometry in between, fused in the shared graph (the
  Detector is the reference robot); the graph's relative pose at every handshake vs the single
  shots; then a docking station the Detector sees is delivered into the Pawn's frames.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

#: a pose this far off the truth (position or heading) is counted as wrong
WRONG_M, WRONG_DEG = 0.2, 20.0

#: The paper's numbers (Tables 1, 2, 4, 6): detections of 16 (or 1), mean abs error and variance [deg, deg^2].
PAPER = {
    "1": {"dmls_detected": 16, "dmls_mean": 3.643, "dmls_var": 13.274, "qr_detected": 8, "qr_mean": 2.229, "qr_var": 1.536},
    "2": {"dmls_detected": 16, "dmls_mean": 3.673, "dmls_var": 13.493, "qr_detected": 8, "qr_mean": 2.515, "qr_var": 6.326},
    "3.1": {"dmls_detected": 1, "dmls_mean": 0.0, "qr_detected": 1, "qr_mean": 1.0},
    "3.2": {"dmls_detected": 1, "dmls_mean": 0.0, "qr_detected": 1, "qr_mean": 0.0},
    "3.3": {"dmls_detected": 0, "qr_detected": 0},
    "4": {"dmls_detected": 16, "dmls_mean": 2.898, "dmls_var": 5.30, "qr_detected": 16, "qr_mean": 3.599, "qr_var": 5.754},
}



# ---------------------------------------------------------------- set-up
def _detector_factory(choice: str):
    """(name, make(render, rng) -> object with detect(image))."""
    from fleetloc.datasets.scenarios.dmls import OracleDetector, Noise
    from fleetloc.factors.dmls.detector import DEFAULT_MODEL, default_detector

    if choice == "cnn" or (choice == "auto" and DEFAULT_MODEL.exists()):
        cnn = default_detector()
        return "cnn", lambda render, rng: cnn
    return "oracle", lambda render, rng: OracleDetector(render, rng, Noise().box_edge_sigma_px)


class _Handshake:
    """The Pawn's handshake service on a Zenoh peer and the Detector's client on another (or in-process)."""

    def __init__(self, transport: str) -> None:
        from fleetloc.datasets.scenarios.dmls import DETECTOR_FOOTPRINT
        from fleetloc.factors.dmls.handshake import HandshakeRequest, PawnHandshake, handshake_client, handshake_key

        self.costmaps: dict[str, object] = {}
        self.pawn = {c: PawnHandshake("pawn", lambda s, c=c: self.costmaps.get("pawn"), DETECTOR_FOOTPRINT, centre=c)
                     for c in ("footprint", "cell")}
        self.sessions, self.responders, self.call = [], [], {}
        if transport == "inprocess":
            self.call = {c: p.answer for c, p in self.pawn.items()}
            return
        from fleetloc.transports.rpc import NoResponder, Responder, request
        from fleetloc.transports.zenoh_session import SessionOptions, free_tcp_endpoint, open_session

        pawn_ep, det_ep = free_tcp_endpoint(), free_tcp_endpoint()
        pawn_s = open_session(SessionOptions(mode="peer", listen=(pawn_ep,)))
        det_s = open_session(SessionOptions(mode="peer", listen=(det_ep,), connect=(pawn_ep,)))
        self.sessions = [det_s, pawn_s]
        for c, p in self.pawn.items():
            key = handshake_key("sim", f"pawn-{c}")
            self.responders.append(Responder(pawn_s, key, p.handle))
            self.call[c] = handshake_client("pawn", functools.partial(request, det_s, key, timeout_s=2.0))
            deadline = time.monotonic() + 5.0
            while True:  # wait until the queryable is routed to the Detector's peer
                try:
                    request(det_s, key, HandshakeRequest("probe", 0, 1.0, 0.1).encode(), timeout_s=0.5)
                    break
                except NoResponder:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)

    def close(self) -> None:
        for r in self.responders:
            r.close()
        for s in self.sessions:
            s.close()


def _err(est, truth) -> tuple[float, float]:
    """(heading error [deg], position error [m]) of (x, y, phi) against the truth."""
    return (math.degrees(math.remainder(est[2] - truth[2], 2 * math.pi)),
            math.hypot(est[0] - truth[0], est[1] - truth[1]))


def method_row(res, truth) -> dict:
    """One method's row of a case: its status and, when it gave a pose, the heading and errors."""
    if not res.ok:
        return {"status": res.status, "phi_deg": None, "heading_err_deg": None, "position_err_m": None, "wrong": False}
    eh, ep = _err(res.pose_xyt, truth)
    return {"status": "ok", "phi_deg": math.degrees(res.pose_xyt[2]), "heading_err_deg": eh, "position_err_m": ep,
            "wrong": abs(eh) > WRONG_DEG or ep > WRONG_M}


def method_summary(rows: list[dict], method: str) -> dict:
    """One method's detections, mean |heading error|, its variance, mean position error and wrong poses."""
    ok = [r[method] for r in rows if r[method]["status"] == "ok"]
    e = np.abs([r["heading_err_deg"] for r in ok])
    p = np.asarray([r["position_err_m"] for r in ok])
    return {f"{method}_detected": len(ok),
            f"{method}_mean_abs_heading_err_deg": float(e.mean()) if len(e) else None,
            f"{method}_heading_err_var_deg2": float(e.var()) if len(e) else None,
            f"{method}_mean_position_err_m": float(p.mean()) if len(p) else None,
            f"{method}_wrong_poses": int(sum(r["wrong"] for r in ok))}


# ---------------------------------------------------------------- scenarios 1-4
def _run_scenarios(seed: int, make_detector, hs: _Handshake, progress: bool) -> tuple[dict, dict, dict, object]:
    from fleetloc.datasets.scenarios import dmls as S
    from fleetloc.datasets.scenarios.dmls_detector_scenes import CLASS_PREFIXES, ground_truth
    from fleetloc.factors.dmls.detector_eval import match_image
    from fleetloc.factors.dmls.pipeline import DmlsParams, single_shot
    from fleetloc.factors.dmls.qr import qr_pose

    noise = S.Noise()
    cam = S.camera_at()
    wedge, linear = S.wedge_ros(), S.calibrate_linear_ros(1.0, noise, seed)
    qr_target = S.qr_target()
    params = {c: DmlsParams(S.PAWN_FOOTPRINT, centre=c, image_size=(S.IMAGE_W, S.IMAGE_H)) for c in ("footprint", "cell")}
    cases = [(name, i, c) for name, cs in S.scenarios().items() for i, c in enumerate(cs)]
    it = cases
    if progress:
        from tqdm import tqdm

        it = tqdm(cases, desc="dmls scenarios", unit="case", leave=False, file=sys.stderr)
    rows: dict[str, list] = {}
    tallies: dict = {}
    for name, i, case in it:
        rng = np.random.default_rng([seed, int(float(name) * 10), i])
        world = S.world_of(case)
        sensed = S.sense(world, (0.0, 0.0, 0.0), case.pawn_xyt, noise, rng)
        image = sensed.render.image
        detections = make_detector(sensed.render, rng).detect(image)
        match_image(detections, ground_truth(sensed.render, S.IMAGE_W, S.IMAGE_H), CLASS_PREFIXES, tallies)
        hs.costmaps["pawn"] = sensed.pawn_costmap
        stamp = 1_000_000_000 * (len(rows.get(name, [])) + 1)
        dmls = single_shot(image, detections, sensed.detector_costmap, wedge, hs.call["footprint"], params["footprint"],
                           detector_id="detector", stamp_ns=stamp)
        paper = single_shot(image, detections, sensed.detector_costmap, linear, hs.call["cell"], params["cell"],
                            detector_id="detector", stamp_ns=stamp)
        qr = qr_pose(image, cam.K, cam.world_R_cam, cam.position, qr_target)
        rows.setdefault(name, []).append({
            "pawn_xyt": case.pawn_xyt, "lab_phi_deg": math.degrees(case.pawn_xyt[2]),
            "dmls": method_row(dmls, case.pawn_xyt), "dmls_paper": method_row(paper, case.pawn_xyt),
            "qr": method_row(qr, case.pawn_xyt),
            "dmls_reason": dmls.reason, "qr_reason": qr.reason})
    summary = {}
    for name, rs in rows.items():
        s = {"poses": len(rs)}
        for m in ("dmls", "qr", "dmls_paper"):
            s.update(method_summary(rs, m))
        s["wrong_poses"] = s["dmls_wrong_poses"] + s["qr_wrong_poses"]
        summary[name] = s
    return summary, rows, tallies, linear


# ---------------------------------------------------------------- fused graph
def _run_fused(seed: int, n_seq: int, make_detector, hs: _Handshake, progress: bool) -> tuple[dict, list]:
    import gtsam

    from fleetloc.datasets.scenarios import dmls as S
    from fleetloc.estimator.shared_graph import GraphConfig, SharedGraph
    from fleetloc.factors.dmls.features import locate_feature, share_feature
    from fleetloc.factors.dmls.locate import Located
    from fleetloc.factors.dmls.pipeline import DmlsParams, single_shot, to_relative_pose
    from fleetloc.factors.odometry import xyt

    noise, odo_noise = S.Noise(), S.OdometryNoise()
    wedge = S.wedge_ros()
    params = DmlsParams(S.PAWN_FOOTPRINT, image_size=(S.IMAGE_W, S.IMAGE_H))
    missions = []
    it = range(n_seq)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="dmls fused", unit="mission", leave=False, file=sys.stderr)
    for m in it:
        rng = np.random.default_rng([seed, 99, m])
        seq = S.make_sequence(rng)
        obs, single = [], []
        for k, t in enumerate(seq.stamps_ns):
            world = S.sequence_world(seq, k)
            sensed = S.sense(world, seq.detector_xyt[k], seq.pawn_xyt[k], noise, rng)
            hs.costmaps["pawn"] = sensed.pawn_costmap
            dets = make_detector(sensed.render, rng).detect(sensed.render.image)
            res = single_shot(sensed.render.image, dets, sensed.detector_costmap, wedge, hs.call["footprint"], params,
                              detector_id="detector", stamp_ns=t)
            truth = gtsam.Pose2(*seq.detector_xyt[k]).between(gtsam.Pose2(*seq.pawn_xyt[k]))
            truth_xyt = xyt(truth)
            single.append((res, truth_xyt))
            if res.ok:
                obs.append(to_relative_pose(res, robot="detector", target="pawn", stamp_ns=t, seq=10_000 + k))  # odometry has 0..
        odo = S.sequence_odometry(seq, "detector", odo_noise, rng) + S.sequence_odometry(seq, "pawn", odo_noise, rng)
        # relinearize every update at 0.001: the default 0.05 (tuned on MRCLAM's metres and tens of
        # degrees) leaves these degree-level corrections at the first linearization point
        graph = SharedGraph(GraphConfig(reference_robot="detector", reference_pose=seq.detector_xyt[0],
                                        relinearize_threshold=0.001, relinearize_skip=1))
        # as live: one graph update per handshake, then a few more until iSAM2 has converged
        last = None
        for o in sorted(odo + obs, key=lambda o: (o.stamp_ns, 0 if o.KIND == "odometry" else 1)):
            if last is not None and o.stamp_ns != last:
                graph.flush()
            graph.process(o)
            last = o.stamp_ns
        graph.flush()
        graph.refine(5)
        fused, shots, nees = [], [], []
        for (res, truth_xyt), t in zip(single, seq.stamps_ns):
            if res.ok:
                shots.append(_err(res.pose_xyt, truth_xyt))
                e = np.asarray(gtsam.Pose2(*res.pose_xyt).localCoordinates(gtsam.Pose2(*truth_xyt)))
                nees.append(float(e @ np.linalg.solve(np.asarray(res.cov_3x3), e)))
            # the smoothed nodes of this handshake (after every handshake of the mission), not the online estimate
            d, p = graph.smoothed("detector", t, exact=True), graph.smoothed("pawn", t, exact=True)
            if d is None or p is None:
                continue
            rel = d.pose.between(p.pose)
            fused.append(_err(xyt(rel), truth_xyt))
        # feature sharing: the Detector turns to the docking station; deliver it into the Pawn's frames
        feature = None
        world = S.sequence_world(seq, None)
        sensed = S.sense(world, seq.feature_detector_xyt, seq.pawn_xyt[-1], noise, rng)
        dets = make_detector(sensed.render, rng).detect(sensed.render.image)
        found = locate_feature(dets, sensed.detector_costmap, wedge, "docking_station", S.DOCK_PANEL_FOOTPRINT)
        rto = graph.ref_T_odom("pawn")
        d_est = graph.smoothed("detector", seq.feature_stamp_ns, exact=True)
        p_est = graph.smoothed("pawn", seq.feature_stamp_ns, exact=True)
        if isinstance(found, Located) and rto is not None and d_est is not None:
            sf = share_feature("docking_station", found.centre_xy, d_est.xyt, rto[0], p_est.xyt if p_est else None)
            true_odom = gtsam.Pose2(*seq.pawn_xyt[0]).transformTo(np.asarray(seq.dock_centre_xy))
            true_body = gtsam.Pose2(*seq.pawn_xyt[-1]).transformTo(np.asarray(seq.dock_centre_xy))
            feature = {"in_pawn_odom_xy": sf.in_pawn_odom_xy, "true_in_pawn_odom_xy": tuple(map(float, true_odom)),
                       "pawn_odom_err_m": float(np.hypot(*(np.asarray(sf.in_pawn_odom_xy) - true_odom))),
                       "pawn_body_err_m": float(np.hypot(*(np.asarray(sf.in_pawn_body_xy) - true_body)))}
        else:
            feature = {"status": getattr(found, "status", "no_link"), "reason": getattr(found, "reason", "")}
        missions.append({"handshakes": len(seq.stamps_ns), "single_ok": len(shots), "fused": fused, "single": shots,
                         "single_nees": nees,
                         "feature": feature, "graph_stats": dict(graph.diagnostics().stats)})
    return fused_summary(missions), missions


def fused_summary(missions: list[dict]) -> dict:
    """The fused missions' errors next to the single shots', and the shared features'."""
    f = np.asarray([e for m in missions for e in m["fused"]]).reshape(-1, 2)
    s = np.asarray([e for m in missions for e in m["single"]]).reshape(-1, 2)
    last = np.asarray([m["fused"][-1] for m in missions if m["fused"]]).reshape(-1, 2)
    feats = [m["feature"] for m in missions if "pawn_odom_err_m" in m["feature"]]
    return {
        "missions": len(missions), "handshakes_per_mission": missions[0]["handshakes"] if missions else 0,
        "mean_abs_heading_err_deg": float(np.abs(f[:, 0]).mean()) if len(f) else None,
        "position_err_m": float(f[:, 1].mean()) if len(f) else None,
        "evaluated_poses": int(len(f)),
        "last_handshake_mean_abs_heading_err_deg": float(np.abs(last[:, 0]).mean()) if len(last) else None,
        "last_handshake_position_err_m": float(last[:, 1].mean()) if len(last) else None,
        "single_shot_mean_abs_heading_err_deg": float(np.abs(s[:, 0]).mean()) if len(s) else None,
        "single_shot_position_err_m": float(s[:, 1].mean()) if len(s) else None,
        "single_shot_detected": int(len(s)),
        # mean of e^T cov^-1 e over the single shots (3 for a consistent covariance, 3 dof)
        "single_shot_mean_nees": float(np.mean([v for m in missions for v in m["single_nees"]]))
        if any(m["single_nees"] for m in missions) else None,
        "feature_shared": len(feats),
        "feature_pawn_odom_err_m": float(np.mean([x["pawn_odom_err_m"] for x in feats])) if feats else None,
        "feature_pawn_body_err_m": float(np.mean([x["pawn_body_err_m"] for x in feats])) if feats else None,
    }


@dataclass(frozen=True)
class DmlsStudy:
    """What `run_dmls` measured. `scenarios`: per scenario the summary of each method; `cases`: per
    scenario each case's rows; `tallies`: per class the detector's matches on these renders;
    `linear`: the paper-literal RoS calibration; `fused`, `missions`: the fused-graph missions and
    their summary; `oracle`: the same scenes with the oracle box (with the CNN only, else None);
    `noise`: the scene and odometry noise the runs drew."""

    detector: str
    seed: int
    transport: str
    scenarios: dict
    cases: dict
    tallies: dict
    linear: object
    fused: dict
    missions: list
    oracle: dict | None
    noise: dict
    wall_s: float


def run_dmls(seed: int = 0, detector: str = "auto", sequences: int = 20, transport: str = "zenoh",
             with_oracle: bool = True, progress: bool = True) -> DmlsStudy:
    """The scenarios and `sequences` fused missions at `seed` with the `detector` box source (auto:
    the CNN when its model exists), the handshake over `transport`; with the CNN and `with_oracle`,
    everything again with the oracle box on the same scenes. Progress bars on stderr if `progress`."""
    from fleetloc.datasets.scenarios.dmls import Noise, OdometryNoise

    source, make_detector = _detector_factory(detector)
    hs = _Handshake(transport)
    t0 = time.monotonic()
    oracle = None
    try:
        summary, rows, tallies, linear = _run_scenarios(seed, make_detector, hs, progress)
        fused, missions = _run_fused(seed, sequences, make_detector, hs, progress)
        if source == "cnn" and with_oracle:
            # the same scenes (same seeds) with the oracle box: what the front-end does given a good box
            _, make_oracle = _detector_factory("oracle")
            o_summary, o_rows, _, _ = _run_scenarios(seed, make_oracle, hs, progress)
            o_fused, _ = _run_fused(seed, sequences, make_oracle, hs, progress)
            oracle = {"scenarios": o_summary, "fused": o_fused, "cases": o_rows}
    finally:
        hs.close()
    noise = {**Noise().__dict__, "costmap_resolution_m": 0.05, "odometry": OdometryNoise().__dict__}
    return DmlsStudy(source, seed, transport, summary, rows, tallies, linear, fused, missions, oracle, noise,
                     time.monotonic() - t0)
