"""`sim:` replay sources: a simulated team (datasets.sim_team) through the same replay and report as
the recorded data, where the noise model every method uses is exactly the one the data were drawn from.

    fleetloc replay sim: --mode relative --methods isam2,isam2_known_starts,ekf
    fleetloc replay "sim:robots=5,duration_s=120,seed=3" --mode landmarks --report out/sim
    fleetloc replay "sim:robots=4,duration_s=60,ranges_only=1" --mode relative

Options (comma-separated NAME=VALUE after `sim:`, all optional, each at most once): robots (5, at
least 2), duration_s (120), seed (0), landmarks (4; landmarks mode only: in relative mode there are
none, and giving landmarks=N > 0 there is an error), ranges_only (0; 1: a UWB-like team, each
range-bearing reduced to its range, so robots link by range-only alignment). The noise (SimNoise, the same for every method): odometry
twist white noise of densities 0.02 m/s sqrt(s) forward, 0.002 sideways, 0.02 rad/s sqrt(s) turning;
range-bearing Gaussian, 0.05 m and 0.01 rad; landmark priors 1 mm. Each robot measures every robot and
landmark within 8 m and a 180 deg field of view twice a second.

Modes as for MRCLAM (datasets.mrclam): `relative` has no landmarks and gives the graph only robot r0's
start (the baselines get every start); `landmarks` adds surveyed landmarks and gives the graph no start.
So `isam2` against `ekf` measures the information handicap of the unknown starts, and
`isam2_known_starts` against `ekf` two estimators with the same information and a correct model.
"""

from __future__ import annotations

import math
from dataclasses import asdict

from fleetloc.datasets.sim_team import SimNoise, SimScene, ranges_only, simulate_team

PREFIX = "sim:"
#: option -> (type, default)
OPTIONS: dict[str, tuple[type, object]] = {"robots": (int, 5), "duration_s": (float, 120.0), "seed": (int, 0),
                                           "landmarks": (int, 4), "ranges_only": (int, 0)}


def is_sim_source(source: str) -> bool:
    return source.startswith(PREFIX)


def parse_sim_source(source: str) -> tuple[dict[str, object], frozenset[str]]:
    """(the options of a `sim:` source with the defaults filled in, the names given; module docstring).
    Raises ValueError naming the option and the value."""
    text = source[len(PREFIX):] if source.startswith(PREFIX) else ""
    options = {name: default for name, (_, default) in OPTIONS.items()}
    given: set[str] = set()
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or name not in OPTIONS:
            raise ValueError(f"sim source option {item!r}: expected NAME=VALUE with NAME one of {', '.join(OPTIONS)}")
        kind = OPTIONS[name][0]
        try:
            value = kind(raw.strip())
        except ValueError:
            raise ValueError(f"sim source option {name}={raw.strip()!r}: expected {'a number' if kind is float else 'a whole number'}") from None
        if name in given:
            raise ValueError(f"sim source option {name}={raw.strip()}: {name} given twice "
                             f"({name}={options[name]} before); give each option once")
        options[name] = value
        given.add(name)
    if options["robots"] < 2:
        raise ValueError(f"sim source option robots={options['robots']}: at least 2 robots")
    if not (math.isfinite(options["duration_s"]) and options["duration_s"] > 0):
        raise ValueError(f"sim source option duration_s={options['duration_s']}: must be a finite number > 0")
    if options["seed"] < 0:
        raise ValueError(f"sim source option seed={options['seed']}: must be >= 0")
    if options["landmarks"] < 0:
        raise ValueError(f"sim source option landmarks={options['landmarks']}: must be >= 0")
    if options["ranges_only"] not in (0, 1):
        raise ValueError(f"sim source option ranges_only={options['ranges_only']}: must be 0 or 1")
    return options, frozenset(given)


def load_sim(source: str, mode: str, time_limit_s: float | None = None) -> SimScene:
    """The simulated team of a `sim:` source in `mode` ("relative" or "landmarks")."""
    options, given = parse_sim_source(source)
    if mode == "relative":
        if "landmarks" in given and options["landmarks"]:
            raise ValueError(f"sim source option landmarks={options['landmarks']}: relative mode has no landmarks "
                             "(use --mode landmarks)")
        options["landmarks"] = 0
    elif mode == "landmarks":
        if options["landmarks"] < 1:
            raise ValueError("sim source option landmarks=0: landmarks mode needs at least one landmark")
    else:
        raise ValueError(f"unknown mode {mode!r}; allowed modes: relative, landmarks")
    duration = options["duration_s"] if time_limit_s is None else min(options["duration_s"], time_limit_s)
    noise = SimNoise()
    scene = simulate_team(options["robots"], duration, seed=options["seed"], noise=noise,
                          n_landmarks=options["landmarks"])
    if options["ranges_only"]:
        scene.observations = ranges_only(scene.observations, noise.sigma_range_m)
    scene.reference_robot = "r0" if mode == "relative" else None
    named = [k for k in OPTIONS if k != "ranges_only" or options[k]]  # ranges_only named only when set
    scene.source = PREFIX + ",".join(f"{k}={options[k]:g}" if isinstance(options[k], float) else f"{k}={options[k]}"
                                     for k in named)
    scene.stats = {"simulated": {**{k: options[k] for k in OPTIONS}, "duration_s": duration, "noise": asdict(noise)}}
    return scene
