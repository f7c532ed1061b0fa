"""`fleetloc bench failover` end to end at a small scale: router, primary, standby and publishers as
processes, SIGKILL to the primary mid-load; the JSON keys users' scripts read, nothing lost, the
standby's first estimates equal to the primary's."""

from __future__ import annotations

import json

from fleetloc.tools.bench_failover import KEYS
from fleetloc.tools.cli import main


def test_bench_failover_writes_the_documented_keys_and_the_standby_takes_over(tmp_path):
    out = tmp_path / "failover.json"
    rc = main(["bench", "failover", "--robots", "3", "--duration-s", "6", "--publishers", "1", "--json", str(out)])
    res = json.loads(out.read_text())
    assert set(KEYS) <= set(res)
    assert res["sent"] > 0 and res["lost"] == 0 and res["received"] == res["sent"]
    assert res["takeover_s"] is not None and 0 < res["takeover_s"] < 10  # the target (2 s) is the bench's, not CI's
    assert rc == (0 if res["takeover_s"] <= 2.0 else 1)
    assert res["robots_after_takeover"] == 3 and res["estimates_compared"] == 3
    assert res["estimates_equal"] is True and res["estimates_max_diff_m"] == 0.0 and res["max_jump_m"] == 0.0
