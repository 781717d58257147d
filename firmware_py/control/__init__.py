"""Position and attitude control of the moving-mass bi-rotor.

Modules (imported on demand, so that reading the parameter declarations stays cheap):

* :mod:`.params` -- the ``PARAMS`` declarations (LQR weights, tracking-law limits, baseline,
  feasibility margins);
* :mod:`.design` -- the LQR design on the linearised hover model and its report;
* :mod:`.controller` -- :class:`~.controller.Controller`, the tracking law with flatness
  feed-forward;
* :mod:`.law` -- the tracking law's per-step arithmetic as one pure function, compiled into
  ``_native`` (``python -m firmware_py.codegen`` regenerates ``_native.c``);
* :mod:`.allocation` -- thrust and torques to rotor speeds and mass positions;
* :mod:`.baseline` -- :class:`~.baseline.PaperBaselineController`, the paper's controller;
* :mod:`.status` -- what the last step did.
"""

_EXPORTS = {
    "Controller": ".controller",
    "ControllerStatus": ".status",
    "PaperBaselineController": ".baseline",
    "Allocator": ".allocation",
    "DesignError": ".design",
    "DesignReport": ".design",
    "design": ".design",
    "PARAMS": ".params",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
