"""Bad input to the `fleetloc` CLI is one line on stderr naming the option (or field, or file) and the
value, exit status 2, no traceback; skipped rows are one warning line; options a source would ignore
are refused. In-process (main([...])), on the embedded sample, tiny sim: teams and tmp_path files."""

from __future__ import annotations

import gzip
import json
import re
import shutil
from pathlib import Path

import pytest

from fleetloc.factors.base import diag
from fleetloc.factors.odometry import Odometry
from fleetloc.tools.cli import EPILOG, build_parser, main
from fleetloc.tools.sources import load_source
from fleetloc.transports.mcap_log import McapLog

SAMPLE = Path(__file__).resolve().parents[2] / "datasets" / "sample" / "mrclam6"


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `fleetloc ARGV`, argparse's exits included."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_line_error(argv: list[str], capsys, *words: str) -> str:
    rc, _, err = run(argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (argv, rc, err)
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert "error:" in lines[0], err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------ numbers, parsed by argparse
@pytest.mark.parametrize("argv, words", [
    (["replay", "sample:mrclam6", "--inject-outliers", "1.5"], ("--inject-outliers", "'1.5'", "[0, 1]")),
    (["replay", "sample:mrclam6", "--inject-outliers", "-0.1"], ("--inject-outliers", "'-0.1'")),
    (["replay", "sample:mrclam6", "--inject-outliers", "nan"], ("--inject-outliers", "'nan'", "finite")),
    (["replay", "sample:mrclam6", "--eval-hz", "0"], ("--eval-hz", "'0'", "> 0")),
    (["replay", "sample:mrclam6", "--time-limit", "-5"], ("--time-limit", "'-5'")),
    (["replay", "sample:mrclam6", "--inject-outliers", "0.1", "--seed", "-1"], ("--seed", "'-1'", ">= 0")),
    (["demo", "--meas-hz", "0"], ("--meas-hz", "'0'")),
    (["demo", "--robots", "1"], ("--robots", "'1'", ">= 2")),
    (["simulate", "--odom-hz", "0"], ("--odom-hz", "'0'")),
    (["simulate", "--robots", "1"], ("--robots", "'1'")),
    (["bench", "replay", "sample:mrclam6", "--repeats", "0"], ("--repeats", "'0'")),
    (["bench", "load", "--publishers", "0"], ("--publishers", "'0'")),
    (["bench", "graph", "--modes", "default,fast"], ("--modes", "fast")),
    (["bench", "batch", "--tol", "0"], ("--tol", "'0'")),
    (["report", "mrclam", "sample:mrclam6", "--seeds", "1,1"], ("--seeds", "distinct")),
])
def test_bad_numbers_are_one_line_argparse_errors(argv, words, capsys):
    one_line_error(argv, capsys, *words)


def test_report_mrclam_refuses_a_bad_fraction_before_running_anything(tmp_path, capsys):
    out = tmp_path / "rep"
    one_line_error(["report", "mrclam", "sample:mrclam6", "--report", str(out), "--inject-outliers", "1.5"], capsys,
                   "--inject-outliers", "1.5")
    assert not out.exists()


@pytest.mark.parametrize("override, words", [
    ("robust_k=-1", ("robust_k=", "-1")),
    ("gate_chi2=-1", ("gate_chi2=", "-1")),
    ("lag_s=-1", ("lag_s=", "-1")),
    ("robust=bogus", ("robust", "bogus")),
    ("keyframe_s=0", ("keyframe_s=", "0")),
    ("relinearize_skip=0", ("relinearize_skip=0",)),
    ("reference_sigma=[0,0,0]", ("reference_sigma=",)),
])
def test_bad_graph_values_are_refused_when_parsed(override, words, capsys):
    """Each --graph override is checked by GraphConfig itself while the command line is parsed."""
    line = one_line_error(["replay", "sample:mrclam6", "--graph", override], capsys, "--graph", *words)
    assert line.startswith("fleetloc replay: error: argument --graph:")


def test_graph_overrides_are_checked_together_not_each_against_the_defaults(capsys):
    """lag_s=1.5 needs keyframe_s < 0.75: refused alone (default keyframe_s 1 s), accepted with
    keyframe_s=0.5 given after it (each override checked alone against the defaults refused it)."""
    one_line_error(["replay", "sample:mrclam6", "--graph", "lag_s=1.5"], capsys, "--graph", "lag_s=1.5",
                   "keyframe_s")
    args = build_parser().parse_args(["replay", "sample:mrclam6", "--graph", "lag_s=1.5", "--graph", "keyframe_s=0.5"])
    assert dict(args.graph) == {"lag_s": 1.5, "keyframe_s": 0.5}


# ------------------------------------------------------------------------------ sources
@pytest.mark.parametrize("argv, words", [
    (["replay", "sample:mrclam7"], ("sample:mrclam7", "sample:mrclam6")),
    (["replay", "sample:"], ("sample:", "sample:mrclam6")),
    (["simulate", "--source", "sample:mrclam7"], ("sample:mrclam7", "sample:mrclam6")),
    (["replay", "sim:duration_s=10,duration_s=20"], ("duration_s=20", "twice")),
    (["replay", "sim:seed=-1"], ("seed=-1", ">= 0")),
])
def test_bad_source_names_are_one_line(argv, words, capsys):
    one_line_error(argv, capsys, *words)


def test_missing_and_broken_files_are_one_line(tmp_path, capsys):
    one_line_error(["replay", str(tmp_path / "nonexistent.g2o")], capsys, "nonexistent.g2o", "no such file")
    (tmp_path / "empty.g2o").write_text("")
    one_line_error(["replay", str(tmp_path / "empty.g2o")], capsys, "empty.g2o", "no usable vertices")
    (tmp_path / "garbage.g2o").write_text("garbage here\nmore 1 2 3\n")
    one_line_error(["replay", str(tmp_path / "garbage.g2o")], capsys, "garbage.g2o:1", "unsupported tag")
    (tmp_path / "notes.txt").write_text("hi")
    one_line_error(["replay", str(tmp_path / "notes.txt")], capsys, ".txt", "sim:", ".g2o", ".mcap")
    missing = tmp_path / "missing"
    shutil.copytree(SAMPLE, missing)
    (missing / "Robot3_Odometry.dat.gz").unlink()
    one_line_error(["replay", str(missing)], capsys, "Robot3_Odometry.dat")
    only = tmp_path / "only_barcodes"
    only.mkdir()
    shutil.copy(SAMPLE / "Barcodes.dat.gz", only)
    one_line_error(["replay", str(only)], capsys, "Landmark_Groundtruth.dat")


def test_a_truncated_gzip_file_is_never_a_traceback(tmp_path, capsys):
    """A .dat.gz cut short: either its rows up to the cut are kept with one warning line naming the
    file, or the replay stops with one error line naming it; never an EOFError traceback."""
    data = tmp_path / "trunc"
    shutil.copytree(SAMPLE, data)
    f = data / "Robot2_Odometry.dat.gz"
    f.write_bytes(f.read_bytes()[:20000])
    rc, _, err = run(["replay", str(data), "--methods", "ekf", "--time-limit", "5", "--no-progress"], capsys)
    assert "Traceback" not in err and "EOFError" not in err
    named = [line for line in err.splitlines() if "Robot2_Odometry.dat.gz" in line]
    assert rc in (0, 2) and len(named) == 1, err
    assert named[0].startswith("fleetloc: warning:" if rc == 0 else "fleetloc: error:"), err


@pytest.mark.parametrize("option", ["--report", "--rerun"])
def test_unwritable_outputs_are_refused_before_anything_runs(option, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    target = blocker / ("out" if option == "--report" else "x.rrd")
    rc, out, err = run(["replay", "sim:robots=2,duration_s=5", "--methods", "ekf", "--no-progress",
                        option, str(target)], capsys)
    assert rc == 2 and out == "", (out, err)  # no table: nothing ran
    lines = err.splitlines()
    assert len(lines) == 1 and option in lines[0] and str(target) in lines[0] and "Traceback" not in err, err


def test_verbose_after_the_command_adds_the_traceback(capsys):
    rc, _, err = run(["replay", "sample:mrclam7", "-v"], capsys)
    assert rc == 2 and "Traceback" in err and err.rstrip().splitlines()[-1].startswith("fleetloc: error:")


# ------------------------------------------------------------------------------ skipped rows: one warning line
def _corrupt_copy(tmp_path: Path) -> Path:
    """The sample with 3 bad rows: a non-number (odometry line 10), one column (measurement line 8),
    a short truth line (line 7)."""
    data = tmp_path / "corrupt"
    shutil.copytree(SAMPLE, data)
    for stem, line_no, edit in (("Robot2_Odometry", 10, lambda t: t[0] + " 0.0x6 " + t[2]),
                                ("Robot2_Measurement", 8, lambda t: t[0]),
                                ("Robot3_Groundtruth", 7, lambda t: " ".join(t[:2]))):
        gz = data / f"{stem}.dat.gz"
        lines = gzip.decompress(gz.read_bytes()).decode().splitlines()
        lines[line_no - 1] = edit(lines[line_no - 1].split())
        gz.unlink()
        (data / f"{stem}.dat").write_text("\n".join(lines) + "\n")
    return data


def test_malformed_rows_are_one_warning_line_and_all_with_verbose(tmp_path, capsys, caplog):
    data = _corrupt_copy(tmp_path)
    argv = ["replay", str(data), "--methods", "ekf", "--time-limit", "5", "--no-progress"]
    rc, _, err = run(argv, capsys)
    assert not [r for r in caplog.records if "malformed row skipped" in r.getMessage()]  # not one a line
    warnings = [line for line in err.splitlines() if line.startswith("fleetloc: warning:")]
    assert rc == 0 and len(warnings) == 1, err
    w = warnings[0]
    assert w.startswith("fleetloc: warning:") and "3 malformed rows skipped" in w and "-v lists all" in w
    assert "Robot2_Odometry.dat:10:" in w and "0.0x6" in w and "Robot2_Measurement.dat:8:" in w
    rc, _, err = run([*argv, "-v"], capsys)  # -v after the command: every row, one a line
    rows = [r.getMessage() for r in caplog.records if "malformed row skipped" in r.getMessage()]
    assert rc == 0 and len(rows) == 3 and "Robot3_Groundtruth.dat:7:" in rows[2], rows
    assert "listed above" in err


def test_load_source_warns_only_when_asked(tmp_path, capsys):
    data = _corrupt_copy(tmp_path)
    load_source(str(data), "relative", 5.0, warn=False)
    assert "malformed" not in capsys.readouterr().err
    load_source(str(data), "relative", 5.0)
    assert "3 malformed rows skipped" in capsys.readouterr().err


def _small_g2o(path: Path, extra: list[str]) -> Path:
    info = "1 0 0 1 0 1"
    lines = [f"VERTEX_SE2 {k} {k} 0 0" for k in range(6)]
    lines += [f"EDGE_SE2 {k} {k + 1} 1 0 0 {info}" for k in range(5)] + [f"EDGE_SE2 0 5 5 0 0 {info}"]
    path.write_text("\n".join(lines + extra) + "\n")
    return path


def test_g2o_issues_are_one_warning_line_and_the_report_has_markdown(tmp_path, capsys):
    g2o = _small_g2o(tmp_path / "bad.g2o", ["EDGE_SE2 1 2 abc 0 0 1 0 0 1 0 1", "EDGE_SE2 5 99999 1 0 0 1 0 0 1 0 1"])
    rc, out, err = run(["replay", str(g2o), "--report", str(tmp_path / "rep")], capsys)
    assert rc == 0 and json.loads(out)["n_issues"] == 2
    warnings = [line for line in err.splitlines() if line.startswith("fleetloc: warning:")]
    assert len(warnings) == 1 and "bad.g2o:13:" in warnings[0] and "'abc'" in warnings[0], err
    assert "pose 99999 has no VERTEX line" in warnings[0]  # an edge to an undeclared pose is noted
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| batch |" in md and "| isam2 |" in md and "2 issue(s)" in md
    assert "report.md" in err


# ------------------------------------------------------------------------------ options a source ignores
@pytest.mark.parametrize("extra, words", [
    (["--methods", "ekf"], ("--methods ekf", "batch and isam2")),
    (["--mode", "landmarks"], ("--mode landmarks", ".g2o")),
    (["--inject-outliers", "0.1"], ("--inject-outliers 0.1",)),
    (["--graph", "robust_k=2"], ("--graph robust_k=2",)),
    (["--time-limit", "10"], ("--time-limit 10",)),
])
def test_g2o_refuses_the_options_it_would_ignore(extra, words, tmp_path, capsys):
    one_line_error(["replay", str(_small_g2o(tmp_path / "ok.g2o", [])), *extra], capsys, *words)


@pytest.mark.parametrize("extra, words", [
    (["--mode", "landmarks"], ("--mode landmarks", "server log")),
    (["--inject-outliers", "0.5"], ("--inject-outliers 0.5", "server log")),
    (["--time-limit", "10"], ("--time-limit 10", "server log")),
    (["--methods", "isam2_known_starts,ekf_body"], ("isam2_known_starts", "server log")),
])
def test_a_server_log_refuses_the_options_it_would_ignore(extra, words, tmp_path, capsys):
    one_line_error(["replay", str(tmp_path / "run.mcap"), *extra], capsys, *words)


@pytest.mark.parametrize("extra, words", [
    (["--noise", "white"], ("--noise white", "exact")),
    (["--seed", "5"], ("--seed 5", "sim:seed=5")),
])
def test_sim_refuses_the_options_it_would_ignore(extra, words, capsys):
    one_line_error(["replay", "sim:robots=2,duration_s=5", *extra], capsys, *words)


def test_a_torn_log_tail_is_one_warning_line(tmp_path, capsys):
    log = McapLog(tmp_path / "w", "f")
    for i in range(20):
        t = 100_000_000 * (i + 1)
        log.write_observation(Odometry(robot="r1", stamp_ns=t, seq=i, boot_id="b", start_ns=t - 100_000_000,
                                       delta_xyt=(0.1, 0.0, 0.0), delta_cov_3x3=diag(0.01, 0.01, 0.01)))
    full = log.path.read_bytes()
    log.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full[:-7])
    rc, _, err = run(["replay", str(cut), "--no-progress"], capsys)
    warnings = [line for line in err.splitlines() if line.startswith("fleetloc: warning:")]
    assert rc == 0 and len(warnings) == 1 and "torn" in warnings[0] and "cut.mcap: last record cut" in warnings[0], err


# ------------------------------------------------------------------------------ help and version
def test_the_sim_examples_of_the_help_work_as_written():
    """Every `sim:` example of `replay --help` (source help and epilog) loads in the mode it is shown
    with (relative unless the example says --mode landmarks)."""
    r = build_parser()._subparsers._group_actions[0].choices["replay"]
    texts = [EPILOG, r._option_string_actions["--mode"].help, *(a.help or "" for a in r._actions)]
    examples = {(m.group(1), m.group(2) or "relative")
                for t in texts for m in re.finditer(r'"?(sim:(?:\w+=[\d.]+,?)*)"?(?:\s+--mode\s+(\w+))?', t)}
    assert ("sim:robots=5,duration_s=120,seed=0,landmarks=4", "landmarks") in examples
    assert len(examples) >= 3, examples
    for source, mode in examples:  # the same team, 5 s of it: the options are what is checked
        short = re.sub(r"duration_s=[\d.]+", "duration_s=5", source)
        short = short if "duration_s" in short else short.rstrip(",") + (",duration_s=5" if short != "sim:" else "duration_s=5")
        load_source(short, mode)  # raises if the example does not work


def test_version_and_help_texts(capsys):
    rc, out, _ = run(["--version"], capsys)
    assert rc == 0 and re.match(r"fleetloc \d", out)
    rc, out, _ = run(["bench", "batch", "--help"], capsys)
    assert rc == 0 and "usage: fleetloc bench batch [-h] [--datasets" in out and "--tol" in out
    rc, out, _ = run(["make-certs", "--help"], capsys)
    assert rc == 0 and "fleetloc make-certs --out" in out and "python -m" not in out
    rc, out, _ = run(["report", "mrclam", "--help"], capsys)
    assert rc == 0 and "('isam2'" not in out and "FLEETLOC_DATA" in out
    rc, out, _ = run(["simulate", "--help"], capsys)
    assert rc == 0 and "default client" in " ".join(out.split()) and "tcp/127.0.0.1:7447" in out
    for argv in (["replay", "--help"], ["simulate", "--help"], ["demo", "--help"], ["bench", "replay", "--help"],
                 ["bench", "load", "--help"], ["bench", "graph", "--help"], ["report", "mrclam", "--help"]):
        parser = build_parser()
        for name in argv[:-1]:
            parser = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[name]
        bare = [a.option_strings for a in parser._actions if not a.help and a.option_strings]
        assert not bare, (argv, bare)


def test_noise_params_file_is_used_and_a_bad_one_refused(tmp_path, capsys):
    """--noise-params FILE.json replaces DS6's identified parameters (item: every dataset got DS6's):
    ten times the odometry sigmas change the EKF's NEES; the report says which file was used."""
    d = json.loads((SAMPLE.parents[1] / "noise" / "mrclam6.json").read_text())
    for k in ("sigma_v", "sigma_vy", "sigma_w"):
        d["odometry"][k] *= 10
    wide = tmp_path / "wide.json"
    wide.write_text(json.dumps(d))
    nees = {}
    for label, extra in (("ds6", []), ("wide", ["--noise-params", str(wide)])):
        rep = tmp_path / label
        rc, _, err = run(["replay", "sample:mrclam6", "--methods", "ekf", "--time-limit", "20", "--no-progress",
                          "--report", str(rep), *extra], capsys)
        assert rc == 0, err
        report = json.loads((rep / "report.json").read_text())
        nees[label] = report["methods"]["ekf"]["nees"]
    assert str(wide) in report["extra"]["noise_model"]
    assert nees["wide"] < nees["ds6"] / 2
    (tmp_path / "bad.json").write_text('{"x": 1}')
    one_line_error(["replay", "sample:mrclam6", "--noise-params", str(tmp_path / "bad.json")], capsys,
                   "--noise-params", "bad.json")
    one_line_error(["replay", "sim:duration_s=5", "--noise-params", str(wide)], capsys, "--noise-params", "sim:")
    # each source kind takes its own kind of noise JSON, and says which the other is for
    tiers_json = str(SAMPLE.parents[1] / "noise" / "tiers.json")
    one_line_error(["replay", "sample:mrclam6", "--noise-params", tiers_json], capsys,
                   "--noise-params", "tiers.json", "not an MRCLAM NoiseParams JSON", ".pyfg")
    one_line_error(["replay", str(tmp_path / "x.pyfg"), "--noise-params", str(wide)], capsys,
                   "--noise-params", "wide.json", "not a TIERS noise JSON", "MRCLAM source")
    one_line_error(["replay", str(tmp_path / "x.pyfg")], capsys, "x.pyfg", "no such PyFactorGraph file")


def test_python_m_entry_points_give_the_same_one_line_errors(capsys):
    """`python -m fleetloc.tools.X` (commands.standalone) runs commands as `fleetloc` does: a bad input
    is one line and exit status 2, no traceback; -v brings the traceback back."""
    from fleetloc.tools import eval_detector

    assert eval_detector.main(["--model", "/nonexistent/model.onnx"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["fleetloc: error: --model /nonexistent/model.onnx: no such file"], err
    assert eval_detector.main(["-v", "--model", "/nonexistent/model.onnx"]) == 2
    assert "Traceback" in capsys.readouterr().err
    from fleetloc.tools import identify_mrclam_noise, identify_tiers_noise

    for tool, path, said in ((identify_mrclam_noise, "/nonexistent", "MRCLAM directory not found: /nonexistent"),
                             (identify_tiers_noise, "/nonexistent.pyfg", "/nonexistent.pyfg: no such PyFactorGraph file")):
        assert tool.main([path]) == 2
        err = capsys.readouterr().err
        assert err.strip().splitlines() == [f"fleetloc: error: {said}"], err


def test_a_windowed_batch_is_said_to_be_one(capsys):
    """With --graph lag_s, batch re-solves the smoother's window only: the table's row is not the
    whole run's MAP, and a warning line says so (its coverage is the window's)."""
    rc, _, err = run(["replay", "sim:robots=3,duration_s=20", "--methods", "isam2,batch", "--graph", "lag_s=5",
                      "--no-progress"], capsys)
    assert rc == 0 and "batch re-solved only the window: bounded mode (lag_s=5)" in err, err
    rc, _, err = run(["replay", "sim:robots=3,duration_s=20", "--methods", "isam2,batch", "--no-progress"], capsys)
    assert rc == 0 and "window" not in err, err


def test_a_reader_that_closes_the_pipe_early_gets_no_traceback():
    """`fleetloc schema --table | head -1`: the reader is gone before fleetloc writes; the command ends
    with the shell's SIGPIPE status (141) and nothing on stderr."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "fleetloc.tools.cli", "schema", "--table"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # before the interpreter has even imported fleetloc: every write meets a closed pipe
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141, err
    assert err == ""
