"""State estimation: attitude filter and per-axis position filters fed by the SensorFrame.

See :mod:`firmware_py.estimation.estimator` for the design and docs/sensors-estimation.md
for what was measured; :mod:`firmware_py.estimation.kernel` holds its arithmetic, compiled
into ``_native`` (``python -m firmware_py.codegen`` regenerates ``_native.c``).
The exports are imported on demand (so that running the generator does not import it first).
"""

_EXPORTS = {
    "Estimator": ".estimator",
    "from_truth": ".estimator",
    "EstimatorState": ".state",
}

__all__ = ["Estimator", "EstimatorState", "from_truth"]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
