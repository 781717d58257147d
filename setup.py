"""Build of the optional compiled kernels; everything else is declared in pyproject.toml.

Each kernel's C is generated from its Python code and committed: ``sitl/_native.c`` (the
plant, ``python -m sitl.codegen``), ``sitl/_sensors_native.c`` (the sensor suite, ``python -m
sitl.sensor_kernel``), ``firmware_py/control/_native.c`` (the control law, ``python -m
firmware_py.control.law``), ``firmware_py/estimation/_native.c`` (the estimator, ``python -m
firmware_py.estimation.kernel``) and ``firmware_py/navigation/_native.c`` (the figure-8
reference, ``python -m firmware_py.navigation.kernel``). ``sitl/_link_native.c``, the sim
link's MAVLink framing, is written by hand. Without a C compiler the build skips them and
all run interpreted.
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
        Extension("firmware_py.estimation._native", ["firmware_py/estimation/_native.c"], extra_compile_args=_FLAGS,
                  optional=True),
        Extension("firmware_py.navigation._native", ["firmware_py/navigation/_native.c"], extra_compile_args=_FLAGS,
                  optional=True),
        Extension("sitl._link_native", ["sitl/_link_native.c"], extra_compile_args=_FLAGS, optional=True),
    ]
)
