"""TUM round trip and the report writer on a tiny synthetic comparison."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fleetloc.estimator.metrics import evaluate
from fleetloc.estimator.types import MethodResult, Trajectory
from fleetloc.transports.report import write_report
from fleetloc.transports.report_plots import error_axis_top, position_sigma_bound
from fleetloc.transports.tum import read_tum, write_tum

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_tum_round_trip_is_exact_in_time_and_close_in_pose(tmp_path) -> None:
    stamps = np.array([0, 1, 1_699_999_999_123_456_789, 1_700_000_000_000_000_001], dtype=np.int64)
    xyt = np.array([[0.0, 0.0, 0.0], [1.5, -2.25, math.pi - 1e-6], [3.0, 4.0, -math.pi / 2], [-1, 2, 3.0]])
    path = tmp_path / "a.txt"
    write_tum(path, Trajectory(stamps, xyt))
    first = path.read_text().splitlines()[1].split()
    assert first[0] == "0.000000001" and len(first) == 8 and first[3] == "0.0"
    back = read_tum(path)
    np.testing.assert_array_equal(back.stamps_ns, stamps)
    np.testing.assert_allclose(back.xyt[:, :2], xyt[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back.xyt[:, 2] - xyt[:, 2]))), 0.0, atol=1e-9)


def test_read_tum_rejects_a_malformed_line(tmp_path) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0\n")
    with pytest.raises(ValueError, match="bad.txt:3"):
        read_tum(path)


def _scene() -> tuple[dict[str, Trajectory], list[MethodResult]]:
    """Two robots, truth at 20 Hz over 20 s; an 'ekf' with covariance and a 'graph' that links b late."""
    stamps = 5 * 10**9 + 50_000_000 * np.arange(400, dtype=np.int64)
    t = (stamps - stamps[0]) / 1e9
    truth = {"a": Trajectory(stamps, np.column_stack([np.cos(0.3 * t), np.sin(0.3 * t), 0.3 * t + np.pi / 2])),
             "b": Trajectory(stamps, np.column_stack([2 + 0.1 * t, 0.5 * np.ones_like(t), np.zeros_like(t)]))}
    rng = np.random.default_rng(3)
    ev = stamps[::4]
    ekf, graph = {}, {}
    for robot, traj in truth.items():
        xyt = traj.xyt[::4]
        ekf[robot] = Trajectory(ev, xyt + rng.normal(0, 0.1, xyt.shape),
                                np.repeat(np.diag([0.01, 0.01, 0.01])[None], len(ev), 0))
        graph[robot] = Trajectory(ev, xyt + rng.normal(0, 0.02, xyt.shape))
    graph["b"] = Trajectory(ev[30:], graph["b"].xyt[30:])
    results = [MethodResult("ekf", ekf, wall_s=0.5, info={"gain": float("nan"), "steps": 100}),
               MethodResult("isam2/graph", graph, wall_s=0.0, info={})]
    return truth, results


def test_write_report_writes_every_file_with_the_required_keys(tmp_path) -> None:
    truth, results = _scene()
    metrics = {r.name: evaluate(r.trajectories, truth) for r in results}
    extra = {"noise": {"range_sigma_m": 0.05, "bad": float("inf")}, "robots_linked": ["a", "b"],
             "arr": np.arange(3)}
    report = write_report(tmp_path / "out", "synthetic", "replay", 20.0, results, truth, metrics, extra)
    out = tmp_path / "out"

    text = (out / "report.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text)
    assert data == report
    assert (data["source"], data["mode"], data["duration_s"]) == ("synthetic", "replay", 20.0)
    assert set(data["methods"]) == {"ekf", "isam2/graph"}
    for name, m in data["methods"].items():
        for key in ("ate_rmse_m", "heading_rmse_deg", "pairwise_rmse_m", "nees", "per_robot", "wall_s",
                    "realtime_factor", "coverage", "info"):
            assert key in m, (name, key)
        assert set(m["per_robot"]) == {"a", "b"}
        assert all("ate_rmse_m" in v for v in m["per_robot"].values())
    ekf, graph = data["methods"]["ekf"], data["methods"]["isam2/graph"]
    assert ekf["realtime_factor"] == pytest.approx(40.0)
    assert graph["realtime_factor"] is None  # wall 0 s -> inf -> null
    assert ekf["info"]["gain"] is None and ekf["info"]["steps"] == 100
    assert ekf["nees"] is not None and graph["nees"] is None
    assert graph["coverage"] == pytest.approx((100 + 70) / 200)
    assert ekf["ate_rmse_m"] == pytest.approx(metrics["ekf"]["ate_rmse_m"])
    assert data["extra"]["noise"]["bad"] is None and data["extra"]["arr"] == [0, 1, 2]

    md = (out / "report.md").read_text()
    assert "| method | ATE RMSE [m] | heading RMSE [deg] | team heading bias [deg] | pairwise RMSE [m] | NEES | coverage |" in md
    assert "Relative to `ekf`" in md and "| ekf | 1.00 | 1.00 |" in md
    assert "(trajectories.png)" in md and "(errors.png)" in md and "range_sigma_m" in md
    assert "85.0 %" in md  # graph coverage

    assert "(robot_trajectories.png)" in md
    for png in ("trajectories.png", "robot_trajectories.png", "errors.png"):
        blob = (out / png).read_bytes()
        assert blob[:8] == PNG_SIGNATURE and len(blob) > 5000
    tum = sorted(p.name for p in (out / "tum").iterdir())
    assert tum == ["ekf_a.txt", "ekf_b.txt", "isam2_graph_a.txt", "isam2_graph_b.txt",
                   "truth_a.txt", "truth_b.txt"]
    back = read_tum(out / "tum" / "truth_b.txt")
    np.testing.assert_array_equal(back.stamps_ns, truth["b"].stamps_ns[::4])
    np.testing.assert_allclose(back.xyt, truth["b"].xyt[::4], atol=1e-9)
    written = {str(f.relative_to(out)) for f in out.rglob("*") if f.is_file()}
    assert set(data["files"]) == written  # report.json lists exactly what the folder holds


def test_write_report_evaluates_methods_missing_from_metrics(tmp_path) -> None:
    truth, results = _scene()
    report = write_report(tmp_path, "synthetic", "replay", 20.0, results[1:], truth, {})
    assert report["methods"]["isam2/graph"]["ate_rmse_m"] == pytest.approx(
        evaluate(results[1].trajectories, truth)["ate_rmse_m"])
    assert "Relative to" not in (tmp_path / "report.md").read_text()


def test_a_report_into_a_used_folder_keeps_no_tum_file_of_the_earlier_run(tmp_path) -> None:
    """`evo tum/*` must not mix runs: an earlier report's robots/methods are gone after a new one."""
    truth, results = _scene()
    write_report(tmp_path, "synthetic", "replay", 20.0, results, truth, {})
    write_report(tmp_path, "synthetic", "replay", 20.0, results[:1], {"a": truth["a"]}, {})
    assert sorted(p.name for p in (tmp_path / "tum").iterdir()) == ["ekf_a.txt", "ekf_b.txt", "truth_a.txt"]


def test_error_axes_are_scaled_to_the_estimators_not_to_dead_reckoning() -> None:
    errors = {"isam2": np.array([0.01, 0.2, np.nan]), "ekf": np.array([0.05, 0.1]),
              "deadreckoning": np.array([0.1, 3.0])}
    assert error_axis_top(errors) == (pytest.approx(0.22), True)
    assert error_axis_top({**errors, "deadreckoning": np.array([0.1, 0.21])}) == (pytest.approx(0.22), False)
    assert error_axis_top({"deadreckoning": np.array([1.0])}) == (None, False)  # nothing else: matplotlib's own


def test_the_markdown_explains_the_counters_its_method_info_holds(tmp_path) -> None:
    truth, results = _scene()
    results[0].info.update({"gated": 3, "graph_stats": {"islands_merged": 1, "factor_range": 7}})
    md = (write_report(tmp_path, "synthetic", "replay", 20.0, results, truth, {}) and
          (tmp_path / "report.md").read_text())
    legend = md[md.index("What the counters count:"):]
    assert "- `gated`: measurements refused by the innovation gate" in legend
    assert "- `islands_merged`:" in legend and "- `factor_range`: measurement factors added" in legend
    assert "`applied`" not in legend  # only the counters present


def test_the_sigma_bound_is_k_times_the_largest_position_sigma_in_any_frame() -> None:
    """3 sqrt(lambda_max) of the (x, y) block: 3 * 2 m for variances (4, 1) m^2, also rotated by 30 deg
    (a body-frame block has the world-frame one's eigenvalues); heading variance plays no part."""
    c, s_ = math.cos(math.radians(30)), math.sin(math.radians(30))
    rot = np.array([[c, -s_], [s_, c]])
    covs = np.zeros((2, 3, 3))
    covs[0, :2, :2] = np.diag([4.0, 1.0])
    covs[1, :2, :2] = rot @ np.diag([1.0, 4.0]) @ rot.T
    covs[:, 2, 2] = 100.0
    traj = Trajectory(np.array([1, 2]), np.zeros((2, 3)), covs)
    np.testing.assert_allclose(position_sigma_bound(traj), [6.0, 6.0], rtol=1e-12)
    np.testing.assert_allclose(position_sigma_bound(traj, k=1.0), [2.0, 2.0], rtol=1e-12)
    assert position_sigma_bound(Trajectory(np.array([1]), np.zeros((1, 3)))) is None


def test_surveyed_landmarks_are_drawn_in_the_trajectory_plot(tmp_path) -> None:
    """landmarks= adds them to trajectories.png (and only there): the figure changes, the rest not."""
    truth, results = _scene()
    plain = write_report(tmp_path / "plain", "synthetic", "landmarks", 20.0, results, truth, {})
    marked = write_report(tmp_path / "marked", "synthetic", "landmarks", 20.0, results, truth, {},
                          landmarks={"L0": (0.5, 0.5), "L1": (2.0, -1.0)})
    assert plain["methods"] == marked["methods"]
    assert (tmp_path / "plain" / "trajectories.png").read_bytes() != (tmp_path / "marked" / "trajectories.png").read_bytes()
    assert (tmp_path / "plain" / "errors.png").read_bytes() == (tmp_path / "marked" / "errors.png").read_bytes()


def test_a_graph_methods_links_are_scored_against_truth_and_shown(tmp_path) -> None:
    """A method whose info has `links` (estimator.links.graph_links) gets them scored as
    methods[NAME]["links"] (out of its info), and report.md a row per robot."""
    truth, results = _scene()
    true_b = truth["b"].xyt[40]  # b's odometry frame: its pose at its first node, 2 s in
    origin = int(truth["b"].stamps_ns[40])
    links = {"a": {"linked_at_ns": int(truth["a"].stamps_ns[0]), "by": "start given", "origin_ns": int(truth["a"].stamps_ns[0]),
                   "ref_T_odom": list(truth["a"].xyt[0]), "sigma": [0.01, 0.01, 0.01], "cov": (np.eye(3) * 1e-4).tolist()},
             "b": {"linked_at_ns": origin + 4_000_000_000, "by": "point alignment", "origin_ns": origin,
                   "ref_T_odom": [true_b[0] + 0.3, true_b[1] - 0.4, true_b[2] + math.radians(2.0)],
                   "sigma": [0.1, 0.2, 0.05], "cov": np.diag([0.01, 0.04, 0.0025]).tolist()}}
    results[1] = MethodResult("isam2", results[1].trajectories, 1.0, {"linked": ["a", "b"], "links": links})
    report = write_report(tmp_path, "synthetic", "replay", 20.0, results, truth, {})
    m = report["methods"]["isam2"]
    assert "links" not in m["info"] and m["info"]["linked"] == ["a", "b"]
    b = m["links"]["b"]
    assert b["error_m"] == pytest.approx(0.5) and b["error_deg"] == pytest.approx(2.0)
    assert b["linked_at_s"] == pytest.approx(6.0)  # from the earliest stamp (truth's), 2 s + 4 s
    import gtsam

    e = np.asarray(gtsam.Pose2(*links["b"]["ref_T_odom"]).localCoordinates(gtsam.Pose2(*true_b)))
    assert b["nees"] == pytest.approx(e @ np.linalg.solve(np.array(links["b"]["cov"]), e) / 3.0)
    assert m["links"]["a"]["error_m"] == pytest.approx(0.0)
    md = (tmp_path / "report.md").read_text()
    assert "## Links to the reference frame" in md
    assert _explained_tables(md, set(report["methods"])) == 4
    assert "| isam2 | b | 6.0 | point alignment |" in md and "| 0.500 | 2.00 |" in md
    assert "links" not in report["methods"]["ekf"]


def _tables(md: str) -> list[tuple[list[str], str]]:
    """(header cells, the text up to the next heading) of every table in a report.md."""
    found, lines = [], md.splitlines()
    for k, line in enumerate(lines[:-1]):
        if line.startswith("| ") and lines[k + 1].startswith("|---"):
            rest = "\n".join(lines[k + 2:])
            found.append(([c.strip() for c in line.strip("|").split("|")], rest.split("\n## ")[0]))
    return found


def _explained_tables(md: str, methods: set[str]) -> int:
    """Assert every column of every table is named in the `Columns:` list under it; the tables."""
    tables = _tables(md)
    for header, below in tables:
        legend = below[below.index("Columns:"):]
        for column in header:
            if column in ("method", "robot") or column in methods:
                continue
            assert f"`{column.split(' x, y')[0].split(' [')[0]}" in legend, (column, legend)
        if set(header) & methods:
            assert "one per method" in legend
    return len(tables)


def test_every_column_is_explained_under_its_table_and_the_counters_are_in_the_appendix(tmp_path) -> None:
    truth, results = _scene()
    log = {"files": 1, "records": 10, "torn_tail": 0, "server_counts": {"accepted": 9}}
    results[0].info.update(log)  # a server log's replay: the graph's info holds the log's counters
    write_report(tmp_path, "synthetic", "live", 20.0, results, truth, {},
                 extra={"start_poses_given": {"ekf": "all robots"}, "log": log})
    md = (tmp_path / "report.md").read_text()
    assert _explained_tables(md, {r.name for r in results}) == 3  # no graph links in this scene
    body, appendix = md.split("## Appendix: counters and data")
    assert "torn_tail" not in body and "initial_error" not in body and "`start_poses_given`: ekf: all robots" in body
    assert appendix.count("**torn_tail**") == 1, "the log's counters once"
    assert "- `torn_tail`: log files whose last record was cut" in appendix


def test_plot_titles_name_the_run() -> None:
    from fleetloc.transports.report_plots import run_title

    assert run_title({"source": "out/demo/log", "mode": "live"}) == "demo/log (server log re-estimated)"
    assert run_title({"source": "../data/MRCLAM_Dataset6/", "mode": "landmarks",
                      "extra": {"outliers": {"fraction": 0.1, "seed": 3}}}) == \
        "MRCLAM_Dataset6 (landmarks mode, 10% outliers, seed 3)"
    assert run_title({"source": "sample:mrclam6", "mode": "relative",
                      "extra": {"outliers": {"fraction": 0.0, "seed": 0}}}) == "sample:mrclam6 (relative mode)"


@pytest.mark.parametrize("n, shape, spare", [(1, (1, 1), False), (4, (2, 2), False), (5, (2, 3), True),
                                             (6, (2, 3), False), (7, (4, 2), True)])
def test_plot_grids_have_no_empty_panel(n, shape, spare) -> None:
    """Every panel of a grid is drawn on; at most one slot is left, and it holds the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleetloc.transports.report_plots import _grid

    fig, axes, legend_slot = _grid(n)
    assert len(axes) == n and (legend_slot is not None) == spare
    assert len(fig.axes) == n + spare and axes[0].get_gridspec().get_geometry() == shape
    plt.close(fig)
