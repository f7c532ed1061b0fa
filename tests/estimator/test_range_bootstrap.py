"""Range-only frame alignment (estimator.range_bootstrap): recovers a frame the ranges determine,
refuses one they leave free or ambiguous."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetloc.estimator.range_bootstrap import RangeAligner, RangeEvidence

TRUE_FRAME = (2.0, -1.0, 0.7)  # ref_T_odom (x, y, theta)


def _to_ref(frame, p: np.ndarray) -> np.ndarray:
    c, s = math.cos(frame[2]), math.sin(frame[2])
    return p @ np.array([[c, s], [-s, c]]) + np.array(frame[:2])


def _arc(n: int, radius: float = 2.0, sweep: float = 2.0, centre=(0.0, 0.0)) -> np.ndarray:
    a = np.linspace(0.0, sweep, n)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def _aligner(p_odom: np.ndarray, q_ref: np.ndarray, sigma: float, seed: int = 0, outliers: float = 0.0,
             frame=TRUE_FRAME) -> RangeAligner:
    rng = np.random.default_rng(seed)
    r = np.linalg.norm(_to_ref(frame, p_odom) - q_ref, axis=1) + rng.normal(0.0, sigma, len(p_odom))
    bad = rng.random(len(r)) < outliers
    r[bad] = rng.uniform(0.5, 8.0, bad.sum())  # a misassociated range: any distance
    al = RangeAligner()
    for q, p, d in zip(q_ref, p_odom, r):
        al.add(RangeEvidence(q, p, float(d), max(sigma, 0.01)))
    return al


def _scene(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The island robot drives most of a circle (its odometry frame), the linked robot a line past it
    (the reference frame). Two plain arcs are not enough: their ranges fit a second frame nearly as
    well, and the aligner rightly waits."""
    return _arc(n, sweep=4.0), np.column_stack([np.linspace(3.0, 6.0, n), np.linspace(-2.0, 2.0, n)])


def _error(found, frame=TRUE_FRAME) -> tuple[float, float]:
    return math.hypot(found[0] - frame[0], found[1] - frame[1]), abs(math.remainder(found[2] - frame[2], 2 * math.pi))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_moving_robots_determine_the_frame(seed):
    p, q = _scene(60)
    found = _aligner(p, q, 0.04, seed).solve()
    assert found is not None
    dxy, dth = _error(found)
    assert dxy < 0.1 and dth < math.radians(2.0)


def test_misassociated_ranges_do_not_move_the_frame():
    p, q = _scene(80)
    found = _aligner(p, q, 0.04, seed=3, outliers=0.15).solve()
    assert found is not None
    dxy, dth = _error(found)
    assert dxy < 0.1 and dth < math.radians(2.0)


def test_a_still_observer_leaves_the_rotation_about_it_free():
    p = _arc(60)
    q = np.tile([4.0, 1.0], (60, 1))  # ranges to one fixed point: any rotation about it fits
    assert _aligner(p, q, 0.04).solve() is None


def test_too_few_ranges_are_not_solved():
    p, q = _scene(10)
    al = _aligner(p, q, 0.0)
    al.min_ranges = 11
    assert al.solve() is None
    al.min_ranges = 10
    assert al.solve() is not None  # the same ranges, once enough: exact data determine the frame


def test_two_plain_arcs_are_ambiguous_and_refused():
    # the geometry of _scene's docstring: the true frame and a second one fit the ranges about as well
    p, q = _arc(60), _arc(60, radius=1.5, sweep=-1.5, centre=(4.0, 1.0))
    assert _aligner(p, q, 0.04).solve() is None


def test_a_mirror_ambiguous_geometry_is_refused():
    # both robots on one straight line: reflecting the island about it fits every range as well
    n = 60
    p = np.column_stack([np.linspace(0.0, 3.0, n), np.zeros(n)])
    frame = (0.0, 0.0, 0.0)
    q = np.column_stack([np.linspace(5.0, 2.0, n), np.zeros(n)])
    assert _aligner(p, q, 0.02, frame=frame).solve() is None


def test_the_answer_does_not_depend_on_where_the_odometry_frame_starts():
    # the same island motion with its odometry origin 36 m away, the same ranges: the island's points
    # land in the same places (the solve works about their centroid, not the far origin)
    p, q = _scene(60)
    near = _aligner(p, q, 0.04, seed=4).solve()
    shift = np.array([30.0, -20.0])
    far_frame = (*(_to_ref(TRUE_FRAME, -shift[None])[0]), TRUE_FRAME[2])
    far = _aligner(p + shift, q, 0.04, seed=4, frame=far_frame).solve()
    assert near is not None and far is not None
    assert np.abs(_to_ref(far, p + shift) - _to_ref(near, p)).max() < 1e-6
    assert abs(far[2] - near[2]) < 1e-9


def test_try_solve_takes_a_frame_only_when_two_due_solves_agree():
    p, q = _scene(60)
    full = _aligner(p, q, 0.04, seed=5)
    al = RangeAligner(min_ranges=30, solve_every=5)
    solved, taken = [], []
    for e in full.evidence:
        al.add(e)
        solved.append(al.solve() is not None if al.due() else None)  # what a lone solve says (no state)
        taken.append(al.try_solve())
    due = [i for i, s in enumerate(solved) if s is not None]
    assert due[0] == 29 and all(b - a == 5 for a, b in zip(due, due[1:]))  # range 30, then every 5th
    assert all(taken[i] is None for i in range(len(taken)) if i not in due)
    first = next(i for i in due if solved[i])
    assert taken[first] is None  # the first frame found is only proposed...
    assert taken[first + 5] is not None and _error(taken[first + 5])[0] < 0.1  # ...and taken when confirmed


def test_try_solve_refuses_a_frame_that_moves_between_solves():
    p, q = _scene(60)
    al = _aligner(p, q, 0.04, seed=6)
    al.min_ranges, al.added = 60, 59  # the next add makes a solve due
    al._last = (TRUE_FRAME[0] + 1.0, TRUE_FRAME[1], TRUE_FRAME[2])  # what a previous solve found: 1 m off
    al.add(al.evidence[-1])
    assert al.solve() is not None and al.try_solve() is None


def test_the_frame_is_only_as_certain_as_the_ranges_say():
    """Exact ranges fit to the micrometre, but a stated sigma of 1 m leaves the frame undetermined
    (the covariance is scaled by the larger of the fit's residual and the ranges' sigma)."""
    p, q = _scene(60)
    r = np.linalg.norm(_to_ref(TRUE_FRAME, p) - q, axis=1)
    for sigma, determined in ((0.01, True), (1.0, False)):
        al = RangeAligner()
        for qi, pi, ri in zip(q, p, r):
            al.add(RangeEvidence(qi, pi, float(ri), sigma))
        assert (al.solve() is not None) == determined, sigma


def test_coordinates_far_from_the_origin_lose_nothing():
    """The same scene 100 km from the reference origin: the same frame (the solve centres both sides)."""
    p, q = _scene(60)
    near = _aligner(p, q, 0.04, seed=7).solve()
    far_frame = (TRUE_FRAME[0] + 1e5, TRUE_FRAME[1] - 1e5, TRUE_FRAME[2])
    far = _aligner(p, q + np.array([1e5, -1e5]), 0.04, seed=7, frame=far_frame).solve()
    assert near is not None and far is not None
    assert abs(far[0] - 1e5 - near[0]) < 1e-6 and abs(far[1] + 1e5 - near[1]) < 1e-6 and abs(far[2] - near[2]) < 1e-9


def test_held_ranges_span_the_whole_path_when_more_come_than_are_kept():
    """A robot driving an L (1 m, then 2 m) slowly past four anchors, ranging 2000 times (UWB's
    ~35/s for a minute): the aligner holds max_ranges of them, spread over the whole L, and the frame
    is determined; the latest 200 alone (its last 0.3 m, a straight stretch) leave the heading free."""
    n, anchors = 2000, np.array([[-2.0, -2.0], [6.0, -1.5], [5.5, 6.0], [-1.5, 5.0]])
    s = np.linspace(0.0, 3.0, n)  # arc length along the L [m]
    p = np.column_stack([np.minimum(s, 1.0), np.maximum(s - 1.0, 0.0)])
    q = anchors[np.arange(n) % len(anchors)]
    rng = np.random.default_rng(8)
    r = np.linalg.norm(_to_ref(TRUE_FRAME, p) - q, axis=1) + rng.normal(0.0, 0.1, n)
    thinned, latest = RangeAligner(), RangeAligner()
    for i, (qi, pi, ri) in enumerate(zip(q, p, r)):
        thinned.add(RangeEvidence(qi, pi, float(ri), 0.1))
        if i >= n - latest.max_ranges:
            latest.add(RangeEvidence(qi, pi, float(ri), 0.1))
    held = np.array([e.p_odom for e in thinned.evidence])
    assert len(held) == thinned.max_ranges and thinned.added == n
    assert held[:, 0].min() < 0.1 and held[:, 1].max() > 1.9  # both ends of the L are still held
    assert {tuple(e.q_ref) for e in thinned.evidence} == {tuple(a) for a in anchors}
    found = thinned.solve()
    assert found is not None and _error(found)[0] < 0.1 and _error(found)[1] < math.radians(3.0)
    assert latest.solve() is None


def test_thinning_keeps_the_latest_ranges_when_every_one_is_new_geometry():
    """Each range from a new cell (a fast robot): the oldest go first, as a plain window would."""
    al = RangeAligner(max_ranges=10)
    for k in range(25):
        al.add(RangeEvidence(np.zeros(2), np.array([k * 1.0, 0.0]), 5.0, 0.1))
    assert [e.p_odom[0] for e in al.evidence] == [float(k) for k in range(15, 25)]
    al.clear()
    assert al.evidence == [] and al.added == 0
