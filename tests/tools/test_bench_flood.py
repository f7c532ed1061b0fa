"""`fleetloc bench flood` end to end at a small scale: the documented JSON keys, nothing of the normal
robots lost beside a flooder, the flooder refused (retryable) and the server's memory bounded. The
latency ratio is the bench's verdict (`holds`, the exit code), not asserted here: timings on a shared
machine are not a test."""

from __future__ import annotations

import json

from fleetloc.tools.bench_flood import KEYS, flood_payload
from fleetloc.tools.cli import main
from fleetloc.factors import codec


def test_bench_flood_writes_the_documented_keys_and_the_flooder_is_refused(tmp_path):
    out = tmp_path / "flood.json"
    code = main(["bench", "flood", "--robots", "3", "--flooders", "1", "--duration-s", "4", "--publishers", "1",
                 "--lag-s", "3", "--json", str(out)])
    res = json.loads(out.read_text())
    assert set(KEYS) <= set(res)
    assert code == (0 if res["holds"] else 1)
    assert res["lost_normal"] == 0 and res["lost_calm"] == 0 and res["sent_normal"] > 0
    assert 0 < res["calm_p99_ms"] and 0 < res["flood_p99_ms"]
    assert res["flood_sent"] > 0 and res["flood_refusal_messages"] > 0
    assert res["flood_refusals_retryable"] == res["flood_refusal_messages"]
    assert res["rss_peak_mb"] < 300


def test_the_flood_payload_is_a_valid_observation():
    obs = codec.decode(flood_payload("flood3") % (2_000_000_000, 7, 1_000_000_000))
    assert (obs.robot, obs.KIND, obs.seq, obs.stamp_ns, obs.start_ns) == ("flood3", "odometry", 7, 2_000_000_000,
                                                                       1_000_000_000)
