"""Replaying a source (an MRCLAM directory, sample:NAME, a TIERS .pyfg file, a sim: team) with
every method and scoring each against the truth: `load_replay` (the observations, outliers
injected) then `replay_loaded` (the methods and their metrics), or `run_replay` for both. A .g2o
pose graph and a server log have their own runs (estimator.g2o_replay, tools.replay_log)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LoadedSource:
    """A source ready to replay: `data` as tools.sources.load_source gives it, with `n_injected` of
    its inter-robot/landmark measurements replaced by misassociations (`outliers` of them at `seed`)
    and the `faults` kinds injected at `seed` (datasets.faults; `fault_events`: what was injected);
    `noise`: the noise model the methods are given, as the report names it."""

    data: object
    mode: str
    noise: str
    outliers: float
    seed: int
    n_injected: int
    faults: tuple[str, ...] = ()
    fault_events: tuple = ()


@dataclass(frozen=True)
class ReplayResult:
    """Every method's run on a LoadedSource: `results` (estimator.replay's, in method order),
    `metrics` per method name (estimator.metrics.evaluate at `stamps`, the evaluation stamps at
    `eval_hz`), `graph`: the GraphConfig fields changed for the graph methods."""

    source: LoadedSource
    results: tuple
    metrics: dict[str, dict]
    stamps: np.ndarray
    eval_hz: float
    graph: dict[str, object] = field(default_factory=dict)

    @property
    def scored(self) -> bool:
        """Some method had an evaluation stamp with truth (False: every ATE is None)."""
        return not self.metrics or any(m.get("ate_rmse_m") is not None for m in self.metrics.values())


def graph_config(graph: dict[str, object] | None):
    """The GraphConfig of these field overrides (None: the defaults); a bad value is GraphConfig's
    ValidationError naming the field and the value."""
    from fleetloc.estimator.graph_config import GraphConfig

    return GraphConfig(**graph) if graph else None


def load_replay(source: str, mode: str = "relative", *, noise: str = "correlated", time_limit_s: float | None = None,
                outliers: float = 0.0, seed: int = 0, warn: bool = True, noise_params: str | None = None,
                ros2_map: str | None = None, faults: tuple[str, ...] = ()) -> LoadedSource:
    """Load `source` in `mode` with the `noise` model (correlated or white) of its --noise-params file
    `noise_params` (default: the source's own), only its first `time_limit_s` seconds, and replace
    `outliers` (a fraction) of its inter-robot/landmark measurements by misassociations drawn at
    `seed`, then inject the `faults` kinds at `seed` (datasets.faults). `warn`: the loader's one
    warning line about the rows it skipped. `ros2_map`: a rosbag2 source's topic map
    (tools.sources.load_source)."""
    from fleetloc.datasets.faults import inject_faults
    from fleetloc.datasets.outliers import inject_outliers
    from fleetloc.tools.sources import load_source

    data = load_source(source, mode, time_limit_s, noise, warn=warn, noise_params=noise_params, ros2_map=ros2_map)
    n_injected = 0
    if outliers:
        landmarks = sorted(data.landmarks) if mode == "landmarks" else []
        data.observations, n_injected = inject_outliers(data.observations, outliers, seed,
                                                        sorted(data.initial_poses), landmarks)
    events: list = []
    if faults:
        landmarks_map = dict(getattr(data, "landmarks", None) or {}) if mode == "landmarks" else {}
        data.observations, events = inject_faults(data.observations, faults, seed, truth=data.truth,
                                                  landmarks=landmarks_map)
    # a simulated team's model is its own, exact one; a dataset's is named by its loader, or is the
    # --noise-params file taken --noise correlated or white
    label = f"{noise} ({noise_params})" if noise_params else getattr(data, "noise_model", noise)
    return LoadedSource(data, mode, label, outliers, seed, n_injected, tuple(faults), tuple(events))


def replay_loaded(loaded: LoadedSource, methods: tuple[str, ...], *, eval_hz: float = 1.0,
                  graph: dict[str, object] | None = None, progress=None) -> ReplayResult:
    """Run every method of `methods` on `loaded` (the graph methods with the `graph` GraphConfig
    overrides), evaluated and scored at `eval_hz`; `progress`: a tools.progress bar factory or None."""
    from fleetloc.estimator.metrics import evaluate
    from fleetloc.estimator.replay import ReplayOptions, eval_stamps, replay

    data = loaded.data
    results = replay(data, ReplayOptions(methods=methods, eval_hz=eval_hz, graph=graph_config(graph), progress=progress))
    stamps = eval_stamps(data.start_ns, data.end_ns, eval_hz)
    metrics = {r.name: evaluate(r.trajectories, data.truth, eval_stamps_ns=stamps) for r in results}
    return ReplayResult(loaded, tuple(results), metrics, stamps, eval_hz, dict(graph or {}))


def run_replay(source: str, mode: str = "relative", methods: tuple[str, ...] | None = None, *,
               noise: str = "correlated", eval_hz: float = 1.0, outliers: float = 0.0, seed: int = 0,
               time_limit_s: float | None = None, graph: dict[str, object] | None = None, warn: bool = True,
               noise_params: str | None = None, progress=None, ros2_map: str | None = None,
               faults: tuple[str, ...] = ()) -> ReplayResult:
    """`load_replay` then `replay_loaded` (methods default: estimator.replay.DEFAULT_METHODS)."""
    from fleetloc.estimator.replay import DEFAULT_METHODS

    loaded = load_replay(source, mode, noise=noise, time_limit_s=time_limit_s, outliers=outliers, seed=seed,
                         warn=warn, noise_params=noise_params, ros2_map=ros2_map, faults=faults)
    return replay_loaded(loaded, methods or DEFAULT_METHODS, eval_hz=eval_hz, graph=graph, progress=progress)
