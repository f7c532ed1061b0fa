"""The paper's multi-step localization by chaining single steps (seed 002 section II), no graph.

Two camera robots A and B; at step k both stand still and the homography gives z_k = A_T_B. Between
steps exactly one of them moved (the mover); the other kept its pose, so its previous estimate still
holds and carries the chain:
    B moved:  T_B(k) = T_A(k-1) z_k            A moved:  T_A(k) = T_B(k-1) z_k^-1
Step 0 places B from A's given start. A step whose homography was refused is bridged by the mover's
odometry (T_mover(k) = T_mover(k-1) D, D the integrated odometry between the two stamps), counted in
`bridged`. No covariance: this is the composition the paper does; the shared graph is the fused
alternative.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam

from fleetloc.factors.odometry import xyt

Xyt = tuple[float, float, float]


@dataclass(frozen=True)
class ChainResult:
    """Per step: stamp and the estimates of A and B; bridged: steps bridged by odometry."""

    stamps_ns: tuple[int, ...]
    a: tuple[Xyt, ...]
    b: tuple[Xyt, ...]
    bridged: int



def chain_steps(stamps_ns: Sequence[int], a_T_b: Sequence[Xyt | None], movers: Sequence[str | None],
                start_a: Xyt, odometry_delta: Callable[[str, int, int], Xyt] | None = None) -> ChainResult:
    """Chain the steps (module doc). movers[k] is "A" or "B" (who moved between steps k-1 and k; ignored
    for k = 0); odometry_delta(robot, t0_ns, t1_ns) bridges refused steps (None: refused steps raise)."""
    if not (len(stamps_ns) == len(a_T_b) == len(movers)):
        raise ValueError("stamps_ns, a_T_b and movers must have one entry per step")
    if not stamps_ns:
        raise ValueError("no steps")
    if a_T_b[0] is None:
        raise ValueError("the first step has no relative pose: B cannot be placed")
    a = gtsam.Pose2(*start_a)
    b = a.compose(gtsam.Pose2(*a_T_b[0]))
    out_a, out_b, bridged = [xyt(a)], [xyt(b)], 0
    for k in range(1, len(stamps_ns)):
        mover, z = movers[k], a_T_b[k]
        if mover not in ("A", "B"):
            raise ValueError(f"step {k}: mover {mover!r} must be 'A' or 'B'")
        if z is None:
            if odometry_delta is None:
                raise ValueError(f"step {k} has no relative pose and no odometry bridge was given")
            d = gtsam.Pose2(*odometry_delta(mover, stamps_ns[k - 1], stamps_ns[k]))
            bridged += 1
            if mover == "A":
                a = a.compose(d)
            else:
                b = b.compose(d)
        elif mover == "B":
            b = a.compose(gtsam.Pose2(*z))
        else:
            a = b.compose(gtsam.Pose2(*z).inverse())
        out_a.append(xyt(a))
        out_b.append(xyt(b))
    return ChainResult(tuple(stamps_ns), tuple(out_a), tuple(out_b), bridged)
