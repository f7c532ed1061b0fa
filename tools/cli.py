"""`fleetloc` command line: parse, wire, run (no algorithms here).

    fleetloc replay SOURCE [--mode relative|landmarks] [--methods isam2,batch,ekf,deadreckoning]
                           [--report DIR] [--inject-outliers F --seed N]
    fleetloc bench replay SOURCE --json OUT.json
    fleetloc bench batch [--datasets ...]

SOURCE is an MRCLAM dataset directory, `sample:mrclam6` (the embedded excerpt), a `sim:` team, a
.g2o file or a fleetloc server log (.mcap file or log directory).

Errors on bad input are one line `fleetloc: error: ...` with exit status 2 (argparse's own errors
too, see tools.commands.Parser); `-v` (before or after the command) adds the traceback and the
per-row warnings of the loaders.
"""

from __future__ import annotations

import argparse
import gzip
import json
import logging
import sys
import traceback
import zlib
from contextlib import contextmanager
from pathlib import Path

from fleetloc.factors.errors import FleetlocError
from fleetloc.tools.commands import (DATA_DEFAULT_HELP, MRCLAM_DS6, Parser, check_writable_dir, check_writable_file,
                                     command_description, data_default, fraction, non_negative_int,
                                     positive_float, positive_int)

EPILOG = """examples:
  fleetloc demo                                    # server + simulated team on loopback, then the report
  fleetloc serve & fleetloc simulate --robots 5 --speed 4 ; fleetloc replay fleetloc-log --report out/live
  fleetloc report dmls | homography | stereo | mrclam --report DIR
  fleetloc replay sample:mrclam6 --report out/sample
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --mode landmarks --report out/ds6-landmarks
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --inject-outliers 0.1 --seed 1 --report out/ds6-outliers
  fleetloc replay ../shared/data/posegraph_sesync/intel.g2o
  fleetloc replay "sim:robots=5,duration_s=120,seed=1" --methods isam2,isam2_known_starts,ekf  # exact noise model
  fleetloc replay "sim:robots=5,duration_s=120,seed=0,landmarks=4" --mode landmarks
  fleetloc bench replay ../shared/data/mrclam/MRCLAM_Dataset6 --json bench.json
"""

#: every kind of replay source, as the help and the errors name them
SOURCE_KINDS = ("an MRCLAM directory, sample:mrclam6, sim:[OPTIONS], a .g2o pose graph, or a fleetloc server "
                "log (.mcap file or log directory)")
#: errors of reading user files, reported as one line (the traceback with -v)
USER_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, EOFError)
NOISE_PARAMS_HELP = ("the MRCLAM calibration and noise parameters (NoiseParams JSON, as `python -m "
                     "fleetloc.tools.identify_mrclam_noise DATASET --out FILE.json` writes; default: the ones "
                     "identified on Dataset 6, datasets/noise/mrclam6.json, which another dataset's robots need not "
                     "share)")
#: skipped rows quoted in the one warning line per source
QUOTED_ISSUES = 3


def _progress(enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    def wrap(iterable, label: str, total: int):
        return tqdm(iterable, desc=f"{label:>13}", total=total, unit="obs", unit_scale=True, leave=False,
                    mininterval=0.5, file=sys.stderr)

    return wrap


def _methods(text: str) -> tuple[str, ...]:
    from fleetloc.estimator.replay import METHODS

    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    return names


def _graph_option(text: str) -> tuple[str, object]:
    """NAME=VALUE of one GraphConfig field, checked now: parse_override checks the name and the
    type, GraphConfig(NAME=VALUE) the range (both raise ValueError naming the field and the value)."""
    from fleetloc.estimator.graph_config import GraphConfig, parse_override

    try:
        name, value = parse_override(text)
        GraphConfig(**{name: value})
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return name, value


def _graph_overrides(pairs: list[tuple[str, object]] | None) -> dict[str, object]:
    return dict(pairs or ())


def _graph_config(graph: dict[str, object] | None):
    """The GraphConfig of the --graph overrides together (each was checked alone when parsed)."""
    from fleetloc.estimator.graph_config import GraphConfig

    if not graph:
        return None
    try:
        return GraphConfig(**graph)
    except ValueError as e:
        raise FleetlocError(f"--graph {' '.join(f'{k}={v}' for k, v in graph.items())}: {e}") from e


def _add_graph_option(parser: argparse.ArgumentParser) -> None:
    """--graph NAME=VALUE (repeatable), for every command that runs the graph methods."""
    parser.add_argument("--graph", type=_graph_option, action="append", metavar="NAME=VALUE",
                        help="change a GraphConfig field for the graph methods, e.g. gate_cross_covariance=false "
                             "or robust_k=2 (repeatable; VALUE is JSON or a plain string; default: none changed; "
                             "estimator/graph_config.py says what each field does and what it was measured to do)")


def _seeds(text: str) -> tuple[int, ...]:
    """A comma-separated list of distinct non-negative integer seeds."""
    try:
        seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: integers separated by commas, e.g. 1,2,3") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: one or more distinct integers >= 0, e.g. 1,2,3")
    return seeds


def _noise_params(text: str) -> str:
    """A NoiseParams JSON file (what `python -m fleetloc.tools.identify_mrclam_noise --out` writes),
    checked by reading it; the path."""
    from fleetloc.datasets.mrclam_noise import NoiseParams

    try:
        NoiseParams.load(text)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise argparse.ArgumentTypeError(f"{text}: not a readable NoiseParams JSON ({type(e).__name__}: "
                                         f"{_clip(_one_line(e))})") from None
    return text


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _clip(text: str, n: int = 150) -> str:
    return text if len(text) <= n else text[:n - 3] + "..."


def _verbose() -> bool:
    """-v was given (main sets the root logger to WARNING for it, to ERROR without)."""
    return logging.getLogger().isEnabledFor(logging.WARNING)


def warn_skipped(source: str, issues: list, what: str = "malformed row", hint: str = "-v lists all",
                 count: int | None = None, done: str = " skipped") -> None:
    """One warning line for a source's skipped rows: how many (`count`, default len(issues)), the
    first few (file:line: why) and where the rest are (`hint`; "listed above" with -v)."""
    n = len(issues) if count is None else count
    if not n:
        return
    quoted = "; ".join(_clip(_one_line(i)) for i in issues[:QUOTED_ISSUES]) + ("; ..." if n > QUOTED_ISSUES else "")
    print(f"fleetloc: warning: {source}: {n} {what}{'s' if n != 1 else ''}{done} ({quoted}); "
          f"{'listed above' if _verbose() else hint}", file=sys.stderr)


def _embedded_samples() -> list[str]:
    from importlib import resources

    base = resources.files("fleetloc.datasets") / "sample"
    return sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith(("_", ".")))


def _broken_gzip(folder: Path) -> Path | None:
    """The first .dat.gz file of `folder` that cannot be read to its end."""
    for f in sorted(folder.glob("*.dat.gz")):
        try:
            with gzip.open(f) as g:
                while g.read(1 << 20):
                    pass
        except (EOFError, OSError, zlib.error):
            return f
    return None


def _load_mrclam(source: str, mode: str, time_limit_s: float | None, noise_model: str, noise_params: str | None):
    """load_mrclam with its errors on unreadable input (a missing file, a truncated .gz, no rows) as
    FleetlocError naming the file; `noise_params` a NoiseParams JSON instead of DS6's."""
    from fleetloc.datasets.mrclam import load_mrclam
    from fleetloc.datasets.mrclam_noise import NoiseParams

    noise = None
    if noise_params:
        noise = NoiseParams.load(noise_params)
        noise = noise.correlated() if noise_model == "correlated" else noise
    try:
        return load_mrclam(source, mode, noise=noise, time_limit_s=time_limit_s, noise_model=noise_model)
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        bad = None if source.startswith("sample:") else _broken_gzip(Path(source))
        raise FleetlocError(f"{bad or source}: truncated or corrupt gzip file ({exc})") from exc
    except (OSError, ValueError) as exc:
        msg = _one_line(exc)
        raise FleetlocError(msg if source in msg else f"{source}: {msg}") from exc


def load_source(source: str, mode: str, time_limit_s: float | None = None, noise_model: str = "correlated",
                *, warn: bool = True, noise_params: str | None = None):
    """An MRCLAM directory, `sample:mrclam6` or a `sim:` team -> a replay source
    (estimator.replay.ReplaySource). Bad input is a FleetlocError naming it; with `warn`, the rows the
    loader skipped are one warning line on stderr (all of them, one a line, with -v). `noise_params`:
    an MRCLAM NoiseParams JSON file (default: DS6's, datasets/noise/mrclam6.json)."""
    from fleetloc.datasets.sim_source import is_sim_source, load_sim

    if is_sim_source(source):
        try:
            return load_sim(source, mode, time_limit_s)
        except ValueError as e:
            raise FleetlocError(str(e)) from None
    path = Path(source)
    if source.startswith("sample:"):
        name, samples = source[len("sample:"):], _embedded_samples()
        if name not in samples:
            what = f"{source}: no embedded sample {name!r}" if name else f"{source} names no sample"
            raise FleetlocError(f"{what}; embedded: {', '.join('sample:' + s for s in samples)}")
    elif not (path.is_dir() and any(path.glob("Barcodes.dat*"))):
        if _source_kind(source) in ("g2o", "log"):  # `fleetloc replay` takes these, before load_source
            raise FleetlocError(f"{source}: a {'.g2o pose graph' if source.endswith('.g2o') else 'server log'} is "
                                "not a source here; expected an MRCLAM directory, sample:mrclam6 or sim:[OPTIONS]")
        if path.is_dir():
            raise FleetlocError(f"{source}: not an MRCLAM dataset directory (no Barcodes.dat)")
        if not path.exists():
            raise FleetlocError(f"{source}: no such file or directory (or use sample:mrclam6, or sim: for a "
                                "simulated team)")
        raise FleetlocError(f"{source}: unsupported source type {path.suffix or '(none)'}; expected {SOURCE_KINDS}")
    data = _load_mrclam(source, mode, time_limit_s, noise_model, noise_params)
    if warn:
        warn_skipped(source, getattr(data, "stats", {}).get("malformed_rows", []))
    return data


def _source_kind(source: str) -> str:
    """"sim", "g2o", "log" or "mrclam" (load_source then tells a bad path)."""
    from fleetloc.datasets.sim_source import is_sim_source
    from fleetloc.transports.wal import has_log

    if is_sim_source(source):
        return "sim"
    if source.startswith("sample:"):
        return "mrclam"
    if source.endswith(".g2o"):
        return "g2o"
    if source.endswith(".mcap") or (Path(source).is_dir() and has_log(source)):
        return "log"
    return "mrclam"


#: replay options (flag, dest) a source kind would ignore, and why: given, they are refused
_NOT_FOR = {
    "g2o": ((("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--seed", "seed"), ("--noise", "noise"),
             ("--noise-params", "noise_params"), ("--eval-hz", "eval_hz"), ("--time-limit", "time_limit"),
             ("--graph", "graph"), ("--rerun", "rerun"), ("--rerun-serve", "rerun_serve")),
            "a .g2o pose graph is solved whole by batch and isam2 (estimator/g2o_replay.py), with its own "
            "information matrices; only --methods batch,isam2 and --report apply"),
    "log": ((("--mode", "mode"), ("--inject-outliers", "inject_outliers"), ("--seed", "seed"), ("--noise", "noise"),
             ("--noise-params", "noise_params"), ("--time-limit", "time_limit"), ("--graph", "graph")),
            "a server log is re-estimated whole, exactly as the server applied it, with the server's logged "
            "configuration"),
    "sim": ((("--noise", "noise"), ("--noise-params", "noise_params")),
            "a sim: team is replayed with its own, exact noise model"),
}
_WHAT = {"g2o": "a .g2o source", "log": "a server log", "sim": "a sim: source", "mrclam": "this source"}


def _given(args: argparse.Namespace, dest: str) -> bool:
    value = getattr(args, dest, None)
    return value is not None and value is not False


def _shown(value: object) -> str:
    if isinstance(value, list):  # --graph pairs
        return " ".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in value)
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    if isinstance(value, float):
        return f"{value:g}"
    return "" if value is True else str(value)


def _refuse_ignored(args: argparse.Namespace, kind: str) -> None:
    """Options this kind of source would silently ignore are an error naming them."""
    flags, why = _NOT_FOR.get(kind, ((), ""))
    for flag, dest in flags:
        if _given(args, dest):
            shown = _shown(getattr(args, dest))
            raise FleetlocError(f"{flag}{' ' + shown if shown else ''}: not for {_WHAT[kind]}: {why}")
    if args.methods is not None:
        if kind == "g2o":
            other = [m for m in args.methods if m not in ("batch", "isam2")]
            if other:
                raise FleetlocError(f"--methods {','.join(args.methods)}: a .g2o pose graph runs only batch and "
                                    f"isam2, not {', '.join(other)}")
        if kind == "log" and "isam2_known_starts" in args.methods:
            raise FleetlocError(f"--methods {','.join(args.methods)}: isam2_known_starts is not for a server log "
                                "(its isam2 is the server's own run, given the reference robot's start)")
    if kind in ("mrclam", "sim") and args.seed is not None and args.inject_outliers is None:
        tip = f" (the simulated team's seed is sim:seed={args.seed})" if kind == "sim" else ""
        raise FleetlocError(f"--seed {args.seed}: seeds only --inject-outliers, which is not given{tip}")


def _check_outputs(args: argparse.Namespace) -> None:
    """Outputs that cannot be written are an error now, before any method runs."""
    if getattr(args, "report", None):
        check_writable_dir("--report", args.report)
    if getattr(args, "rerun", None):
        check_writable_file("--rerun", args.rerun)


def cmd_replay(args: argparse.Namespace) -> int:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    kind = _source_kind(args.source)
    _refuse_ignored(args, kind)
    _check_outputs(args)
    if kind == "g2o":
        return _replay_g2o(args)
    methods = args.methods or DEFAULT_METHODS
    eval_hz = 1.0 if args.eval_hz is None else args.eval_hz
    if kind == "log":
        return _replay_log(args, methods, eval_hz)
    run_replay(args.source, args.mode or "relative", methods, args.report, noise=args.noise or "correlated",
               eval_hz=eval_hz, outliers=args.inject_outliers or 0.0, seed=args.seed or 0,
               time_limit_s=args.time_limit, progress=not args.no_progress, rerun=args.rerun,
               rerun_serve=args.rerun_serve, graph=_graph_overrides(args.graph), noise_params=args.noise_params)
    return 0


def _replay_log(args: argparse.Namespace, methods: tuple[str, ...], eval_hz: float) -> int:
    from fleetloc.tools.replay_log import report_log
    from fleetloc.transports.mcap_read import ReadStats, read_log
    from fleetloc.transports.wal import has_log

    if has_log(args.source):  # a killed writer's torn last record: the rest is replayed, say so
        stats = ReadStats()
        for _ in read_log(args.source, strict=False, stats=stats):
            pass
        warn_skipped(args.source, [f"{Path(p).name}: last record cut at byte {offset} (a killed writer)"
                                   for p, offset in stats.torn], what="torn file tail", hint="the rest is replayed")
    report_log(args.source, args.report, methods=methods, eval_hz=eval_hz, progress=_progress(not args.no_progress))
    if args.rerun or args.rerun_serve:
        from fleetloc.transports.rerun_log import render_log
        from fleetloc.transports.rerun_sink import RerunSink

        sink = RerunSink(args.rerun, serve=args.rerun_serve)
        drawn = render_log(args.source, sink)
        sink.close()
        print(f"rerun: {drawn} -> {args.rerun or sink.viewer_url}", file=sys.stderr)
    return 0


def run_replay(source: str, mode: str, methods: tuple[str, ...], report_dir: str | None, *, noise: str = "correlated",
               eval_hz: float = 1.0, outliers: float = 0.0, seed: int = 0, time_limit_s: float | None = None,
               progress: bool = True, rerun: str | None = None, rerun_serve: bool = False,
               graph: dict[str, object] | None = None, warn: bool = True,
               noise_params: str | None = None) -> dict[str, dict]:
    """Load, (optionally) inject outliers, replay every method, print the table, write the report.
    `graph`: GraphConfig fields to change for isam2 / batch / isam2_known_starts (the defaults else).
    `warn`: print the one-line warning about the rows the loader skipped. `noise_params`: an MRCLAM
    NoiseParams JSON file instead of DS6's (datasets/noise/mrclam6.json).

    Returns the metrics per method (what report.json holds per method, without timing)."""
    from fleetloc.datasets.outliers import inject_outliers
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    config = _graph_config(graph)
    data = load_source(source, mode, time_limit_s, noise, warn=warn, noise_params=noise_params)
    n_injected = 0
    if outliers:
        landmarks = sorted(data.landmarks) if mode == "landmarks" else []
        data.observations, n_injected = inject_outliers(data.observations, outliers, seed,
                                                        sorted(data.initial_poses), landmarks)
    noise = getattr(data, "noise_model", noise)  # a simulated team's is its own, exact one
    if noise_params:
        noise = f"{noise} ({noise_params})"
    print(f"{data.source}: mode {mode}, noise {noise}, {data.duration_s:.0f} s, {len(data.observations)} observations"
          + (f", {n_injected} outliers injected (seed {seed})" if outliers else ""), file=sys.stderr)
    results = replay(data, ReplayOptions(methods=methods, eval_hz=eval_hz, graph=config, progress=_progress(progress)))
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    metrics = {r.name: evaluate(r.trajectories, data.truth, eval_stamps_ns=stamps) for r in results}
    _print_table(results, metrics, data.duration_s)
    if metrics and all(m.get("ate_rmse_m") is None for m in metrics.values()):
        print(f"fleetloc: warning: nothing could be scored: {len(stamps)} evaluation stamp(s) in "
              f"{data.duration_s:.1f} s at --eval-hz {eval_hz:g} (a longer --time-limit or a higher --eval-hz "
              "gives more)", file=sys.stderr)
    if rerun or rerun_serve:
        from fleetloc.transports.rerun_sink import RerunSink

        sink = RerunSink(rerun, serve=rerun_serve)
        for robot, traj in data.truth.items():
            sink.log_trajectory(robot, traj, source="truth")
        for res in results:
            for robot, traj in res.trajectories.items():
                sink.log_trajectory(robot, traj, source=res.name)
        sink.close()
    if report_dir:
        from fleetloc.transports.report import write_report

        graph_given = data.reference_robot or "none (the landmarks' frame is the reference)"
        extra = {"start_poses_given": {"isam2": graph_given, "batch": graph_given, "isam2_known_starts": "all robots",
                                       "ekf": "all robots", "ekf_body": "all robots", "deadreckoning": "all robots"},
                 "dataset_stats": getattr(data, "stats", {}), "eval_hz": eval_hz, "noise_model": noise,
                 "outliers": {"fraction": outliers, "seed": seed, "injected": n_injected},
                 "graph_overrides": dict(graph or {})}
        write_report(report_dir, data.source, mode, data.duration_s, results, data.truth, metrics, extra)
        print(f"report written to {report_dir}/report.md", file=sys.stderr)
    return metrics


def cmd_report_mrclam(args: argparse.Namespace) -> int:
    from fleetloc.transports.summary import outlier_runs, write_summary

    source = args.source or data_default(MRCLAM_DS6)
    check_writable_dir("--report", args.report)
    seeds = args.seeds or (args.seed,)
    graph = _graph_overrides(args.graph)
    _graph_config(graph)
    runs: dict[str, dict] = {}
    for mode in ("relative", "landmarks"):
        # (run label, folder, outlier fraction, seed)
        plan = [("clean", "clean", 0.0, seeds[0])]
        plan += [(label, folder, args.inject_outliers, s) for s, label, folder in outlier_runs(seeds)]
        for label, folder, fraction_, seed in plan:
            runs[f"{mode}/{label}"] = run_replay(
                source, mode, args.methods, f"{args.report}/{mode}-{folder}", noise=args.noise,
                outliers=fraction_, seed=seed, time_limit_s=args.time_limit, progress=not args.no_progress,
                graph=graph, warn=not runs, noise_params=args.noise_params)  # the same files: skipped rows said once
    noise = f"{args.noise} ({args.noise_params})" if args.noise_params else args.noise
    write_summary(args.report, source, noise, args.inject_outliers, seeds, runs, graph_overrides=graph)
    print(Path(args.report, "summary.md").read_text())
    return 0


def _print_table(results, metrics, duration_s: float) -> None:
    print(f"{'method':<20}{'ATE [m]':>9}{'head [deg]':>11}{'pair [m]':>10}{'NEES':>8}{'cover':>7}{'wall [s]':>10}{'x RT':>8}")
    for r in results:
        m = metrics[r.name]

        def f(v, d=3):
            return "-" if v is None else f"{v:.{d}f}"

        print(f"{r.name:<20}{f(m['ate_rmse_m']):>9}{f(m['heading_rmse_deg'], 2):>11}{f(m['pairwise_rmse_m']):>10}"
              f"{f(m['nees'], 2):>8}{f(m['coverage'], 2):>7}{r.wall_s:>10.2f}{duration_s / max(r.wall_s, 1e-9):>8.0f}")


@contextmanager
def _g2o_issues():
    """Collect the issues datasets.g2o logs (its first MAX_LOGGED per file) without printing them
    unless -v."""
    logger = logging.getLogger("fleetloc.datasets.g2o")
    issues: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.msg == "g2o: %s" and record.args:
                issues.append(str(record.args[0]))

    handler, level, propagate = Collect(logging.WARNING), logger.level, logger.propagate
    logger.addHandler(handler)
    if not logger.isEnabledFor(logging.WARNING):  # no -v: collect, do not print
        logger.setLevel(logging.WARNING)
        logger.propagate = False
    try:
        yield issues
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate


def _replay_g2o(args: argparse.Namespace) -> int:
    from fleetloc.datasets.g2o import MAX_LOGGED
    from fleetloc.estimator.g2o_replay import replay_g2o

    path = Path(args.source)
    if not path.is_file():
        raise FleetlocError(f"{args.source}: {'is a directory, not a .g2o file' if path.is_dir() else 'no such file'}")
    methods = tuple(m for m in (args.methods or ("isam2", "batch")) if m in ("batch", "isam2"))
    with _g2o_issues() as issues:
        try:
            out = replay_g2o(args.source, methods=methods)
        except (OSError, UnicodeError, ValueError) as exc:
            msg = _one_line(exc)
            raise FleetlocError(msg if args.source in msg else f"{args.source}: {msg}") from exc
        except (RuntimeError, IndexError) as exc:  # gtsam on a degenerate graph, e.g. one not connected
            raise FleetlocError(f"{args.source}: the solver failed on this pose graph ({type(exc).__name__}: "
                                f"{_clip(_one_line(exc))}); is every pose connected to the first? (-v: traceback)") from exc
    n = out.get("n_issues", len(issues))
    warn_skipped(args.source, [i.replace(args.source, path.name, 1) for i in issues], what="issue", count=n,
                 done=", malformed lines skipped", hint="-v lists all" if n <= MAX_LOGGED else f"-v lists the first {MAX_LOGGED}")
    print(json.dumps(out, indent=2, default=str))
    if args.report:
        Path(args.report, "report.json").write_text(json.dumps(out, indent=2, default=str))
        Path(args.report, "report.md").write_text(_g2o_markdown(out))
        print(f"report written to {args.report}/report.md (and report.json)", file=sys.stderr)
    return 0


def _g2o_markdown(out: dict) -> str:
    """report.md of a .g2o replay: the graph, then each method's final error and time."""
    def g(v, spec=".6g"):
        return "-" if v is None else format(v, spec)

    lines = [f"# fleetloc replay: {out['source']}", "",
             f"{'3D' if out['is3d'] else '2D'} pose graph: {out['n_poses']} poses, {out['n_edges']} edges, "
             f"initial estimate from {out['init_kind']}; {out['n_issues']} issue(s) in the file (malformed lines "
             "skipped; `fleetloc -v replay` lists them).", "",
             "Errors are GTSAM's `graph.error` of the whole graph (0.5 * sum of squared whitened residuals); "
             f"initial error {g(out['initial_error'])}.", "",
             "| method | final error | wall [s] | iterations / updates |", "|---|---:|---:|---:|"]
    for name in ("batch", "isam2"):
        if name in out:
            m = out[name]
            steps = m.get("iterations", m.get("updates"))
            lines.append(f"| {name} | {g(m['final_error'])} | {g(m['wall_s'], '.2f')} | {g(steps, 'd')} |")
    return "\n".join(lines) + "\n"


def cmd_bench_replay(args: argparse.Namespace) -> int:
    from fleetloc.tools.bench_replay import run_bench

    if args.json:
        check_writable_file("--json", args.json)
    out = run_bench(args.source, args.mode, repeats=args.repeats, eval_hz=args.eval_hz)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from fleetloc.factors.codec import KINDS, json_schema

    if not args.kind:
        print("\n".join(KINDS))
        return 0
    if args.kind not in KINDS:
        raise FleetlocError(f"unknown kind {args.kind!r}; known: {', '.join(KINDS)}")
    print(json.dumps(json_schema(args.kind), indent=2))
    return 0


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"fleetloc {version('fleetloc')}"
    except PackageNotFoundError:
        return "fleetloc (version unknown: not installed)"


def _leaf_parsers(parser: argparse.ArgumentParser):
    """Every parser that runs a command (the ones without subcommands of their own)."""
    groups = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not groups:
        yield parser
        return
    for group in groups:
        for sub in dict.fromkeys(group.choices.values()):
            yield from _leaf_parsers(sub)


def _finish_commands(parser: argparse.ArgumentParser) -> None:
    """On every command: -v/--verbose after the command too; descriptions whose `python -m
    fleetloc.tools.X` usage lines read as the command was typed (`fleetloc X`)."""
    for leaf in _leaf_parsers(parser):
        if "-v" not in leaf._option_string_actions:
            leaf.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                              help="warnings about skipped rows etc. one a line, and the traceback of an error")
        leaf.description = command_description(leaf.description, leaf.prog)


def build_parser() -> argparse.ArgumentParser:
    from fleetloc.estimator.replay import DEFAULT_METHODS

    p = Parser(prog="fleetloc", description=(
        "fleetloc fuses what robots observe of themselves and each other (odometry, ranges, bearings, "
        "relative poses, landmarks) into one shared GTSAM pose graph solved incrementally with iSAM2, and "
        "compares it with the classic baselines on the same data."),
               formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument("-v", "--verbose", action="store_true",
                   help="warnings about skipped rows etc. one a line, and the traceback of an error "
                        "(also accepted after the command)")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("replay", help="re-estimate a dataset offline with every method and compare",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    r.add_argument("source", help="MRCLAM directory, sample:mrclam6, a .g2o pose graph, a fleetloc server log "
                                  "(.mcap file or log directory: re-estimated exactly as the server applied it), "
                                  "or a simulated team with an exact noise model: sim: or sim:NAME=VALUE,... with "
                                  "robots (default 5), duration_s (120), seed (0), landmarks (4, --mode landmarks "
                                  "only), e.g. sim:robots=5,duration_s=120,seed=0 (datasets/sim_source.py)")
    r.add_argument("--mode", choices=("relative", "landmarks"), default=None,
                   help="relative: odometry + robot-robot measurements only; the graph methods are given the "
                        "reference robot's start (MRCLAM: robot1, sim: r0), the baselines every start; "
                        "landmarks: also the landmark measurements and the surveyed landmarks, no start pose "
                        "given to the graph (default relative; not for a .g2o file or a server log, which is "
                        "replayed with its own reference robot)")
    r.add_argument("--methods", type=_methods, default=None,
                   help=f"comma-separated, default {','.join(DEFAULT_METHODS)}; also isam2_known_starts "
                        "(isam2 handed every true start pose, like the baselines: an ablation) and ekf_body "
                        "(the classic body-frame EKF; ekf is the world-frame, invariant one); a .g2o file: "
                        "batch and/or isam2")
    r.add_argument("--report", metavar="DIR", help="write report.json, report.md, PNG plots and TUM files here "
                                                   "(a .g2o file: report.json and report.md); created if missing")
    r.add_argument("--inject-outliers", type=fraction, default=None, metavar="FRACTION",
                   help="replace this fraction (0..1) of inter-robot/landmark measurements by misassociations "
                        "(default 0: none)")
    r.add_argument("--seed", type=non_negative_int, default=None,
                   help="seed of the outlier injection (default 0; only with --inject-outliers; a sim: team's "
                        "own seed is sim:seed=N)")
    r.add_argument("--noise", choices=("correlated", "white"), default=None,
                   help="MRCLAM noise model for every method, from --noise-params: 'white' = per-sample robust "
                        "sigmas; 'correlated' (default) = inflated for the identified time correlation of the "
                        "errors, which makes the covariances consistent (a sim: team has its own, exact one)")
    r.add_argument("--noise-params", type=_noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    r.add_argument("--eval-hz", type=positive_float, default=None,
                   help="evaluation (and iSAM2 update) rate in Hz (default 1)")
    r.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="use only the first S seconds (default: all)")
    r.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    _add_graph_option(r)
    r.add_argument("--rerun", metavar="FILE.rrd", help="write a rerun recording: trajectories, truth (and for a server "
                                                       "log: covariance ellipses, measurement lines, frames)")
    r.add_argument("--rerun-serve", action="store_true",
                   help="serve the rerun web viewer with the same recording and print its URL (default: off)")
    r.set_defaults(func=cmd_replay)

    rp = sub.add_parser("report", help="accuracy comparison reports (each reproduces a set of claimed numbers)")
    rsub = rp.add_subparsers(dest="report_kind", required=True)
    rm = rsub.add_parser("mrclam", help="both MRCLAM modes, clean and with misassociations: every method, "
                                        "ratios to the EKF, outlier growth (DIR/summary.md, DIR/summary.json)")
    rm.add_argument("source", nargs="?", default=None,
                    help=f"MRCLAM directory or sample:mrclam6 (default {MRCLAM_DS6}, {DATA_DEFAULT_HELP})")
    rm.add_argument("--report", metavar="DIR", default="out/report-mrclam",
                    help="output folder (default %(default)s; one subfolder per mode and run)")
    report_methods = DEFAULT_METHODS + ("isam2_known_starts", "ekf_body")
    rm.add_argument("--methods", type=_methods, default=report_methods,
                    help=f"comma-separated (default: {', '.join(report_methods)}); ratios are to ekf, the "
                         "world-frame EKF, and ekf_body is the classic body-frame one")
    rm.add_argument("--noise", choices=("correlated", "white"), default="correlated",
                    help="noise model, as for replay (default %(default)s)")
    rm.add_argument("--noise-params", type=_noise_params, default=None, metavar="FILE.json", help=NOISE_PARAMS_HELP)
    rm.add_argument("--inject-outliers", type=fraction, default=0.1, metavar="FRACTION",
                    help="fraction (0..1) of inter-robot/landmark measurements misassociated in the outlier runs "
                         "(default %(default)s)")
    seeding = rm.add_mutually_exclusive_group()
    seeding.add_argument("--seed", type=non_negative_int, default=1, help="seed of the outlier run (default 1)")
    seeding.add_argument("--seeds", type=_seeds, default=None, metavar="N,N,...",
                         help="outlier runs at each of these seeds (replaces --seed): the summary shows the ATE "
                              "growth at each and the worst")
    rm.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                    help="use only the first S seconds (default: all)")
    rm.add_argument("--no-progress", action="store_true", help="no progress bars (default: shown on stderr)")
    _add_graph_option(rm)
    rm.set_defaults(func=cmd_report_mrclam)
    from fleetloc.tools import report_dmls, report_homography, report_stereo

    report_dmls.register(rsub)
    report_homography.register(rsub)
    report_stereo.register(rsub)

    from fleetloc.tools import demo, serve, simulate

    from fleetloc.tools import eval_detector, make_certs, secure_router, train_detector

    serve.register(sub)
    simulate.register(sub)
    demo.register(sub)
    secure_router.register(sub)
    make_certs.register(sub)
    train_detector.register(sub)
    eval_detector.register(sub)
    sc = sub.add_parser("schema", help="print the JSON Schema of an observation kind (what robots publish)")
    sc.add_argument("kind", nargs="?", help="kind (default: list the kinds)")
    sc.set_defaults(func=cmd_schema)

    b = sub.add_parser("bench", help="speed benchmarks (side by side with a baseline, reported as ratios)")
    bsub = b.add_subparsers(dest="bench", required=True)
    br = bsub.add_parser("replay", help="isam2 replay speed: real-time factor and overhead vs a raw gtsam loop",
                         description="isam2 replay speed of SOURCE: fleetloc's replay against the same iSAM2 calls "
                                     "in a plain gtsam loop (tools/bench_replay.py says how); prints the JSON")
    br.add_argument("source", help="MRCLAM directory, sample:mrclam6 or a sim: team (as for replay)")
    br.add_argument("--mode", choices=("relative", "landmarks"), default="landmarks",
                    help="as for replay (default %(default)s)")
    br.add_argument("--json", metavar="OUT.json", help="also write the results here")
    br.add_argument("--repeats", type=positive_int, default=3,
                    help="timed runs of each side, alternating; the minimum is kept (default %(default)s)")
    br.add_argument("--eval-hz", type=positive_float, default=1.0,
                    help="evaluation (and iSAM2 update) rate in Hz (default %(default)s)")
    br.set_defaults(func=cmd_bench_replay)
    from fleetloc.tools import bench_batch, bench_graph, bench_load

    bench_load.register(bsub)
    bench_graph.register(bsub)
    bench_batch.register(bsub)
    _finish_commands(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logging.basicConfig(format="%(levelname)s %(message)s")
    logging.getLogger().setLevel(logging.WARNING if verbose else logging.ERROR)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("fleetloc: interrupted", file=sys.stderr)
        return 130
    except (FleetlocError, *USER_ERRORS) as exc:
        if verbose:
            traceback.print_exc()
        print(f"fleetloc: error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
