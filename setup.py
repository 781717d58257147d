"""Build of the optional compiled kernels; everything else is declared in pyproject.toml.

``sitl/_native.c`` (the plant) and ``firmware_py/control/_native.c`` (the control law) are
generated from their Python equations (``python -m sitl.codegen``, ``python -m
firmware_py.control.law``). Without a C compiler the build skips them and both run
interpreted.
"""

from setuptools import Extension, setup

# No fused multiply-adds: the compiled equations must round exactly like Python's.
_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

setup(
    ext_modules=[
        Extension("sitl._native", ["sitl/_native.c"], extra_compile_args=_FLAGS, optional=True),
        Extension("sitl._sensors_native", ["sitl/_sensors_native.c"], extra_compile_args=_FLAGS, optional=True),
        Extension("firmware_py.control._native", ["firmware_py/control/_native.c"], extra_compile_args=_FLAGS,
                  optional=True),
    ]
)
