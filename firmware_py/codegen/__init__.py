"""The kernel code generator: scalar Python traced into C, with generated bindings, and the loading of the builds.

:mod:`.trace` records a kernel's arithmetic and writes it as C; :mod:`.bindings` declares
an extension's Python functions as data and :mod:`.emit` (with :mod:`.shapes` and
:mod:`.chelpers`) writes all their C; :mod:`.native` loads a compiled kernel and refuses a
stale build; :mod:`.rotation` holds the traced rotation and quaternion arithmetic every
kernel shares. ``python -m firmware_py.codegen [--check]`` regenerates (or checks) the C of
every kernel (:func:`generated_extensions`). See docs/codegen.md.
"""

import importlib
import tomllib
from pathlib import Path

from .native import committed_digest, load_native, plain_slotted
from .trace import FLOAT_OPS, TRACE_OPS, Trace, TraceError, Value, float32, trace

_ROOT = Path(__file__).resolve().parents[2]


def generated_extensions(root: Path | None = None) -> list[dict]:
    """The generated extensions declared in the source tree's pyproject.toml (``[[tool.mmc.extensions]]``).

    Each is a dict with ``name`` (the extension), ``source`` (its C file, relative to
    ``root``) and ``generator`` (the module whose ``EXTENSION``, a
    :class:`~.bindings.Extension`, declares it). setup.py builds the same list.

    Raises
    ------
    FileNotFoundError
        Outside a source checkout (an installed package has no pyproject.toml).
    """
    root = _ROOT if root is None else root
    declared = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["mmc"]["extensions"]
    return [e for e in declared if "generator" in e]


def generated_source(generator: str) -> str:
    """The C text the module ``generator`` declares (its ``EXTENSION``), for the current code."""
    return importlib.import_module(generator).EXTENSION.generate_c()


__all__ = ["FLOAT_OPS", "TRACE_OPS", "Trace", "TraceError", "Value", "committed_digest", "float32",
           "generated_extensions", "generated_source", "load_native", "plain_slotted", "trace"]
