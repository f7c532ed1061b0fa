"""Zenoh key expressions of a fleet (docs/architecture.md §4), built and parsed in one place.

    fleetloc/<fleet>/<robot>/obs/<kind>   robots put observations (RELIABLE, congestion control BLOCK)
    fleetloc/<fleet>/<robot>/estimate     the server puts the robot's estimate
    fleetloc/<fleet>/<robot>/ack          the server puts {"boot_id", "seq"}: logged up to here
    fleetloc/<fleet>/<robot>/rejected     the server puts why an observation was refused
    fleetloc/<fleet>/<robot>/alive        the robot's liveliness token
    fleetloc/<fleet>/<robot>/truth        simulators put ground truth (logged, never fused)
    fleetloc/<fleet>/<robot>/rpc/<name>   a robot's request/response service (e.g. the DMLS handshake)
    fleetloc/<fleet>/estimate/**          the server's snapshot queryable
    fleetloc/<fleet>/server/alive         the server's liveliness token (clients resend on its return)
    fleetloc/<fleet>/server/primary/<rank>  a replicated server's token while it is the primary
    fleetloc/<fleet>/server/standby/<zid>   a replicated server's token while it is a standby
    fleetloc/<fleet>/server/stream/<rank>   the primary's log stream (transports.log_stream)
    fleetloc/<fleet>/server/history/<rank>  its queryable: the stream's records from ?from=N on
"""

from __future__ import annotations

from dataclasses import dataclass

from fleetloc.factors.base import check_id
from fleetloc.factors.errors import ValidationError

ROOT = "fleetloc"
#: robot ids the server itself uses in its keys: robots may not take them
RESERVED_IDS = frozenset({"server", "estimate"})


def check_robot_id(field: str, value: object) -> None:
    """A robot id: an id (factors.base.check_id) that is not one the server uses in its keys
    (RESERVED_IDS); ValidationError naming `field` and the value otherwise."""
    check_id(field, value)
    if value in RESERVED_IDS:
        raise ValidationError(field, value, f"reserved by the server ({', '.join(sorted(RESERVED_IDS))})")


@dataclass(frozen=True)
class FleetKeys:
    """Key expressions of one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        check_id("fleet", self.fleet)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    def obs(self, robot: str, kind: str) -> str:
        return f"{self.prefix}/{robot}/obs/{kind}"

    @property
    def all_obs(self) -> str:
        return f"{self.prefix}/*/obs/*"

    def estimate(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/estimate"

    @property
    def all_estimates(self) -> str:
        return f"{self.prefix}/*/estimate"

    @property
    def snapshot(self) -> str:
        return f"{self.prefix}/estimate/**"

    def snapshot_of(self, robot: str | None = None) -> str:
        return f"{self.prefix}/estimate/{robot or 'all'}"

    def ack(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/ack"

    def rejected(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/rejected"

    def alive(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/alive"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/*/alive"

    def rpc(self, robot: str, name: str) -> str:
        return f"{self.prefix}/{robot}/rpc/{name}"

    def truth(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/truth"

    @property
    def all_truth(self) -> str:
        return f"{self.prefix}/*/truth"

    @property
    def server_alive(self) -> str:
        return f"{self.prefix}/server/alive"

    def primary(self, rank: str = "*") -> str:
        return f"{self.prefix}/server/primary/{rank}"

    def standby(self, zid: str = "*") -> str:
        return f"{self.prefix}/server/standby/{zid}"

    def server_stream(self, rank: str) -> str:
        return f"{self.prefix}/server/stream/{rank}"

    def server_history(self, rank: str) -> str:
        return f"{self.prefix}/server/history/{rank}"

    def robot_of(self, key: str) -> str | None:
        """The <robot> chunk of a fleet key, or None if the key is not one of this fleet's."""
        parts = str(key).split("/")
        if len(parts) < 3 or parts[0] != ROOT or parts[1] != self.fleet:
            return None
        return parts[2]

    def kind_of(self, key: str) -> str | None:
        """The <kind> chunk of an observation key, or None."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[3] == "obs":
            return parts[4]
        return None
