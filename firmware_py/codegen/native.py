"""Loading the compiled kernels: the digest that ties a build to its generated source, and record binding."""

from __future__ import annotations

import importlib
import logging
import os
import re
from pathlib import Path

__all__ = ["committed_digest", "load_native", "plain_slotted"]

log = logging.getLogger(__name__)

_DIGEST = re.compile(r'static const char SOURCE_DIGEST\[\] = "([0-9a-f]{64})";')


def committed_digest(source: Path) -> str | None:
    """The digest written in a generated C file (None if it holds none)."""
    found = _DIGEST.search(source.read_text(encoding="utf-8"))
    return found.group(1) if found else None


def load_native(name: str, source: Path, what: str, records=(), version_attr: str | None = None):
    """Import a compiled kernel extension, or None (the caller then runs interpreted).

    None when ``MMC_NATIVE=0`` is set, when the module was not built (no C compiler at
    install), or when its ``source_digest`` is not the digest written in ``source``, the C
    file it is built from (an old build, e.g. an editable install not reinstalled after
    regeneration: any change of the generated text, a constant, a size or a binding, changes
    the digest). ``records`` are the classes its functions build (the extension's
    :meth:`~.bindings.Extension.records`): they are bound, filled slot by slot where
    :func:`plain_slotted` allows it. A hand-written extension names instead the attribute
    ``version_attr`` whose text must appear in its source.
    """
    if os.environ.get("MMC_NATIVE", "1") == "0":
        log.info("MMC_NATIVE=0: %s runs interpreted", what)
        return None
    try:
        module = importlib.import_module(name)
    except ImportError:
        log.info("%s is not built (no C compiler at install?): %s runs interpreted", name, what)
        return None
    if version_attr is not None:
        stale = source.exists() and getattr(module, version_attr, "") not in source.read_text(encoding="utf-8")
    else:
        stale = source.exists() and getattr(module, "source_digest", None) != committed_digest(source)
    if stale:
        log.warning("%s was built from another version of %s: reinstall the package to rebuild it; %s runs "
                    "interpreted meanwhile", name, source.name, what)
        return None
    if records:
        from .bindings import record_fields

        direct = module.bind(*(x for cls in records for x in (cls, plain_slotted(cls, record_fields(cls)))))
        for cls, filled in zip(records, direct):
            if not filled:
                log.info("%s is not a plain slotted dataclass: %s calls the class", cls.__name__, name)
    return module


def plain_slotted(cls, fields: tuple) -> bool:
    """Whether instances of the dataclass ``cls`` are fully built by storing each field in its slot."""
    return (getattr(cls, "__slots__", None) == fields and not cls.__dataclass_params__.frozen
            and not hasattr(cls, "__post_init__") and type(cls) is type and cls.__new__ is object.__new__)
