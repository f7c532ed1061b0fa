"""Replay sources by name: an MRCLAM directory, `sample:NAME`, a TIERS `.pyfg` file, a `sim:` team
(load_source), and how a source name is classified (source_kind: also a .g2o file or a server log);
bad input is one FleetlocError naming it, and the rows a loader skipped are one warning line
(warn_skipped)."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from fleetloc.factors.errors import FleetlocError, clip, one_line

#: every kind of replay source, as the help and the errors name them
SOURCE_KINDS = ("an MRCLAM directory, sample:mrclam6, a TIERS .pyfg file, sample:tiers, sim:[OPTIONS], a rosbag2 "
                "folder, a .g2o pose graph, or a fleetloc server log (.mcap file or log directory)")
#: skipped rows quoted in the one warning line per source
QUOTED_ISSUES = 3


def verbose() -> bool:
    """-v was given (main sets the root logger to WARNING for it, to ERROR without)."""
    return logging.getLogger().isEnabledFor(logging.WARNING)


def warn_skipped(source: str, issues: list, what: str = "malformed row", hint: str = "-v lists all",
                 count: int | None = None, done: str = " skipped") -> None:
    """One warning line for a source's skipped rows: how many (`count`, default len(issues)), the
    first few (file:line: why) and where the rest are (`hint`; "listed above" with -v)."""
    n = len(issues) if count is None else count
    if not n:
        return
    quoted = "; ".join(clip(one_line(i)) for i in issues[:QUOTED_ISSUES]) + ("; ..." if n > QUOTED_ISSUES else "")
    print(f"fleetloc: warning: {source}: {n} {what}{'s' if n != 1 else ''}{done} ({quoted}); "
          f"{'listed above' if verbose() else hint}", file=sys.stderr)


def _embedded_samples() -> list[str]:
    from importlib import resources

    base = resources.files("fleetloc.datasets") / "sample"
    return sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith(("_", ".")))


def _noise_json(noise_params: str | None, noise_model: str, load, what: str, other: str):
    """The noise model in the --noise-params file (`load`: its loader, `what` its kind), inflated for
    time correlation with noise_model "correlated"; None without a file. A file that does not load
    is a FleetlocError saying which kind of source `other` is for."""
    if not noise_params:
        return None
    try:
        noise = load(noise_params)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise FleetlocError(f"--noise-params {noise_params}: not {what} ({type(exc).__name__}: "
                            f"{clip(one_line(exc))}); {other}") from None
    return noise.correlated() if noise_model == "correlated" else noise


def _named(source: str, load):
    """load() with its errors on unreadable input (a missing file, no rows) as FleetlocError naming
    the source."""
    try:
        return load()
    except (OSError, ValueError) as exc:
        msg = one_line(exc)
        named = source in msg or str(Path(source).resolve()) in msg  # (a loader may name the resolved path)
        raise FleetlocError(msg if named else f"{source}: {msg}") from exc


def _embedded_pyfg(name: str) -> Path | None:
    """The .pyfg file of embedded sample `name` (datasets/sample/NAME/*.pyfg: a TIERS excerpt), or None."""
    from importlib import resources

    base = resources.files("fleetloc.datasets") / "sample" / name
    found = sorted(str(p) for p in base.iterdir() if p.name.endswith(".pyfg")) if name and base.is_dir() else []
    return Path(found[0]) if found else None


def _load_mrclam(source: str, mode: str, time_limit_s: float | None, noise_model: str, noise_params: str | None):
    """load_mrclam, errors naming the file (a damaged .gz is not one: datasets.mrclam keeps its rows
    up to the damage and reports the line); `noise_params` a NoiseParams JSON instead of the default (mrclam_noise.default_for)."""
    from fleetloc.datasets.mrclam import load_mrclam
    from fleetloc.datasets.mrclam_noise import NoiseParams

    noise = _noise_json(noise_params, noise_model, NoiseParams.load, "an MRCLAM NoiseParams JSON",
                        "a TIERS noise JSON is for a .pyfg source")
    return _named(source, lambda: load_mrclam(source, mode, noise=noise, time_limit_s=time_limit_s,
                                              noise_model=noise_model))


def _load_tiers(source: str, mode: str, time_limit_s: float | None, noise_model: str, noise_params: str | None):
    """load_tiers, errors naming the file (or `sample:tiers`, the embedded excerpt); `noise_params` a
    TIERS noise JSON (tools/identify_tiers_noise.py --out) instead of datasets/noise/tiers.json."""
    from fleetloc.datasets.tiers import load_tiers
    from fleetloc.datasets.tiers_noise import TiersNoise

    noise = _noise_json(noise_params, noise_model, lambda p: TiersNoise.from_dict(json.loads(Path(p).read_text())),
                        "a TIERS noise JSON",
                        "an MRCLAM NoiseParams JSON is for an MRCLAM source")
    embedded = _embedded_pyfg(source[len("sample:"):]) if source.startswith("sample:") else None
    data = _named(source, lambda: load_tiers(embedded or source, mode, noise=noise, time_limit_s=time_limit_s,
                                             noise_model=noise_model))
    if embedded is not None:
        data.source = source  # the report names the sample, not where the package happens to be
    return data


def _load_rosbag2(source: str, time_limit_s: float | None, ros2_map: str | None, warn: bool):
    """load_rosbag2 through the --ros2-map topic map (default the fleetloc convention), errors naming
    the bag or the map; with `warn`, its rejected messages are one warning line, and with -v the
    topics it did not read one more."""
    from fleetloc.datasets.ros2_topic_map import load_topic_map
    from fleetloc.datasets.rosbag2 import load_rosbag2

    try:
        tmap = load_topic_map(ros2_map) if ros2_map else None
    except (OSError, ValueError) as exc:
        raise FleetlocError(f"--ros2-map {one_line(exc)}") from None
    data = _named(source, lambda: load_rosbag2(source, tmap, time_limit_s))
    stats = data.stats
    if warn:
        warn_skipped(source, stats["rejected_examples"], what="message", count=sum(stats["rejected"].values()),
                     done=" rejected")
        unread = {**{t: "not in the map" for t in stats["unmapped_topics"]},
                  **{t: f"type {m} undefined" for t, m in stats["undefined_types"].items()}}
        if unread and verbose():
            print(f"fleetloc: warning: {source}: {len(unread)} topics not read ("
                  + "; ".join(f"{t}: {why}" for t, why in sorted(unread.items())) + ")", file=sys.stderr)
    return data


def load_source(source: str, mode: str, time_limit_s: float | None = None, noise_model: str = "correlated",
                *, warn: bool = True, noise_params: str | None = None, ros2_map: str | None = None):
    """An MRCLAM directory, `sample:mrclam6`, a TIERS .pyfg file, a `sim:` team or a rosbag2 folder
    -> a replay source (estimator.replay.ReplaySource). Bad input is a FleetlocError naming it; with
    `warn`, the rows the loader skipped are one warning line on stderr (all of them, one a line, with
    -v). `noise_params`: an MRCLAM NoiseParams JSON file, or for a .pyfg file a TIERS noise JSON
    (default: the dataset's own identified model, else the nominal one: mrclam_noise.default_for,
    tiers_noise.default_for). `ros2_map`: a bag's
    topic map (datasets.ros2_topic_map; default the fleetloc convention); a bag carries its own
    sigmas and has no modes (the replay command refuses --mode and the noise options for it)."""
    from fleetloc.datasets.sim_source import is_sim_source, load_sim

    if source_kind(source) == "rosbag2":
        return _load_rosbag2(source, time_limit_s, ros2_map, warn)
    if is_sim_source(source):
        try:
            return load_sim(source, mode, time_limit_s)
        except ValueError as e:
            raise FleetlocError(str(e)) from None
    path = Path(source)
    if source_kind(source) == "tiers":
        data = _load_tiers(source, mode, time_limit_s, noise_model, noise_params)
        if warn:
            warn_skipped(source, data.stats.get("malformed_rows", []))
            for line in data.stats.get("warnings", []):
                print(f"fleetloc: warning: {line}", file=sys.stderr)
        return data
    if source.startswith("sample:"):
        name, samples = source[len("sample:"):], _embedded_samples()
        if name not in samples:
            what = f"{source}: no embedded sample {name!r}" if name else f"{source} names no sample"
            raise FleetlocError(f"{what}; embedded: {', '.join('sample:' + s for s in samples)}")
    elif not (path.is_dir() and any(path.glob("Barcodes.dat*"))):
        if source_kind(source) in ("g2o", "log"):  # `fleetloc replay` takes these, before load_source
            raise FleetlocError(f"{source}: a {'.g2o pose graph' if source.endswith('.g2o') else 'server log'} is "
                                "not a source here; expected an MRCLAM directory, sample:mrclam6, a TIERS .pyfg file "
                                "or sim:[OPTIONS]")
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


def source_kind(source: str) -> str:
    """"sim", "g2o", "tiers", "rosbag2", "logs" (a folder of server logs: tools.replay_logs), "log" or
    "mrclam" (load_source then tells a bad path)."""
    from fleetloc.datasets.rosbag2 import is_rosbag2
    from fleetloc.datasets.sim_source import is_sim_source
    from fleetloc.tools.replay_logs import logs_in
    from fleetloc.transports.wal import has_log

    if is_sim_source(source):
        return "sim"
    if is_rosbag2(source):  # before the log: an MCAP bag folder holds .mcap files too
        return "rosbag2"
    if source.startswith("sample:"):
        return "tiers" if _embedded_pyfg(source[len("sample:"):]) is not None else "mrclam"
    if source.endswith(".g2o"):
        return "g2o"
    if source.endswith(".pyfg"):
        return "tiers"
    if Path(source).is_dir() and logs_in(source):  # before the log: a folder holding logs and log files is refused
        return "logs"
    if source.endswith(".mcap") or (Path(source).is_dir() and has_log(source)):
        return "log"
    return "mrclam"
