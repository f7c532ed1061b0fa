"""`fleetloc report dmls`: the DMLS paper's experiments (seed 000) in simulation, DMLS vs the QR baseline.

Wiring only (the algorithms are in factors.dmls, the scenes in datasets.scenarios.dmls):
- Scenarios 1, 2, 3.1-3.3, 4: per case, render the Detector's camera and both robots' costmaps,
  detect (the shipped CNN when its model exists, else the oracle box; `--detector`), run DMLS with the
  handshake over two real Zenoh peers on 127.0.0.1 (the Pawn serves a queryable), the paper-literal
  variant (linear calibrated RoS, nearest lethal cell), and the QR baseline on the same image.
- Fused: `--sequences` short missions of 10 handshakes with odometry in between, fused in the shared
  iSAM2 graph (the Detector is the reference robot); the graph's relative pose at every handshake vs
  the single shots; then a docking station the Detector sees is delivered into the Pawn's frames.
Writes DIR/report.json, DIR/report.md and DIR/heading_errors.png.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

import numpy as np

from fleetloc.tools.commands import non_negative_int, positive_int

WRONG_M, WRONG_DEG = 0.2, 20.0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dmls", help="DMLS (CNN box + costmap + handshake) vs QR-code pose on the paper's scenarios, plus the fused graph",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", metavar="DIR", default="out/report-dmls", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="scene noise seed (lidar, pixels, box edges, odometry; default 0)")
    p.add_argument("--detector", choices=("auto", "cnn", "oracle"), default="auto",
                   help="box source: the shipped ONNX CNN, the renderer's truth box + N(0, 2 px) edges, or auto "
                        "(the CNN when factors/dmls/models/dmls_detector.onnx exists)")
    p.add_argument("--sequences", type=positive_int, default=20,
                   help="fused-graph missions of 10 handshakes (default 20; the README's results table has what "
                        "seed 0 gives)")
    p.add_argument("--transport", choices=("zenoh", "inprocess"), default="zenoh",
                   help="handshake over Zenoh peers on 127.0.0.1 (default) or a direct call")
    p.add_argument("--no-oracle", action="store_true",
                   help="with the CNN, skip the second pass over the same scenes with the oracle box (default: both passes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    p.set_defaults(func=run)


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


def _method_row(res, truth) -> dict:
    if not res.ok:
        return {"status": res.status, "phi_deg": None, "heading_err_deg": None, "position_err_m": None, "wrong": False}
    eh, ep = _err(res.pose_xyt, truth)
    return {"status": "ok", "phi_deg": math.degrees(res.pose_xyt[2]), "heading_err_deg": eh, "position_err_m": ep,
            "wrong": abs(eh) > WRONG_DEG or ep > WRONG_M}


def _summary(rows: list[dict], method: str) -> dict:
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
            "dmls": _method_row(dmls, case.pawn_xyt), "dmls_paper": _method_row(paper, case.pawn_xyt),
            "qr": _method_row(qr, case.pawn_xyt),
            "dmls_reason": dmls.reason, "qr_reason": qr.reason})
    summary = {}
    for name, rs in rows.items():
        s = {"poses": len(rs)}
        for m in ("dmls", "qr", "dmls_paper"):
            s.update(_summary(rs, m))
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
            d, p = _smoothed(graph, "detector", t), _smoothed(graph, "pawn", t)
            if d is None or p is None:
                continue
            rel = d.between(p)
            fused.append(_err(xyt(rel), truth_xyt))
        # feature sharing: the Detector turns to the docking station; deliver it into the Pawn's frames
        feature = None
        world = S.sequence_world(seq, None)
        sensed = S.sense(world, seq.feature_detector_xyt, seq.pawn_xyt[-1], noise, rng)
        dets = make_detector(sensed.render, rng).detect(sensed.render.image)
        found = locate_feature(dets, sensed.detector_costmap, wedge, "docking_station", S.DOCK_PANEL_FOOTPRINT)
        rto = graph.ref_T_odom("pawn")
        d_est, p_est = _smoothed(graph, "detector", seq.feature_stamp_ns), _smoothed(graph, "pawn", seq.feature_stamp_ns)
        if isinstance(found, Located) and rto is not None and d_est is not None:
            sf = share_feature("docking_station", found.centre_xy, xyt(d_est), rto[0], xyt(p_est) if p_est else None)
            true_odom = gtsam.Pose2(*seq.pawn_xyt[0]).transformTo(np.asarray(seq.dock_centre_xy))
            true_body = gtsam.Pose2(*seq.pawn_xyt[-1]).transformTo(np.asarray(seq.dock_centre_xy))
            feature = {"in_pawn_odom_xy": sf.in_pawn_odom_xy, "true_in_pawn_odom_xy": tuple(map(float, true_odom)),
                       "pawn_odom_err_m": float(np.hypot(*(np.asarray(sf.in_pawn_odom_xy) - true_odom))),
                       "pawn_body_err_m": float(np.hypot(*(np.asarray(sf.in_pawn_body_xy) - true_body)))}
        else:
            feature = {"status": getattr(found, "status", "no_link"), "reason": getattr(found, "reason", "")}
        missions.append({"handshakes": len(seq.stamps_ns), "single_ok": len(shots), "fused": fused, "single": shots,
                         "single_nees": nees,
                         "feature": feature, "graph_stats": dict(graph.stats)})
    return _fused_summary(missions), missions


def _smoothed(graph, robot: str, stamp_ns: int):
    """iSAM2's current estimate of `robot`'s node at exactly stamp_ns (a gtsam.Pose2), or None.

    SharedGraph.estimate() reads a past node from its insertion guess (only each robot's latest node
    is refreshed after an update), so the smoothed value of past handshakes is read here directly."""
    track = graph.tracks.get(robot)
    key = track.node_at(stamp_ns) if track is not None else None
    if key is None or robot not in graph.linked:
        return None
    return graph.isam.calculateEstimatePose2(key)



def _fused_summary(missions: list[dict]) -> dict:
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


# ---------------------------------------------------------------- report
#: The paper's numbers (Tables 1, 2, 4, 6): detections of 16 (or 1), mean abs error and variance [deg, deg^2].
PAPER = {
    "1": {"dmls_detected": 16, "dmls_mean": 3.643, "dmls_var": 13.274, "qr_detected": 8, "qr_mean": 2.229, "qr_var": 1.536},
    "2": {"dmls_detected": 16, "dmls_mean": 3.673, "dmls_var": 13.493, "qr_detected": 8, "qr_mean": 2.515, "qr_var": 6.326},
    "3.1": {"dmls_detected": 1, "dmls_mean": 0.0, "qr_detected": 1, "qr_mean": 1.0},
    "3.2": {"dmls_detected": 1, "dmls_mean": 0.0, "qr_detected": 1, "qr_mean": 0.0},
    "3.3": {"dmls_detected": 0, "qr_detected": 0},
    "4": {"dmls_detected": 16, "dmls_mean": 2.898, "dmls_var": 5.30, "qr_detected": 16, "qr_mean": 3.599, "qr_var": 5.754},
}


def _f(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _phi(row: dict) -> str:
    return "–" if row["phi_deg"] is None else f"{row['phi_deg']:.1f}°"


def _markdown(report: dict, rows: dict) -> str:
    out = ["# DMLS vs QR-code pose estimation (seed 000), simulated", "",
           f"Command: `{report['command']}`  ", f"Detector: **{report['detector']['source']}**; handshake over "
           f"**{report['transport']}**; noise: {report['noise']}", "",
           "DMLS = pinhole-wedge RoS + nearest cluster + centre from the footprint + handshake + atan2 heading; "
           "DMLS-paper = the paper's calibrated linear RoS and nearest lethal cell on both sides; "
           "QR = OpenCV QRCodeDetector + solvePnP (IPPE square). Mean = mean |heading error| over the detected "
           "poses, variance of |error| (deg²); a pose > 0.2 m or 20° off is wrong.", "",
           "## Summary next to the paper", "",
           "| scenario | poses | DMLS det. | DMLS mean | DMLS var | paper DMLS | QR det. | QR mean | QR var | paper QR | DMLS-paper det. / mean | wrong |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in report["scenarios"].items():
        p = PAPER.get(name, {})
        out.append(f"| {name} | {s['poses']} | {s['dmls_detected']} | {_f(s['dmls_mean_abs_heading_err_deg'])} | "
                   f"{_f(s['dmls_heading_err_var_deg2'])} | {p.get('dmls_detected', '–')} / {_f(p.get('dmls_mean'))} / {_f(p.get('dmls_var'))} | "
                   f"{s['qr_detected']} | {_f(s['qr_mean_abs_heading_err_deg'])} | {_f(s['qr_heading_err_var_deg2'])} | "
                   f"{p.get('qr_detected', '–')} / {_f(p.get('qr_mean'))} / {_f(p.get('qr_var'))} | "
                   f"{s['dmls_paper_detected']} / {_f(s['dmls_paper_mean_abs_heading_err_deg'])} | {s['wrong_poses']} |")
    fu = report["fused"]
    out += ["", "## Fused graph (shared iSAM2) vs single shots", "",
            f"{fu['missions']} missions × {fu['handshakes_per_mission']} handshakes with odometry in between "
            f"(the Pawn wanders 0.9–1.4 m ahead, turning up to ±45° a step; the Detector turns up to ±10°).", "",
            "| estimate | mean abs heading error [deg] | mean position error [m] | poses |", "|---|---|---|---|",
            f"| single-shot DMLS (mean NEES {_f(fu['single_shot_mean_nees'])}, 3 = consistent) | {_f(fu['single_shot_mean_abs_heading_err_deg'])} | {_f(fu['single_shot_position_err_m'], 3)} | {fu['single_shot_detected']} |",
            f"| fused graph, every handshake | {_f(fu['mean_abs_heading_err_deg'])} | {_f(fu['position_err_m'], 3)} | {fu['evaluated_poses']} |",
            f"| fused graph, last handshake | {_f(fu['last_handshake_mean_abs_heading_err_deg'])} | {_f(fu['last_handshake_position_err_m'], 3)} | {fu['missions']} |",
            "", f"Docking station shared into the Pawn's odometry frame in {fu['feature_shared']} of {fu['missions']} "
            f"missions: mean error {_f(fu['feature_pawn_odom_err_m'], 3)} m (its body frame: {_f(fu['feature_pawn_body_err_m'], 3)} m).", ""]
    if report.get("oracle"):
        o = report["oracle"]
        out += ["## The same scenes with the oracle box (truth box + N(0, 2 px) edges)", "",
                "| scenario | DMLS det. | DMLS mean | QR det. | QR mean | wrong |", "|---|---|---|---|---|---|"]
        for name, s in o["scenarios"].items():
            out.append(f"| {name} | {s['dmls_detected']}/{s['poses']} | {_f(s['dmls_mean_abs_heading_err_deg'])} | "
                       f"{s['qr_detected']}/{s['poses']} | {_f(s['qr_mean_abs_heading_err_deg'])} | {s['wrong_poses']} |")
        of = o["fused"]
        out += ["", f"Fused with the oracle box: {_f(of['mean_abs_heading_err_deg'])} deg, {_f(of['position_err_m'], 3)} m "
                f"(single shots {_f(of['single_shot_mean_abs_heading_err_deg'])} deg, {_f(of['single_shot_position_err_m'], 3)} m, "
                f"{of['single_shot_detected']} of {of['missions'] * of['handshakes_per_mission']}).", ""]
    det = report["detector"]
    out += ["## Detector on these renders", "", f"source {det['source']}: recall {_f(det['recall'], 3)}, precision "
            f"{_f(det['precision'], 3)} (pawn class, IoU ≥ 0.5)", ""]
    titles = {"1": "Table 1 — Scenario 1 (d = 1.00 m)", "2": "Table 2 — Scenario 2 (d = 1.40 m)",
              "3.1": "Table 4 — Scenario 3.1", "3.2": "Table 4 — Scenario 3.2", "3.3": "Scenario 3.3 (Pawn hidden)",
              "4": "Table 6 — Scenario 4 (360°)"}
    for name, rs in rows.items():
        s = report["scenarios"][name]
        out += [f"## {titles.get(name, name)}", "", "| Pawn pos | Lab φ | DMLS φ | QR φ | DMLS-paper φ | DMLS status | QR status |",
                "|---|---|---|---|---|---|---|"]
        for r in rs:
            x, y, _ = r["pawn_xyt"]
            out.append(f"| ({x:.2f} m, {y:.2f} m) | {r['lab_phi_deg']:.0f}° | {_phi(r['dmls'])} | {_phi(r['qr'])} | "
                       f"{_phi(r['dmls_paper'])} | {r['dmls']['status']} | {r['qr']['status']} |")
        out += [f"| Mean | | {_f(s['dmls_mean_abs_heading_err_deg'])} | {_f(s['qr_mean_abs_heading_err_deg'])} | "
                f"{_f(s['dmls_paper_mean_abs_heading_err_deg'])} | | |",
                f"| Variance | | {_f(s['dmls_heading_err_var_deg2'])} | {_f(s['qr_heading_err_var_deg2'])} | "
                f"{_f(s['dmls_paper_heading_err_var_deg2'])} | | |",
                f"| Detections | | {s['dmls_detected']}/{s['poses']} | {s['qr_detected']}/{s['poses']} | "
                f"{s['dmls_paper_detected']}/{s['poses']} | | |", ""]
    return "\n".join(out) + "\n"


def _plot(path: Path, rows: dict, missions: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    ax = axes[0]
    labels, k = [], 0
    for name, rs in rows.items():
        for r in rs:
            for m, off, col in (("dmls", -0.25, "tab:blue"), ("qr", 0.0, "tab:orange"), ("dmls_paper", 0.25, "tab:green")):
                e = r[m]["heading_err_deg"]
                if e is not None:
                    ax.bar(k + off, abs(e), width=0.25, color=col)
            labels.append(name)
            k += 1
    ax.set_xticks(range(k), labels, rotation=90, fontsize=6)
    ax.set_ylabel("|heading error| [deg]")
    ax.set_title("per case: DMLS (blue), QR (orange), DMLS-paper (green); gaps = not detected")
    ax = axes[1]
    single = np.abs([e[0] for m in missions for e in m["single"]])
    fused = np.abs([e[0] for m in missions for e in m["fused"]])
    bins = np.linspace(0, max(4.0, float(single.max(initial=0)) + 0.5), 20)
    ax.hist(single, bins=bins, alpha=0.6, label="single-shot DMLS")
    ax.hist(fused, bins=bins, alpha=0.6, label="fused graph")
    ax.set_xlabel("|heading error| [deg]")
    ax.legend()
    ax.set_title("fused-graph missions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from fleetloc.datasets.scenarios.dmls import Noise, OdometryNoise
    from fleetloc.transports.report import jsonable

    progress = not args.no_progress
    source, make_detector = _detector_factory(args.detector)
    hs = _Handshake(args.transport)
    t0 = time.monotonic()
    oracle = None
    try:
        summary, rows, tallies, linear = _run_scenarios(args.seed, make_detector, hs, progress)
        fused, missions = _run_fused(args.seed, args.sequences, make_detector, hs, progress)
        if source == "cnn" and not args.no_oracle:
            # the same scenes (same seeds) with the oracle box: what the front-end does given a good box
            _, make_oracle = _detector_factory("oracle")
            o_summary, o_rows, _, _ = _run_scenarios(args.seed, make_oracle, hs, progress)
            o_fused, _ = _run_fused(args.seed, args.sequences, make_oracle, hs, progress)
            oracle = {"scenarios": o_summary, "fused": o_fused, "cases": o_rows}
    finally:
        hs.close()
    pawn = tallies.get("pawn")
    report = {
        "command": f"fleetloc report dmls --report {args.report} --seed {args.seed} --detector {args.detector} "
                   f"--sequences {args.sequences} --transport {args.transport}",
        "seed": args.seed, "transport": args.transport,
        "noise": {**Noise().__dict__, "costmap_resolution_m": 0.05, "odometry": OdometryNoise().__dict__},
        "scenarios": summary, "fused": fused,
        "detector": {"source": source, "recall": pawn.recall if pawn else None, "precision": pawn.precision if pawn else None,
                     "per_class": {k: v.summary() for k, v in tallies.items()}},
        "oracle": oracle,
        "linear_ros_calibration": {"j_min": linear.j_min, "j_max": linear.j_max, "npc": linear.npc},
        "paper": PAPER, "wall_s": time.monotonic() - t0,
        "cases": rows, "missions": missions,
    }
    out = Path(args.report)
    out.mkdir(parents=True, exist_ok=True)
    import json

    (out / "report.json").write_text(json.dumps(jsonable(report), indent=1))
    md = _markdown(report, rows)
    (out / "report.md").write_text(md)
    _plot(out / "heading_errors.png", rows, missions)
    print(md.split("## Detector")[0])
    print(f"report written to {out}/report.md", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    from fleetloc.tools.commands import standalone

    return standalone(register, "fleetloc report", argv)


if __name__ == "__main__":
    sys.exit(main())
