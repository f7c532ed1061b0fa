"""fleetloc: one shared GTSAM/iSAM2 pose graph for multi-robot relative localization.

The code lives in the top-level folders estimator/, factors/, transports/, datasets/ and tools/,
mapped into this namespace by pyproject.toml (see docs/architecture.md §2).
"""

__version__ = "0.1.0"
