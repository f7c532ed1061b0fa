"""A log too short or too poorly observed to identify a parameter: the report names it and why,
the output keeps its nominal value, and the file is still a valid noise JSON."""

from __future__ import annotations

from fleetloc.tools.calibration.engine import calibrate_problem, problem_for
from fleetloc.datasets.mrclam_noise import NoiseParams


def test_short_log_names_unidentified_parameters_and_keeps_nominal() -> None:
    cal = calibrate_problem(problem_for("sample:mrclam6", "relative", until_s=12.0))
    missing = cal.report["not_identified"]
    assert missing, "12 s of relative data cannot identify every parameter"
    assert all("not identified" in why and "+-" in why for why in missing.values())
    params = NoiseParams.from_dict(cal.to_dict())  # still a valid --noise-params file
    by_name = {e.name: e for e in cal.estimates}
    for name in missing:
        e = by_name[name]
        assert not e.applied and e.used == e.nominal
        if name.endswith(".forward"):
            assert params.calibration(name.split(".")[0])[0] == 1.0
