"""Fuzz of the server's input path without a network: 100,000+ payloads from a seeded generator,
mutations of a valid payload of every kind, through codec.decode, FusionCore.admit and the refusal
bookkeeping (transports.refusals). Whatever the bytes, only a FleetlocError comes out, its message
is one line of bounded length, and the reason classes a server counts refusals by stay few: they
never take the offending value in."""

from __future__ import annotations

import json
import math
import random
import time
from collections import Counter

import pytest

from fleetloc.estimator.fusion import FusionCore, Refusal
from fleetloc.estimator.shared_graph import GraphConfig
from fleetloc.factors import (Bearing, LandmarkPosition, Odometry, Range, RangeBearing, RelativePose,
                              RelativePosition)
from fleetloc.factors import codec
from fleetloc.factors.base import Observation, diag
from fleetloc.factors.errors import FleetlocError
from fleetloc.transports import refusals

N_PAYLOADS = 100_000
SEED = 21
STAMP = 1_700_000_000_000_000_000

VALID: list[Observation] = [
    Odometry(robot="r0", stamp_ns=STAMP, start_ns=STAMP - 10**8, boot_id="b", seq=1, twist=(0.3, 0.0, 0.1),
             twist_psd_3x3=diag(0.01, 0.001, 0.02)),
    Odometry(robot="r0", stamp_ns=STAMP, start_ns=STAMP - 10**8, boot_id="b", seq=2, delta_xyt=(0.1, 0.0, 0.05),
             delta_cov_3x3=diag(0.01, 0.01, 0.01)),
    Range(robot="r0", stamp_ns=STAMP, boot_id="b", seq=3, target="r1", range_m=2.0, sigma_m=0.1),
    Bearing(robot="r0", stamp_ns=STAMP, boot_id="b", seq=4, target="L1", target_kind="landmark", bearing_rad=0.3,
            sigma_rad=0.01),
    RangeBearing(robot="r0", stamp_ns=STAMP, boot_id="b", seq=5, target="r1", range_m=2.0, bearing_rad=-0.4,
                 sigma_range_m=0.1, sigma_bearing_rad=0.01),
    RelativePosition(robot="r0", stamp_ns=STAMP, boot_id="b", seq=6, target="r1", xy_m=(1.0, -0.5),
                     cov_2x2=((0.01, 0.002), (0.002, 0.02))),
    RelativePose(robot="r0", stamp_ns=STAMP, boot_id="b", seq=7, target="r1", pose_xyt=(1.0, 0.5, 0.1),
                 cov_3x3=diag(0.05, 0.05, 0.02)),
    LandmarkPosition(robot="map", stamp_ns=0, boot_id="b", seq=8, landmark="L1", xy_m=(1.0, 2.0),
                     cov_2x2=diag(0.001, 0.001)),
]
TEMPLATES = [codec.to_dict(o) for o in VALID]


def _nest(depth: int, leaf: object) -> object:
    value = leaf
    for _ in range(depth):
        value = [value]
    return value


#: arrays nested 10 to 5000 deep (orjson reads 1024 levels, the json module ~1000 minus the stack);
#: built once, only ever encoded
_DEEP = [_nest(n, leaf) for n in (10, 500, 990, 1000, 1100, 5000) for leaf in (1.0, {"seq": 1})]


def _deep(rng: random.Random) -> object:
    return rng.choice(_DEEP)


def _bad_value(rng: random.Random) -> object:
    """A hostile JSON value: non-finite, huge, tiny, wrong type, odd unicode, oversized, deep."""
    pick = rng.randrange(22)
    if pick == 0:
        return rng.choice([math.nan, math.inf, -math.inf])
    if pick == 1:
        return rng.choice([2**63, 2**64, -1, -(2**63), 10**30, 10**400, 10**4000])
    if pick == 2:
        return rng.choice([1e308, -1e308, 1e-300, 5e-324, 0.0, -0.0])
    if pick == 3:
        return rng.choice([None, True, False, {}, [], "", [None], {"a": 1}])
    if pick == 4:
        return "".join(chr(rng.choice([0x0, 0x7f, 0xe9, 0x2028, 0xfeff, 0x1f600, 0xd800, 0xdfff, 0x10ffff]))
                       for _ in range(rng.randrange(1, 12)))
    if pick == 5:
        return "x" * rng.choice([65, 1000, 40_000, 70_000])
    if pick == 6:
        return _deep(rng)
    if pick == 7:
        return [rng.uniform(-1e3, 1e3) for _ in range(rng.choice([0, 1, 2, 4, 1000]))]
    if pick == 8:  # a matrix of the wrong shape, not symmetric, not positive definite, singular
        return rng.choice([[[1.0, 2.0], [2.0, 1.0]], [[1, 0, 0], [0, -1, 0], [0, 0, 1]], [[1e-300] * 3] * 3,
                           [[0.0] * 3] * 3, [[1e300, 0, 0], [0, 1e300, 0], [0, 0, 1e300]], [[1.0, 0.5], [0.0, 1.0]],
                           [[1.0, 0.0, 0.0]] * 2])
    if pick == 9:
        return rng.randrange(-(2**70), 2**70)  # distinct values: a refusal must not be keyed by them
    if pick == 10:
        return f"id-{rng.randrange(10**9)}"
    if pick == 11:
        return rng.uniform(-1e18, 1e18)
    return rng.choice([1, 1.5, -1.5, "1", [1.0, 2.0, 3.0], STAMP * 2, STAMP - 10**12, 0, 2**63 - 1,
                       "r1", "r0", "robot", "landmark", "server"]) if pick < 20 else _deep(rng)


def _dict_mutation(rng: random.Random, d: dict) -> object:
    """A template with fields changed, dropped, added, or its kind / schema swapped."""
    d = dict(d)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        how = rng.randrange(8)
        if how <= 2:
            d[rng.choice(sorted(d))] = _bad_value(rng)
        elif how == 3 and d:
            del d[rng.choice(sorted(d))]
        elif how == 4:
            d[rng.choice(["extra", "x" * 5000, "\u00e9\u00e9", "", "seq ", f"f{rng.randrange(10**6)}"])] = 1
        elif how == 5:
            d["kind"] = rng.choice(sorted(codec.KINDS) + ["teleport", "", "x" * 70_000])
        elif how == 6:
            d["schema_version"] = rng.choice([0, 2, "1", 1.0, None, 10**30])
        else:  # not an object any more: nothing further to mutate
            return rng.choice([[d], {"msg": d}, list(d.items()), None, 1, "s"])
    return d


def _encode(rng: random.Random, value: object) -> bytes:
    """JSON text of `value` (NaN/Infinity allowed) as bytes: UTF-8 (a lone surrogate left invalid),
    sometimes UTF-16, with a BOM, or a hostile encoding error left in."""
    try:
        text = json.dumps(value, allow_nan=True, ensure_ascii=rng.random() < 0.5)
    except (RecursionError, ValueError):  # deeper than json.dumps goes, or an int too long to print
        text = "[" * 3000 + "]" * 3000
    pick = rng.randrange(20)
    if pick == 0:
        return text.encode("utf-16", "surrogatepass")
    if pick == 1:
        return b"\xef\xbb\xbf" + text.encode("utf-8", "surrogatepass")
    return text.encode("utf-8", "surrogatepass")


def _byte_mutation(rng: random.Random, raw: bytes) -> bytes:
    """Bit flips, truncation, insertions, splices, nesting and padding of a valid payload's bytes."""
    how = rng.randrange(10)
    b = bytearray(raw)
    if how <= 2:
        for _ in range(rng.randrange(1, 9)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if how == 3:
        return raw[:rng.randrange(len(raw))]
    if how == 4:
        i = rng.randrange(len(b) + 1)
        return bytes(b[:i]) + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16))) + bytes(b[i:])
    if how == 5:
        n = rng.choice([500, 990, 1000, 1023, 1024, 1025, 1100, 20_000])
        opener, closer = rng.choice([(b"[", b"]"), (b'{"a":', b"}")])
        return opener * n + raw + closer * n
    if how == 6:
        num = rng.choice([b"NaN", b"Infinity", b"-Infinity", b"1" * 5000, b"1e999", b"-0", b"1" * 400])
        return raw.replace(b"0.1", num, 1) if b"0.1" in raw else raw.replace(b"1", num, 1)
    if how == 7:
        return raw + rng.choice([b" " * (codec.MAX_MESSAGE_BYTES - len(raw) - 1), b" " * codec.MAX_MESSAGE_BYTES,
                                 raw, b"\x00", b"}"])
    if how == 8:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
    return raw.replace(b'"', b"'", rng.randrange(1, 4))


def payloads(n: int, seed: int = SEED):
    """`n` seeded hostile payloads (with an occasional valid one left as it is)."""
    rng = random.Random(seed)
    raws = [codec.encode(o) for o in VALID]
    for _ in range(n):
        i = rng.randrange(len(TEMPLATES))
        pick = rng.random()
        if pick < 0.5:
            yield _encode(rng, _dict_mutation(rng, TEMPLATES[i]))
        elif pick < 0.98:
            yield _byte_mutation(rng, raws[i])
        else:
            yield raws[i]


@pytest.fixture(scope="module")
def core() -> FusionCore:
    """A core that accepted the valid templates once: the fuzz meets duplicates and the late window."""
    c = FusionCore(GraphConfig(reference_robot="r0"), max_future_s=5.0)
    for o in VALID:
        c.accept(o)
    return c


def test_fuzz_100000_payloads_only_fleetloc_errors_with_bounded_reasons(core):
    now_ns = STAMP + 10**9
    outcomes: Counter[str] = Counter()
    classes: Counter[str] = Counter()
    reasons: set[str] = set()
    escaped: list[tuple[bytes, BaseException]] = []
    longest = 0
    start = time.perf_counter()
    for payload in payloads(N_PAYLOADS):
        outcomes["payloads"] += 1
        try:
            obs = codec.decode(payload)
        except FleetlocError as exc:
            reason = str(exc)
            assert "\n" not in reason and len(reason) <= refusals.REASON_MAX, (payload[:200], reason[:400])
            longest = max(longest, len(reason))
            reasons.add(reason)
            classes[refusals.reason_class(exc)] += 1
            boot_id, seq = refusals.sender_ids(payload)  # the server's error path: must not raise either
            assert boot_id is None or len(boot_id) <= 64
            outcomes["refused by decode"] += 1
            continue
        except BaseException as exc:  # noqa: BLE001 - the finding this test exists for
            escaped.append((payload[:200], exc))
            continue
        verdict = core.admit(obs, now_ns)
        if isinstance(verdict, Refusal):
            bounded = refusals.bound_refusal(verdict)
            assert len(bounded.reason) <= refusals.REASON_MAX
            classes[refusals.reason_class(bounded.reason)] += 1
            outcomes["refused by admission"] += 1
        else:
            assert verdict in ("accept", "duplicate")
            outcomes[verdict] += 1
    elapsed = time.perf_counter() - start
    assert not escaped, f"{len(escaped)} non-FleetlocError exceptions, first: {escaped[0]!r}"
    assert outcomes["payloads"] == N_PAYLOADS
    # every path was met: refusals of both stages, and payloads that still decoded
    assert outcomes["refused by decode"] > N_PAYLOADS // 2, outcomes
    assert outcomes["refused by admission"] > 0 and outcomes["accept"] + outcomes["duplicate"] > 0, outcomes
    # tens of thousands of distinct reasons (they quote the bad values), a few hundred classes (the kinds'
    # fields times their checks): the server's counter keys do not grow with what senders invent
    assert len(reasons) > 10_000, len(reasons)
    assert refusals.OTHER not in classes and len(classes) < 400 < refusals.MAX_REASON_CLASSES, sorted(classes)
    assert all(len(c) <= refusals.CLASS_MAX for c in classes)
    print(f"{N_PAYLOADS} payloads in {elapsed:.1f} s: {dict(outcomes)}; {len(reasons)} distinct reasons in "
          f"{len(classes)} classes; longest reason {longest} characters")


def test_a_deeply_nested_payload_is_refused_as_such_at_any_stack_depth():
    """1000 levels: within orjson's limit, beyond the json module's recursion limit minus the server
    worker's stack; refused with a reason, not a RecursionError (and no sender ids read from it)."""
    payload = b"[" * 1000 + b"]" * 1000

    def at_depth(k: int):
        if k == 0:
            with pytest.raises(FleetlocError) as info:
                codec.decode(payload)
            return info.value
        return at_depth(k - 1)

    for depth in (0, 30, 200):
        exc = at_depth(depth)
        assert refusals.reason_class(exc) in ("payload: nested too deeply", "message: must be a JSON object")
        assert refusals.sender_ids(payload) == (None, None)


def test_a_40kb_bad_value_gives_a_short_reason():
    big = dict(TEMPLATES[2], robot="x" * 40_000)
    with pytest.raises(FleetlocError) as info:
        codec.decode(json.dumps(big).encode())
    assert len(str(info.value)) <= 200 and str(info.value).startswith("robot='xxx")
    assert refusals.reason_class(info.value) == "robot: must match ^[A-Za-z0-9_-]{1,64}$"


def test_the_reason_counter_holds_at_most_its_limit_of_keys():
    c = refusals.ReasonCounter(limit=8)
    for i in range(1000):
        c[f"class {i}"] += 1
    assert len(c) == 8 and c[refusals.OTHER] == 1000 - 7 and sum(c.values()) == 1000
