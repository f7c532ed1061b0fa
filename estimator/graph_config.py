"""GraphConfig: every tuning knob of the shared graph (estimator.shared_graph), with what each was
measured to do. Times in seconds, sigmas in m / rad."""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleetloc.estimator.fault_checks import DEFAULT_FAULT_CHECKS, FAULT_CHECKS
from fleetloc.estimator.gate import DEFAULT_GATE_CHI2
from fleetloc.factors.errors import ValidationError
from fleetloc.estimator.track import Xyt
from fleetloc.estimator.types import START_SIGMA


@dataclass(frozen=True)
class GraphConfig:
    """Tuning of the shared graph. Times in seconds, sigmas in m / rad."""

    reference_robot: str | None = None
    reference_pose: Xyt = (0.0, 0.0, 0.0)
    reference_sigma: Xyt = START_SIGMA  # the baselines' too (estimator.types)
    # further robots whose start pose is given (anchored like the reference robot, never an island):
    # for the ablation that hands the graph what the EKF baseline is handed
    known_starts: tuple[tuple[str, Xyt], ...] = ()
    keyframe_s: float = 1.0
    window_s: float = 30.0
    max_wait_s: float = 2.0
    # the kernel of what the gate could not vouch for (see robust_verified). Measured on MRCLAM DS6
    # (fleetloc report mrclam, depth-range and turn-dependent heading noise): Cauchy k = 1.5 / 3 / 5 / 8
    # gave relative mode 1.08 / 1.03 / 1.01 / 1.02x the EKF's pairwise RMSE (landmarks 1.02x for all);
    # with 10% misassociations isam2's ATE changed by -6.2 / +6.8 / -7.4 / -2.6% at seeds 1-4 with
    # k = 5 (relative; landmarks within +-2.3%), and with no kernel at all by +819% (relative) and
    # +411% (landmarks). With a constant-bias range model (sigma 5x wider: the camera's depth error
    # taken for noise) k = 1.5 is best; with the block-diagonal gate (gate_cross_covariance=false)
    # Huber(1.345) gives +152% in relative mode. k = 1.5 with the current noise models
    # (`--graph robust_k=1.5`): 1.09x relative.
    robust: str = "cauchy"  # "huber" | "cauchy" | "tukey" | "geman_mcclure" | "dcs" | "none"
    robust_k: float = 5.0
    # measured on MRCLAM DS6 with the current noise models: 0.01 / 0.001 with skip 1 take isam2's pairwise
    # RMSE from 1.018x the EKF's to 1.031 / 1.032x (relative) and from 1.017x to 1.023x (landmarks), at
    # 1.4-2.8x the cost; on a simulated team with an exact noise model (`sim:`, eight 120 s seeds, every
    # start given) 0.001 / skip 1 takes relative-mode ATE from 1.023x to 1.002x. With an identified model
    # the converged MAP is not the better online estimate
    relinearize_threshold: float = 0.05
    relinearize_skip: int = 5
    partial_relinearization_check: bool = True
    #: innovation gate (estimator.gate) as a chi-square probability, the EKF baseline's
    #: (DEFAULT_GATE_CHI2); None adds every measurement and leaves outliers to the robust kernel.
    #: Measured on MRCLAM DS6 (fleetloc report mrclam; depth-range model, world-frame EKF, Cauchy
    #: 1.5): with the gate off isam2's ATE / pairwise went from 1.13x / 1.08x the EKF's to 1.20x /
    #: 1.15x (relative) and from 1.03x / 1.02x to 1.09x / 1.09x (landmarks). Alternatives measured
    #: against the body-frame EKF with the constant-bias range model and the joint gate (relative
    #: pairwise / outlier growth at seeds 1 and 2): gate_verified_spread 300: 0.995x pairwise but
    #: +47.5% at seed 2; per-(x, y, theta) relinearize thresholds (0.05, 0.05, 0.005) through
    #: gtsam.ISAM2ThresholdMap: 1.015x (with the block-diagonal gate: 1.07x -> 1.03x)
    gate_chi2: float | None = DEFAULT_GATE_CHI2
    #: the gate's innovation covariance with the cross-covariances of the poses it involves
    #: (iSAM2's joint marginal), as the EKF's joint state has them; False: block diagonal, which
    #: overstates S many times for robots tied by many measurements (their relative pose is known
    #: far better than either pose): relative mode then verified 245 of 3.9k measurements and gave
    #: 0.83x / 1.07x the EKF's ATE / pairwise, +3.3% with outliers; landmarks mode (mostly
    #: one pose per measurement) 0.0966 / 0.2429 m ATE / pairwise (joint: 0.0965 / 0.2428), +4.6% (+4.3%)
    gate_cross_covariance: bool = True
    #: after this many consecutive gated measurements of one observer, its next one is taken anyway:
    #: a model error (e.g. an unmodelled odometry bias) must not lock a robot out for good
    gate_lockout: int = 5
    #: with the gate on, a measurement it vouches for gets this kernel instead of `robust`: one that
    #: passed while the predicted innovation covariance S (whitened, estimator.gate) was tight,
    #: its largest eigenvalue at most gate_verified_spread, so an outlier could not have hidden in
    #: the gate. Every other one keeps `robust`: those the gate could not test (a pose not in iSAM2
    #: yet, e.g. an island's measurements replayed at its merge), those taken after `gate_lockout`
    #: refusals in a row, and those that passed a wide gate (robots whose poses are uncertain).
    #: Verified on DS6: 99.1% of the measurements in landmarks mode, 94% in relative mode (the
    #: block-diagonal gate's median spread there was 248, the joint gate's 5.4, with the constant-bias
    #: range model).
    #: gate_verified_spread 15 / 50 / 200 gave relative pairwise 1.020 / 1.013 / 1.021x the EKF's.
    #: Verified measurements are Gaussian, as the EKF treats what passes its gate: Cauchy(1.5)
    #: on them cost 7% ATE in landmarks mode. The verdict depends on what the graph knows when a
    #: measurement arrives, so a late one may get the other kernel than in order (tests: the
    #: estimates agree within 0.5 sigma). Measured with the block-diagonal gate and not adopted: also
    #: verifying the wide-gate ones whose innovation is within 3 measurement sigmas of the prediction.
    robust_verified: str | None = "none"
    robust_verified_k: float = 1.5
    gate_verified_spread: float = 50.0
    #: an odometry gap longer than gap_still_s [s] is unknown motion: the robot may have stopped or
    #: driven on while silent, a random walk of gap_sigma_xy [m/sqrt(s)] and gap_sigma_theta
    #: [rad/sqrt(s)] (a 16 s gap: 4x them). A shorter gap (a dropped message or two) continues the
    #: interval before it (estimator.track): at 0.2 s the error of holding the twist through an
    #: acceleration of 1 m/s^2 is ~2 odometry sigmas. gap_still_s=None: every gap continues.
    gap_still_s: float | None = 0.2
    gap_sigma_xy: float = 0.3
    gap_sigma_theta: float = 0.3
    #: a landmark whose prior's largest sigma is at most this [m] is surveyed: each measurement of it
    #: goes to its own leaf copy of the landmark, under the same prior, instead of to the one shared
    #: variable. The copy is eliminated first, leaving in effect the unary bearing/range factor to a
    #: known point that gtsam lacks; the shared variable would tie every pose that ever saw it into
    #: the top of the Bayes tree, and iSAM2's cost grows with the data (MRCLAM DS6 landmarks mode:
    #: raw iSAM2 time 6.5 s -> 1.3 s, ATE unchanged to 0.3 mm). The prior's error then counts as
    #: independent per measurement, negligible at mm priors beside dm measurements. None: never.
    surveyed_landmark_sigma_m: float | None = 0.01
    align_min_inliers: int = 5
    align_min_inlier_fraction: float = 0.6
    align_min_spread_m: float = 0.5
    align_inlier_m: float = 0.25
    #: bounded cost (estimator.bounded): None keeps every node; a number of seconds marginalises
    #: nodes older than the newest stamp minus lag_s (iSAM2 fixed-lag smoothing)
    lag_s: float | None = None
    #: bounded mode: marginalise at most this often [s of data] (each marginalisation re-eliminates
    #: the window, so fewer larger steps cost less; the window then spans lag_s to lag_s + this)
    marginalize_every_s: float = 2.0
    #: the noise JSON (`fleetloc calibrate`'s output, what --noise-params takes) every observation is
    #: passed through as it enters the fusion core (estimator.input_calibration), as text: kept in the
    #: config so that the log's config record carries it and a replay of the log applies it too.
    #: None: observations are used as the robots sent them
    input_noise: str | None = None
    #: every linked robot's newest node is eliminated last, into the Bayes tree's root clique
    #: (GraphUpdate.root), and the marginals the estimates and the gate read of those nodes are
    #: blocks of one joint marginal of the root (estimator.backend.MarginalCache): what makes a
    #: fleet's covariances cost one dense 3N x 3N problem per update instead of N paths through the
    #: tree (docs/scale.md; `fleetloc serve` turns it on). False (offline replays and reports):
    #: gtsam's default ordering (the new factors' keys last), each marginal read on its own. The
    #: order changes which variables iSAM2's partial relinearisation check and wildfire threshold
    #: visit, so estimates differ at the level of iSAM2's own approximation: MRCLAM DS6 relative
    #: mode, isam2 ATE 0.465 -> 0.457 m, pairwise 0.348 -> 0.349 m (docs/scale.md)
    newest_in_root: bool = False
    #: the checks beyond the gate for faults that look like good data (estimator.fault_checks, a
    #: subset of FAULT_CHECKS; () for none; they need the gate on; `pairwise` is off by default, see
    #: DEFAULT_FAULT_CHECKS). Measured with `fleetloc report faults` (docs/faults.md)
    fault_checks: tuple[str, ...] = DEFAULT_FAULT_CHECKS

    def __post_init__(self) -> None:
        """Refuse a value the graph cannot run with (ValidationError, a ValueError and a FleetlocError,
        naming the field and the value): a
        zero keyframe spacing would never end a segment, a zero relinearize_skip divides by zero in
        iSAM2, and a kernel threshold <= 0 is refused by gtsam only at the first measurement."""
        def bad(name: str, why: str) -> ValidationError:
            return ValidationError(f"graph option {name}", getattr(self, name), why)

        def number(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
            return v

        for name in _POSITIVE:
            if getattr(self, name) is not None and not number(name) > 0:
                raise bad(name, "must be > 0")
        for name in _NON_NEGATIVE:
            if getattr(self, name) is not None and not number(name) >= 0:
                raise bad(name, "must be >= 0")
        if not isinstance(self.relinearize_skip, int) or self.relinearize_skip < 1:
            raise bad("relinearize_skip", "must be a whole number >= 1 (1: check every update)")
        if not isinstance(self.gate_lockout, int) or self.gate_lockout < 0:
            raise bad("gate_lockout", "must be a whole number >= 0")
        if not isinstance(self.align_min_inliers, int) or self.align_min_inliers < 2:
            raise bad("align_min_inliers", "must be a whole number >= 2 (an alignment needs two points)")
        if not 0 < number("align_min_inlier_fraction") <= 1:
            raise bad("align_min_inlier_fraction", "must be in (0, 1]")
        if self.gate_chi2 is not None and not 0 < number("gate_chi2") < 1:
            raise bad("gate_chi2", "must be a probability in (0, 1), or null for no gate")
        for name in ("robust", "robust_verified"):  # robust_verified may be None: no separate kernel
            kernel = getattr(self, name)
            if (kernel is not None or name == "robust") and kernel != "none" and kernel not in ROBUST_KERNELS:
                raise ValidationError(f"graph option {name}", kernel, f"unknown robust kernel {kernel!r} "
                                                                      f"(known: none, {', '.join(ROBUST_KERNELS)})")
        if self.reference_robot is not None and (not isinstance(self.reference_robot, str) or not self.reference_robot):
            raise bad("reference_robot", "must be a non-empty robot name or null")
        for name, size, positive in (("reference_pose", 3, False), ("reference_sigma", 3, True)):
            v = getattr(self, name)
            if (len(v) != size or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                                      for x in v)):
                raise bad(name, f"must be {size} finite numbers (x [m], y [m], theta [rad])")
            if positive and not all(x > 0 for x in v):
                raise bad(name, "every sigma must be > 0")
        if self.input_noise is not None:
            from fleetloc.estimator.input_calibration import InputCalibration

            try:
                InputCalibration.from_json(self.input_noise)
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise ValidationError("graph option input_noise", "(a noise JSON)",
                                      f"not an MRCLAM or TIERS noise model ({type(exc).__name__}: {exc})") from None
        if not isinstance(self.fault_checks, tuple) or not set(self.fault_checks) <= set(FAULT_CHECKS):
            raise bad("fault_checks", f"must be a list of {', '.join(FAULT_CHECKS)} (or [] for none)")
        if self.lag_s is not None and self.lag_s <= 2 * self.keyframe_s:
            raise bad("lag_s", f"must exceed twice keyframe_s ({self.keyframe_s})")

    @property
    def late_window_s(self) -> float:
        """How far behind the newest stamp an observation may be and still be applied [s]: the late
        window, and in bounded mode less than the lag by a keyframe (a late measurement must land
        after a node still in the window)."""
        if self.lag_s is None:
            return self.window_s
        return min(self.window_s, self.lag_s - self.keyframe_s)


#: the robust kernels of GraphConfig.robust / robust_verified besides "none": name -> its class in
#: gtsam.noiseModel.mEstimator
ROBUST_KERNELS = {"huber": "Huber", "cauchy": "Cauchy", "tukey": "Tukey", "geman_mcclure": "GemanMcClure", "dcs": "DCS"}
#: fields that must be > 0, resp. >= 0, where they are not None
_POSITIVE = ("keyframe_s", "robust_k", "robust_verified_k", "gate_verified_spread", "gap_still_s", "gap_sigma_xy",
             "gap_sigma_theta", "align_inlier_m", "lag_s")
_NON_NEGATIVE = ("window_s", "max_wait_s", "relinearize_threshold", "surveyed_landmark_sigma_m",
                 "align_min_spread_m", "marginalize_every_s")

#: set by the replay from the data (estimator.replay.graph_config_for), not by hand
FRAME_FIELDS = ("reference_robot", "reference_pose", "known_starts")
#: set from a --noise-params file (tools.serve), not on the command line as text
INPUT_FIELDS = ("input_noise",)


def parse_override(text: str) -> tuple[str, object]:
    """A command-line override `NAME=VALUE` of one GraphConfig field -> (name, value).

    VALUE is JSON (`0.01`, `true`, `null`, `[0.05, 0.05, 0.01]`) or, failing that, a plain string
    (`robust=huber`). It must fit the field's declared type: a number for a float, a whole number
    for an int, a boolean for a bool, a string for a str, a list for a tuple, `null` only where the
    field may be None. Raises ValueError naming the field and the value."""
    import json
    from dataclasses import fields

    name, sep, raw = text.partition("=")
    name = name.strip()
    known = {f.name: str(f.type) for f in fields(GraphConfig) if f.name not in FRAME_FIELDS + INPUT_FIELDS}
    if not sep or name not in known:
        raise ValueError(f"graph option {text!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(known))}")
    try:
        value = json.loads(raw)
    except ValueError:
        value = raw.strip()
    kind = known[name]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if value is None:
        ok = "None" in kind
    elif "bool" in kind:
        ok = isinstance(value, bool)
    elif "float" in kind:
        ok, value = number, float(value) if number else value
    elif "int" in kind:
        ok = number and float(value).is_integer()
        value = int(value) if ok else value
    elif "str" in kind and not kind.startswith("tuple"):
        ok = isinstance(value, str)
    elif kind.startswith("tuple[str"):  # a list of names, e.g. fault_checks
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
        value = tuple(value) if ok else value
    else:  # a tuple such as Xyt
        ok, value = isinstance(value, list), tuple(value) if isinstance(value, list) else value
    if not ok:
        raise ValueError(f"graph option {name}={raw!r}: expected {_expected(name)}")
    return name, value


#: what the parts of a tuple-typed field are, by its declared type (parse_override's messages)
_TUPLE_PARTS = {"Xyt": "[x, y, theta]"}
#: a value of each scalar type in words, alone and as the items of a list
_WORDS = {bool: ("true or false", "booleans"), int: ("a whole number", "whole numbers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


def _expected(name: str) -> str:
    """What the GraphConfig field `name` takes, in words from its declared type: "a number", "a whole
    number or null", "a list of 3 numbers [x, y, theta]"."""
    import types
    import typing
    from dataclasses import fields

    hint = typing.get_type_hints(GraphConfig)[name]
    union = typing.get_origin(hint) in (typing.Union, types.UnionType)
    options = [t for t in typing.get_args(hint) if t is not type(None)] if union else [hint]
    declared = str(next(f.type for f in fields(GraphConfig) if f.name == name)).replace(" | None", "")
    words = []
    for t in options:
        items = typing.get_args(t) if typing.get_origin(t) is tuple else ()
        if t in _WORDS:
            words.append(_WORDS[t][0])
        elif items and Ellipsis in items and items[0] in _WORDS:
            words.append(f"a list of {_WORDS[items[0]][1]}")
        elif items and Ellipsis not in items:
            plural = {_WORDS[i][1] if i in _WORDS else "values" for i in items}
            parts = _TUPLE_PARTS.get(declared)
            words.append(f"a list of {len(items)} {plural.pop() if len(plural) == 1 else 'values'}"
                         + (f" {parts}" if parts else ""))
        else:
            words.append(declared)
    return " or ".join(words + (["null"] if type(None) in typing.get_args(hint) else []))
