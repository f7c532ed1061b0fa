"""Sessions of a write-ahead log: which server runs belong to one estimate, and how a log becomes a core.

A session is one shared graph: from a server that started fresh up to the next that did. A server
restarted on its log either continues the last session (a crash and restart: the robots are still
out there and resend what was not acknowledged, and the graph must go on where it was) or opens a
new one (the fleet was restarted: the same robot names, new boots, their start poses again; merged
into the previous session's graph they would make iSAM2 fail and a replay of the log garbage). It
writes its choice as a record on SESSION_TOPIC before its config record, and says it in one line.

`--session auto` (the default) continues when the log was last written at most `session_gap_s`
ago (wall time, so a dataset streamed with old stamps decides the same way) and opens a new session
otherwise. Logs written before session records existed are split by the same rule at each config
record (each marks a server start).

Replaying a log of several sessions reproduces each (transports.log_source.load_log(session=N)), and
recovery rebuilds the chosen session only. Both go through estimator.containment, so an
observation that fails an estimator step is quarantined the same way live, on recovery and on
replay; an observation record the codec now refuses (logged by an older server with looser checks,
e.g. a covariance beyond factors.bounds) is skipped and counted as refused, not applied.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from fleetloc.estimator.containment import Quarantine
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import Observation
from fleetloc.factors.errors import FleetlocError
from fleetloc.transports.mcap_read import LogRecord, ReadStats, is_observation_record, read_log
from fleetloc.transports.config_record import config_of
from fleetloc.transports.control_records import QUARANTINE, SESSION
from fleetloc.transports.wal import CONFIG_TOPIC, events_of

log = logging.getLogger(__name__)

SESSION_TOPIC = SESSION.topic
QUARANTINE_TOPIC = QUARANTINE.topic
#: `--session auto`: a log last written longer ago than this [s] gets a new session
SESSION_GAP_S = 60.0
SESSION_MODES = ("auto", "continue", "new")


@dataclass
class Session:
    """One session of a log: its number (1, 2, ...), config, the span of its records, what it holds.

    first/last: indices of its first and last record in read_log's sequence (stable: a log only
    grows at its end); first_log_ns/last_log_ns: their MCAP log times (wall clock) [ns]."""

    source: str
    index: int
    config: tuple[GraphConfig, bool] | None = None
    first: int = 0
    last: int = -1
    first_log_ns: int = 0
    last_log_ns: int = 0
    observations: int = 0
    runs: int = 1  # server runs in it (1 + the restarts that continued it)
    started: str = "new"  # "new" (a session record), or "gap" (an older log split by the gap rule)
    #: observations a server quarantined in it (QUARANTINE_TOPIC records) -> why: a replay starts
    #: with them quarantined, so it equals live even where the failure would not recur
    quarantined: dict[tuple[str, str, int], str] = field(default_factory=dict)

    def records(self, stats: ReadStats | None = None, on_damage: Callable | None = None) -> Iterator[LogRecord]:
        """The session's records, read again from the log."""
        for i, rec in enumerate(read_log(self.source, stats=stats, **_damage_kw(on_damage))):
            if i > self.last:
                return
            if i >= self.first:
                yield rec

    def events(self, stats: ReadStats | None = None, on_damage: Callable | None = None,
               refused: list | None = None) -> Iterator[Observation | int]:
        """The session's apply sequence (wal.events_of: observations, and step watermarks as ints);
        observation records the codec refuses are appended to `refused` as (record, reason) and skipped."""
        return events_of(self.records(stats, on_damage), [] if refused is None else refused)


def _damage_kw(on_damage: Callable | None) -> dict:
    return {} if on_damage is None else {"on_damage": on_damage}


def read_sessions(source: str | Path, *, gap_s: float = SESSION_GAP_S, stats: ReadStats | None = None,
                  on_damage: Callable | None = None) -> list[Session]:
    """The sessions of a log in order (an empty log: none). See the module docstring for the rules."""
    sessions: list[Session] = []
    decided = False  # the next config record belongs to a server run that wrote its session record
    last_ns = None
    for i, rec in enumerate(read_log(source, stats=stats, **_damage_kw(on_damage))):
        cur = sessions[-1] if sessions else None
        if rec.topic == SESSION_TOPIC:
            decided = True
            if SESSION.read(rec.data)["mode"] == "new" or cur is None:
                cur = _open(sessions, source, i, rec, "new")
            else:
                cur.runs += 1
        elif rec.topic == CONFIG_TOPIC:
            config = config_of(rec.data)  # every one checked: a record this code cannot read is refused
            if not decided:  # a log from before session records: the gap rule at each server start
                if cur is None or (last_ns is not None and rec.log_time_ns - last_ns > gap_s * 1e9):
                    cur = _open(sessions, source, i, rec, "gap" if cur is not None else "new")
                else:
                    cur.runs += 1
            decided = False
            if cur.config is None:
                cur.config = config
        elif cur is None:
            cur = _open(sessions, source, i, rec, "new")
        if rec.topic == QUARANTINE_TOPIC:
            q = QUARANTINE.read(rec.data)
            for robot, boot_id, seq in q["observations"]:
                cur.quarantined[(robot, boot_id, int(seq))] = Quarantine.reason(q["why"])
        if is_observation_record(rec):
            cur.observations += 1
        cur.last, cur.last_log_ns = i, rec.log_time_ns
        last_ns = rec.log_time_ns
    return sessions


def _open(sessions: list[Session], source, i: int, rec: LogRecord, started: str) -> Session:
    s = Session(str(source), len(sessions) + 1, first=i, last=i, first_log_ns=rec.log_time_ns,
                last_log_ns=rec.log_time_ns, started=started)
    sessions.append(s)
    return s


def choose(sessions: list[Session], mode: str, now_ns: int, gap_s: float = SESSION_GAP_S,
           config: tuple[GraphConfig, bool] | None = None) -> tuple[Session | None, str]:
    """(the session to continue or None for a new one, the one line that says so) for a server
    starting with `--session mode` on a log whose sessions are `sessions`, with the estimator
    configuration `config` ((graph config, auto_reference), as its config record will say).

    A session is continued only with the configuration it began with (a replay of the log uses that
    one, so a continued session with other options would no longer replay to what was live): with
    other options `auto` opens a new session and `continue` is refused (FleetlocError)."""
    if mode not in SESSION_MODES:
        raise FleetlocError(f"--session {mode!r}: must be one of {', '.join(SESSION_MODES)}")
    last = sessions[-1] if sessions else None
    if last is None:
        return None, "session 1 (a new log)"
    age_s = max(0.0, (now_ns - last.last_log_ns) / 1e9)
    changed = changed_options(last.config, config)
    if mode == "continue" and changed:
        raise FleetlocError(f"--session continue: session {last.index} of the log began with other estimator "
                            f"options ({changed}); start with those, or with --session new")
    if mode == "continue" or (mode == "auto" and age_s <= gap_s and not changed):
        return last, (f"continuing session {last.index} ({last.observations:,} observations; the log was last "
                      f"written {_ago(age_s)} ago)")
    why = ("--session new" if mode == "new" else f"the estimator options differ from session {last.index}'s "
           f"({changed})" if changed else f"the log was last written {_ago(age_s)} ago, more than {gap_s:g} s")
    kept = f"session {last.index}" if last.index == 1 else f"sessions 1-{last.index}"
    return None, f"new session {last.index + 1} ({why}; {kept} stay in the log for replay)"


def changed_options(logged: tuple[GraphConfig, bool] | None, config: tuple[GraphConfig, bool] | None) -> str:
    """The options that differ between a session's logged configuration and `config` ("" if none or
    either is unknown), as `name logged -> new`, at most three named."""
    if logged is None or config is None:
        return ""
    diffs = [f"{f.name} {getattr(logged[0], f.name)!r} -> {getattr(config[0], f.name)!r}"
             for f in dataclasses.fields(GraphConfig) if getattr(logged[0], f.name) != getattr(config[0], f.name)]
    if logged[1] != config[1]:
        diffs.append(f"auto_reference {logged[1]} -> {config[1]}")
    return ", ".join(diffs[:3]) + (f" and {len(diffs) - 3} more" if len(diffs) > 3 else "")


def _ago(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"
