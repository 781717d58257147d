"""Build of the optional compiled plant kernel; everything else is declared in pyproject.toml.

``sitl/_native.c`` is generated from the plant's Python equations (``python -m
sitl.codegen``). Without a C compiler the build skips it and the plant runs interpreted.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "sitl._native",
            ["sitl/_native.c"],
            # No fused multiply-adds: the compiled equations must round exactly like Python's.
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        )
    ]
)
