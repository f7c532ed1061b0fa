"""--cluster (tools.app.cluster): a report's replays and a folder's logs as dask.distributed tasks on
real worker processes (a LocalCluster the command starts, or a scheduler this test starts on
127.0.0.1), giving the files of the in-process run; a worker killed mid-report; bad values refused."""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import pytest

from fleetloc.tools.bench_cluster import ClusterBench, compare_runs, report_files, without_wall
from fleetloc.tools.cli import main

#: a short report: both modes, clean and two outlier seeds (6 replays), 20 s of the embedded sample
REPORT = ["report", "mrclam", "sample:mrclam6", "--seeds", "1,2", "--time-limit", "20", "--methods", "isam2,ekf",
          "--no-progress"]


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> ClusterBench:
    """`fleetloc bench cluster`'s comparison: the report in-process (the default), then with --cluster
    local:2 (a LocalCluster of 2 worker processes the command starts and closes)."""
    return compare_runs(REPORT, "local:2", tmp_path_factory.mktemp("bench"))


@pytest.fixture(scope="module")
def scheduler():
    """A Dask scheduler on 127.0.0.1 with two single-threaded worker processes (each under a nanny,
    which starts a new worker when one dies): its client."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        yield client


def test_report_on_a_local_cluster_of_two_workers_equals_the_sequential_run(bench, capsys):
    """`fleetloc report mrclam --seeds 1,2 --cluster local:2` against the in-process run: every
    report.json and summary.json the same but for the wall times, the plots, TUM files and summary.md
    byte for byte; the ratio of the two wall times printed."""
    assert bench.identical, bench.differing
    assert bench.files > 20  # 6 reports' JSON, plots and TUM files and the summary: not an empty match
    with capsys.disabled():
        print(f"\nfleetloc {' '.join(REPORT)}: in-process {bench.in_process_s:.1f} s, --cluster local:2 "
              f"{bench.cluster_s:.1f} s: ratio {bench.ratio:.2f}; cores used {bench.in_process_cores:.2f} vs "
              f"{bench.cluster_cores:.2f} (a loaded 2-core machine)")


def test_a_worker_killed_mid_report_and_the_report_is_complete_and_the_same(bench, scheduler, tmp_path, capsys):
    """SIGKILL of the worker running a replay: the scheduler reschedules it (the nanny starts a new
    worker), the report completes with the in-process run's results, its summary printed as in-process
    and the batch's line (where, wall time, the tasks' time) on stderr."""
    killed: list[int] = []

    def kill_one_busy_worker() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            busy = [w for w, keys in scheduler.processing().items() if any("fleetloc-" in str(k) for k in keys)]
            if busy:
                time.sleep(1.0)  # into the replay, not at its start
                pid = scheduler.run(os.getpid, workers=busy[:1]).get(busy[0])
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.1)

    pids_before = set(scheduler.run(os.getpid).values())
    killer = threading.Thread(target=kill_one_busy_worker, daemon=True)
    killer.start()
    out = tmp_path / "report"
    capsys.readouterr()
    assert main([*REPORT, "--report", str(out), "--cluster", scheduler.scheduler.address]) == 0
    printed = capsys.readouterr()
    killer.join(timeout=5)
    assert killed and killed[0] in pids_before
    assert report_files(out) == report_files(Path(bench.out, "in-process"))
    assert (out / "summary.md").read_text() in printed.out
    assert re.search(r"fleetloc: 6 tasks on tcp://127\.0\.0\.1:\d+ \(2 workers\): [0-9.]+ s wall for [0-9.]+ s of "
                     r"task time", printed.err), printed.err[-2000:]
    scheduler.wait_for_workers(2, timeout=60)  # the nanny's new worker: the cluster is whole again
    assert killed[0] not in scheduler.run(os.getpid).values()


@pytest.mark.parametrize("value, message", [
    ("local:0", "local:N needs at least one worker, got 'local:0'"),
    ("local:two", "expected local:N or tcp://HOST:PORT, got 'local:two'"),
    ("tcp://127.0.0.1", "expected local:N or tcp://HOST:PORT, got 'tcp://127.0.0.1'"),
    ("127.0.0.1:8786", "expected local:N or tcp://HOST:PORT, got '127.0.0.1:8786'"),
    ("tcp://127.0.0.1:70000", "the port must be in 1..65535, got 'tcp://127.0.0.1:70000'"),
])
def test_bad_cluster_values_are_one_line_errors(value, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*REPORT, "--report", str(tmp_path / "r"), "--cluster", value])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1, err
    assert f"argument --cluster: {message}" in err
    assert not (tmp_path / "r").exists()


def test_cluster_is_refused_for_one_replay_source(tmp_path, capsys):
    assert main(["replay", "sample:mrclam6", "--cluster", "local:2", "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "--cluster local:2: only for a folder of logs (one task each), not this source, which is one replay" in err
    assert err.count("\n") == 1


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A folder of two fleetloc server logs: two `fleetloc demo` runs (a real server on loopback and a
    simulated team streaming to it), their log folders side by side, and a note that is not a log."""
    base = tmp_path_factory.mktemp("logs")
    folder = base / "fleet-logs"
    folder.mkdir()
    for name, seed in (("monday", "1"), ("tuesday", "2")):
        assert main(["demo", "--duration-s", "8", "--speed", "10", "--seed", seed, "--robots", "3",
                     "--report", str(base / name), "--no-progress"]) == 0
        (base / name / "log").rename(folder / name)
    (folder / "README.txt").write_text("not a log\n")
    return folder


def test_replay_a_folder_of_logs_in_process_and_on_a_scheduler(logs, scheduler, tmp_path, capsys):
    """`fleetloc replay FOLDER`: one report per log and the summary table (printed, summary.md and
    summary.json), the same on a tcp:// scheduler; a log folder alone is still one log."""
    capsys.readouterr()
    seq = tmp_path / "seq"
    assert main(["replay", str(logs), "--report", str(seq), "--no-progress"]) == 0
    printed = capsys.readouterr()
    summary = json.loads((seq / "summary.json").read_text())
    assert list(summary["logs"]) == ["monday", "tuesday"]
    for name, row in summary["logs"].items():
        assert row["robots"] == ["r0", "r1", "r2"] and row["observations"] > 100
        assert list(row["methods"]) == ["isam2", "batch", "ekf", "deadreckoning"]
        for m in row["methods"].values():
            assert 0 < m["ate_rmse_m"] < 1.0 and 0 < m["pairwise_rmse_m"] < 1.0 and m["wall_s"] > 0
        single = json.loads((seq / name / "report.json").read_text())
        assert single["methods"]["ekf"]["ate_rmse_m"] == row["methods"]["ekf"]["ate_rmse_m"]
    assert summary["logs"]["monday"]["methods"]["isam2"] != summary["logs"]["tuesday"]["methods"]["isam2"]
    table = (seq / "summary.md").read_text()
    assert "| [monday](monday/report.md) |" in table and "| [tuesday](tuesday/report.md) |" in table
    assert table in printed.out
    assert "1 entry not a log, not replayed: README.txt" in printed.err

    on = tmp_path / "cluster"
    assert main(["replay", str(logs), "--report", str(on), "--no-progress", "--cluster",
                 scheduler.scheduler.address]) == 0
    assert "2 tasks on tcp://127.0.0.1:" in capsys.readouterr().err
    timed = ("report.md", "report.html", "summary.md", "summary.html")  # the summary's replay [s] column too
    assert report_files(on, timed) == report_files(seq, timed)

    def untimed(table: str) -> list[str]:
        return [line.rsplit("|", 2)[0] for line in table.splitlines()]

    assert untimed((on / "summary.md").read_text()) == untimed(table)

    one = tmp_path / "one"
    assert main(["replay", str(logs / "monday"), "--report", str(one), "--no-progress"]) == 0
    assert not (one / "summary.json").exists()
    assert without_wall(json.loads((one / "report.json").read_text())) == without_wall(
        json.loads((seq / "monday" / "report.json").read_text()))


def test_a_folder_with_log_files_and_log_folders_is_refused(logs, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "inner").mkdir()
    for f in (logs / "monday").iterdir():
        (mixed / f.name).write_bytes(f.read_bytes())
        (mixed / "inner" / f.name).write_bytes(f.read_bytes())
    assert main(["replay", str(mixed), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{mixed}: holds log files and log folders (inner, ...)" in err and err.count("\n") == 1


def test_no_scheduler_at_the_address_is_one_line(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main([*REPORT, "--report", str(tmp_path / "r"), "--cluster", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert f"--cluster tcp://127.0.0.1:{port}: no Dask scheduler there (Connection refused)" in err


def test_report_faults_on_a_scheduler_equals_in_process(scheduler, tmp_path):
    """`fleetloc report faults --cluster`: its runs (clean and each fault) as tasks, the same files."""
    faults = ["report", "faults", "--mrclam", "none", "--tiers", "sample:tiers", "--faults", "dropout",
              "--modes", "relative", "--time-limit", "30", "--no-progress"]
    assert main([*faults, "--report", str(tmp_path / "seq")]) == 0
    assert main([*faults, "--report", str(tmp_path / "on"), "--cluster", scheduler.scheduler.address]) == 0
    seq = report_files(tmp_path / "seq")
    assert {"summary.json", "tiers-relative-clean/report.json", "tiers-relative-dropout/report.json"} <= set(seq)
    assert report_files(tmp_path / "on") == seq


def test_a_worker_running_other_fleetloc_code_refuses_its_task(tmp_path):
    """run_captured is what each worker runs: with a fingerprint other than its own code's (an older
    install, a checkout changed under the run) it refuses, before running anything, in one line."""
    from fleetloc.factors.errors import FleetlocError
    from fleetloc.tools.app.cluster import run_captured
    from fleetloc.tools.app.code_fingerprint import code_fingerprint

    ran = []
    assert run_captured(ran.append, (1,), {}, str(tmp_path), code_fingerprint()).value is None and ran == [1]
    with pytest.raises(FleetlocError, match="runs other fleetloc code than this command"):
        run_captured(ran.append, (2,), {}, str(tmp_path), "0" * 16)
    assert ran == [1]
