"""The one registry of observation kinds: every module of fleetloc.factors that declares a `SPEC`.

Discovery: the registry imports each top-level module of the fleetloc.factors package (pkgutil over
the package's __path__; subpackages such as the perception front-ends are not kinds and are not
imported) other than the infrastructure modules below, and keeps each module attribute `SPEC` that
is a KindSpec. Why a scan and not a hand-written list or import-time registration: a list is the edit
elsewhere that a new kind must not need, and a `register()` call in the kind's module only runs once
something imports that module, which needs the same list. The scan is explicit all the same: a
kind is exactly a module with a SPEC, and `specs()` is what every consumer reads.

Discovery runs once, on the first call (not at import): kind modules import factors.spec, never this
module, so scanning cannot find a half-imported kind. The infrastructure modules are skipped because
they are not kinds and factors.codec reads the registry while it is itself being imported.
"""

from __future__ import annotations

import functools
import importlib
import pkgutil

from fleetloc.factors.base import Observation
from fleetloc.factors.spec import KindSpec

#: modules of fleetloc.factors that are not kinds (a new non-kind module that does not read the
#: registry at import needs no entry: it is imported once and holds no SPEC)
INFRASTRUCTURE = frozenset({"base", "bounds", "codec", "context", "errors", "registry", "spec"})


@functools.cache
def specs() -> tuple[KindSpec, ...]:
    """Every kind's spec, sorted by wire name (an order that does not depend on the file system)."""
    package = importlib.import_module("fleetloc.factors")
    found: dict[str, KindSpec] = {}
    for info in pkgutil.iter_modules(package.__path__):
        if info.ispkg or info.name in INFRASTRUCTURE:
            continue
        spec = getattr(importlib.import_module(f"{package.__name__}.{info.name}"), "SPEC", None)
        if not isinstance(spec, KindSpec):
            continue
        if spec.kind in found:
            raise TypeError(f"kind {spec.kind!r} is declared twice: {found[spec.kind].cls} and {spec.cls}")
        found[spec.kind] = spec
    return tuple(found[k] for k in sorted(found))


@functools.cache
def _by_class() -> dict[type[Observation], KindSpec]:
    return {s.cls: s for s in specs()}


def spec_of(obs: Observation) -> KindSpec:
    """The spec of an observation's kind (by its exact class, one dict lookup: the gate and the EKF
    ask for every measurement); TypeError for a class no module declares."""
    try:
        return _by_class()[type(obs)]
    except KeyError:
        raise TypeError(f"{type(obs).__name__} is not an observation kind (no SPEC declares it)") from None
