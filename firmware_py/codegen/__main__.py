"""``python -m firmware_py.codegen [--check]``: regenerate (or check) the C of every kernel."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from . import generated_extensions, generated_source

_ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> int:
    """Write every kernel's generated C, or with ``--check`` report the stale ones (exit 1)."""
    parser = argparse.ArgumentParser(prog="python -m firmware_py.codegen", description=__doc__.split(": ", 1)[1])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a committed file is stale")
    args = parser.parse_args(argv)
    os.environ["MMC_NATIVE"] = "0"  # generate from the Python code alone, whatever is built
    stale = 0
    try:
        extensions = generated_extensions(_ROOT)
    except FileNotFoundError:
        parser.error(f"no pyproject.toml in {_ROOT}: run it in a source checkout")
    for extension in extensions:
        relative = extension["source"]
        path = _ROOT / relative
        text = generated_source(extension["generator"])
        current = path.read_text() if path.exists() else ""
        if current == text:
            print(f"{relative}: up to date")
        elif args.check:
            print(f"{relative}: stale (run python -m firmware_py.codegen)")
            stale += 1
        else:
            path.write_text(text)
            print(f"{relative}: written ({len(text.splitlines())} lines)")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
