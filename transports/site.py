"""Reading a whole site: every fleet's estimates with one Zenoh query (docs/site.md).

A site runs one `fleetloc serve` per fleet, each the only server of its key prefix fleetloc/<fleet>,
their sessions joined through Zenoh routers (a mesh of two or more). Every server's snapshot
queryable (fleetloc/<fleet>/estimate/**) answers the selector fleetloc/*/estimate/all, wherever
on the mesh the one asking is connected: Zenoh routes the query to each queryable and the replies
back. No registry of the fleets: the queryables are the list.
"""

from __future__ import annotations

import json

import zenoh

from fleetloc.estimator.types import RobotEstimate
from fleetloc.transports.zenoh_keys import ROOT

#: every fleet's snapshot of all its robots
ALL_FLEETS = f"{ROOT}/*/estimate/all"


def site_estimates(session: zenoh.Session, selector: str = ALL_FLEETS,
                   timeout_s: float = 2.0) -> dict[str, dict[str, RobotEstimate]]:
    """fleet -> robot -> its latest estimate, from every server that answers `selector` (default all
    fleets, all robots) within `timeout_s` [s]. Every matching queryable is asked (QueryTarget.ALL)
    and no reply is merged into another (ConsolidationMode.NONE): each fleet's reply is its own."""
    out: dict[str, dict[str, RobotEstimate]] = {}
    for reply in session.get(selector, target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
        if reply.ok is None:
            continue
        d = json.loads(reply.ok.payload.to_bytes())
        fleet = out.setdefault(d["fleet"], {})
        for e in d["estimates"]:
            est = RobotEstimate.from_dict(e)
            fleet[est.robot] = est
    return out
