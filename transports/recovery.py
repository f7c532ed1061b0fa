"""A FusionCore made from a write-ahead log: at a server's start, and again when a step failed live.

`recover` reads the log's sessions (transports.sessions), chooses the one to continue or none
(`--session`), and rebuilds that session's core; `rebuild` replays one session through
estimator.containment, so a step that fails quarantines its suspects and the core is rebuilt
without them, the same way live and on every replay of the log.

Damage (transports.log_integrity) is checked on the first read of the log: a log that lost
acknowledged observations raises DamagedLogError unless `accept_damaged`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fleetloc.estimator.containment import MessageId, Quarantine, StepFailed, replay_contained
from fleetloc.estimator.fusion import FusionCore
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.transports.mcap_read import ReadStats
from fleetloc.transports.sessions import SESSION_GAP_S, Session, choose, read_sessions
from fleetloc.transports.wal import damage_policy, damage_summary, has_log, ignore_damage

log = logging.getLogger(__name__)

MakeCore = Callable[[Quarantine], FusionCore]


@dataclass
class Recovered:
    """What a server start made of its log.

    session: the number of the session the server runs (a new one or the continued one)
    continued: whether it continues a session of the log
    line: the one line that says so
    observations: observations replayed into the core
    refused: observation records the codec now refuses, skipped (see transports.sessions)
    quarantined: observations this recovery's replay quarantined (a step failed on them)"""

    core: FusionCore
    session: int
    continued: bool
    line: str
    observations: int = 0
    refused: int = 0
    quarantined: list[MessageId] = field(default_factory=list)


def rebuild(session: Session, make_core: MakeCore, quarantine: Quarantine,
            on_quarantine: Callable[[StepFailed, set[MessageId]], None] | None = None,
            ) -> tuple[FusionCore, int, int]:
    """(core, observations applied, records refused) of one session replayed with containment."""
    refused: list = []

    def events():
        refused.clear()
        return session.events(refused=refused, on_damage=ignore_damage)

    core, n = replay_contained(events, make_core, quarantine, on_quarantine=on_quarantine)
    return core, n, len(refused)


def recover(log_dir: str | Path, make_core: MakeCore, *, mode: str = "auto", gap_s: float = SESSION_GAP_S,
            accept_damaged: bool = False, now_ns: int, config: tuple[GraphConfig, bool] | None = None) -> Recovered:
    """The core a server starting on `log_dir` runs with (see the module docstring)."""
    sessions: list[Session] = []
    stats = ReadStats()
    if has_log(log_dir):
        sessions = read_sessions(log_dir, gap_s=gap_s, stats=stats, on_damage=damage_policy(log_dir, accept_damaged))
        if stats.damage:
            log.warning("%s", damage_summary(log_dir, stats))
    chosen, line = choose(sessions, mode, now_ns, gap_s, config)
    quarantine = Quarantine(dict(chosen.quarantined) if chosen is not None else {})
    if chosen is None:
        return Recovered(make_core(quarantine), sessions[-1].index + 1 if sessions else 1, False, line)
    quarantined: list[MessageId] = []
    core, n, refused = rebuild(chosen, make_core, quarantine,
                               on_quarantine=lambda failed, new: quarantined.extend(sorted(new)))
    if refused:
        line += f"; {refused:,} logged observation(s) now refused by the codec were skipped"
    if quarantined:
        line += f"; {len(quarantined)} quarantined (an estimator step failed on them)"
    return Recovered(core, chosen.index, True, line, n, refused, quarantined)
