"""The kernel code generator: scalar Python traced into C, and the loading of the builds.

:mod:`.trace` records a kernel's arithmetic and writes it as C; :mod:`.native` loads a
compiled kernel and refuses a stale build. ``python -m firmware_py.codegen [--check]``
regenerates (or checks) the C of every kernel (:func:`generated_extensions`). See docs/model.md,
"Execution", and docs/architecture.md, "Writing a kernel".
"""

import tomllib
from pathlib import Path

from .native import digest, load_native, plain_slotted, write_or_check
from .trace import FLOAT_OPS, TRACE_OPS, Trace, TraceError, Value, emit_c, float32, module_definition, trace

_ROOT = Path(__file__).resolve().parents[2]


def generated_extensions(root: Path | None = None) -> list[dict]:
    """The generated extensions declared in the source tree's pyproject.toml (``[[tool.mmc.extensions]]``).

    Each is a dict with ``name`` (the extension), ``source`` (its C file, relative to
    ``root``) and ``generator`` (the module whose ``generate_c()`` writes it). setup.py
    builds the same list.

    Raises
    ------
    FileNotFoundError
        Outside a source checkout (an installed package has no pyproject.toml).
    """
    root = _ROOT if root is None else root
    declared = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["mmc"]["extensions"]
    return [e for e in declared if "generator" in e]


__all__ = ["FLOAT_OPS", "TRACE_OPS", "Trace", "TraceError", "Value", "digest", "emit_c", "float32",
           "generated_extensions", "load_native", "module_definition", "plain_slotted", "trace", "write_or_check"]
