"""Loading the compiled kernels, and the digest that ties a build to its generated source."""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
from pathlib import Path

__all__ = ["digest", "load_native", "plain_slotted", "write_or_check"]

log = logging.getLogger(__name__)


def digest(text: str) -> str:
    """Short SHA-256 of generated C: compiled into the module, checked against the file at import."""
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def load_native(name: str, source: Path, digest_attr: str, what: str):
    """Import a compiled module, or None (the caller then runs interpreted).

    None when ``MMC_NATIVE=0`` is set, when the module was not built (no C compiler at
    install), or when its ``digest_attr`` does not appear in ``source``, the C file it is
    built from (an old build, e.g. an editable install not reinstalled after regeneration).
    """
    if os.environ.get("MMC_NATIVE", "1") == "0":
        log.info("MMC_NATIVE=0: %s runs interpreted", what)
        return None
    try:
        module = importlib.import_module(name)
    except ImportError:
        log.info("%s is not built (no C compiler at install?): %s runs interpreted", name, what)
        return None
    if source.exists() and getattr(module, digest_attr, "") not in source.read_text():
        log.warning("%s was built from another version of %s: reinstall the package to rebuild it; %s runs "
                    "interpreted meanwhile", name, source.name, what)
        return None
    return module


def write_or_check(path: Path, text: str, argv=None, description: str = "") -> int:
    """Command line of a generator: write ``text`` to ``path``, or with ``--check`` compare (exit 1 if stale)."""
    import argparse

    parser = argparse.ArgumentParser(description=description or f"Regenerate {path.name}.")
    parser.add_argument("--check", action="store_true", help="exit 1 if the committed file is out of date")
    args = parser.parse_args(argv)
    if args.check:
        if (path.read_text() if path.exists() else "") != text:
            print(f"{path} is out of date: regenerate it")
            return 1
        return 0
    path.write_text(text)
    print(f"wrote {path} ({len(text.splitlines())} lines)")
    return 0


def plain_slotted(cls, fields: tuple) -> bool:
    """Whether instances of the dataclass ``cls`` are fully built by storing each field in its slot."""
    return (getattr(cls, "__slots__", None) == fields and not cls.__dataclass_params__.frozen
            and not hasattr(cls, "__post_init__") and type(cls) is type and cls.__new__ is object.__new__)
