"""The log's config record (transports.config_record): versioned, migrated, and loud about what it does not know."""

from __future__ import annotations

import dataclasses
import re

import pytest

from fleetloc.estimator.graph_config import GraphConfig
from fleetloc.factors.errors import ValidationError
from fleetloc.transports.config_record import CONFIG_VERSION, ConfigRecordError, config_of, config_record
from fleetloc.transports.mcap_read import read_log
from fleetloc.transports.sessions import read_sessions
from fleetloc.transports.wal import CONFIG_TOPIC, Wal, read_config

GRAPH = GraphConfig(reference_robot="r0", lag_s=20.0, known_starts=(("r1", (1.0, 2.0, 0.5)),))


def test_a_written_record_reads_back_as_the_same_config() -> None:
    record = config_record(GRAPH, False)
    assert record["version"] == CONFIG_VERSION
    assert config_of(record) == (GRAPH, False)


#: what a server before version 5 ran: no fault checks (estimator.fault_checks)
OLD = dataclasses.replace(GRAPH, fault_checks=())


def _fields_of(version: int) -> dict:
    """GRAPH's fields as a record of `version` held them (3 added input_noise, 4 newest_in_root,
    5 fault_checks)."""
    added = {"input_noise": 3, "newest_in_root": 4, "fault_checks": 5}
    return {k: v for k, v in dataclasses.asdict(GRAPH).items() if added.get(k, 0) <= version}


def test_a_record_without_a_version_is_version_1_and_migrated() -> None:
    v1 = {"graph": _fields_of(2), "auto_reference": True}  # what servers wrote before versions
    assert config_of(v1) == (OLD, True)


def test_a_version_2_record_has_no_input_noise_model() -> None:
    """Version 3 added input_noise (`fleetloc serve --noise-params`); a version 2 server applied none."""
    assert config_of({"version": 2, "graph": _fields_of(2), "auto_reference": False}) == (OLD, False)
    from fleetloc.datasets.nominal_noise import nominal_mrclam

    calibrated = dataclasses.replace(GRAPH, input_noise=nominal_mrclam().to_json())
    assert config_of(config_record(calibrated, False)) == (calibrated, False)


def test_a_version_3_record_ran_the_default_ordering() -> None:
    """Version 4 added newest_in_root (`fleetloc serve` turns it on); a version 3 server had gtsam's order."""
    assert config_of({"version": 3, "graph": _fields_of(3), "auto_reference": False}) == (OLD, False)
    served = dataclasses.replace(GRAPH, newest_in_root=True)
    assert config_of(config_record(served, False)) == (served, False)


def test_a_version_4_record_ran_no_fault_checks() -> None:
    """Version 5 added fault_checks; a version 4 server ran none of them."""
    assert config_of({"version": 4, "graph": _fields_of(4), "auto_reference": False}) == (OLD, False)
    assert config_of(config_record(GRAPH, False)) == (GRAPH, False)  # today's default: every check


@pytest.mark.parametrize("change, error, message", [
    (lambda d: d["graph"].update(input_noise="{}"), ValidationError, "input_noise='(a noise JSON)': not an MRCLAM"),
    (lambda d: d["graph"].update(keyframe_period_s=1.0), ConfigRecordError, "unknown graph option(s) keyframe_period_s"),
    (lambda d: d["graph"].pop("lag_s"), ConfigRecordError, "graph option(s) lag_s missing"),
    (lambda d: d.update(version=CONFIG_VERSION + 1), ConfigRecordError, "written by a newer fleetloc"),
    (lambda d: d.update(version="2"), ConfigRecordError, "version='2': must be a whole number"),
    (lambda d: d["graph"].update(lag_s=-1.0), ValidationError, "lag_s=-1.0: must be > 0"),
])
def test_what_the_record_cannot_say_faithfully_is_refused_in_one_line(change, error, message) -> None:
    record = config_record(GRAPH, False)
    change(record)
    with pytest.raises(error, match=re.escape(message)) as err:
        config_of(record)
    assert "\n" not in str(err.value)


def test_the_log_carries_the_version_and_readers_refuse_an_unknown_option(tmp_path) -> None:
    with Wal(tmp_path / "log", "f") as wal:
        wal.write_config(GRAPH, False)
        wal.write_record(CONFIG_TOPIC, {**config_record(GRAPH, False), "graph": {
            **dataclasses.asdict(GRAPH), "renamed_option": 3}}, schema_name="fleetloc.config", schema={})
    first = next(r for r in read_log(tmp_path / "log") if r.topic == CONFIG_TOPIC)
    assert first.data["version"] == CONFIG_VERSION and read_config(tmp_path / "log") == (GRAPH, False)
    with pytest.raises(ConfigRecordError, match="renamed_option"):
        read_sessions(tmp_path / "log", gap_s=1e9)  # the second server run's record
