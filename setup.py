"""Build of the optional compiled kernels; everything else is declared in pyproject.toml.

The extensions are declared once, in pyproject.toml (``[[tool.mmc.extensions]]``): the
generated kernels with the module that generates their C (``python -m firmware_py.codegen``
regenerates them all, ``--check`` checks them), and the sim link's framing, written by hand.
The C is committed. Without a C compiler the build skips them and all run interpreted.
"""

import tomllib
from pathlib import Path

from setuptools import Extension, setup

# No fused multiply-adds: the compiled equations must round exactly like Python's.
_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

_DECLARED = tomllib.loads((Path(__file__).parent / "pyproject.toml").read_text())["tool"]["mmc"]["extensions"]

setup(ext_modules=[Extension(e["name"], [e["source"]], extra_compile_args=_FLAGS, optional=True) for e in _DECLARED])
