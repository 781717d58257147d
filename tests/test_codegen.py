"""The kernel code generator: generated C up to date, warning-free, tied to its build by its digest."""

from __future__ import annotations

import importlib
import re
import shutil
import subprocess
import sysconfig
from array import array
from pathlib import Path

import pytest

from firmware_py.codegen import bindings as b
from firmware_py.codegen import committed_digest, generated_extensions, generated_source, load_native
from firmware_py.codegen.__main__ import main as codegen_main
from firmware_py.codegen.emit import DIGEST_PLACEHOLDER, source_digest
from firmware_py.control import law
from firmware_py.estimation import kernel as estimator_kernel
from firmware_py.navigation import kernel as navigation_kernel

ROOT = Path(__file__).resolve().parents[1]
EXTENSIONS = generated_extensions(ROOT)
IDS = [e["name"] for e in EXTENSIONS]
# The project's flags (setup.py) and the strict warnings.
FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra", "-Werror"]


def _compiler() -> str | None:
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(compiler) or shutil.which("cc") or shutil.which("gcc")


def test_every_generated_extension_is_declared_with_a_generator():
    assert {e["name"] for e in EXTENSIONS} == {
        "firmware_py.interface._wire_native", "firmware_py.control._native", "firmware_py.estimation._native",
        "firmware_py.navigation._native", "firmware_py._detection_native", "sitl._native", "sitl._sensors_native"}
    for e in EXTENSIONS:
        extension = importlib.import_module(e["generator"]).EXTENSION
        assert extension.module == e["name"] and extension.source == ROOT / e["source"]


@pytest.mark.parametrize("extension", EXTENSIONS, ids=IDS)
def test_committed_c_is_what_the_current_code_generates(extension):
    committed = (ROOT / extension["source"]).read_text()
    assert committed == generated_source(extension["generator"]), \
        f"{extension['source']} is stale: run python -m firmware_py.codegen"


def test_the_command_checks_every_extension(capsys, monkeypatch):
    monkeypatch.setenv("MMC_NATIVE", "0")  # the command sets it for itself; restored after the test
    assert codegen_main(["--check"]) == 0
    assert capsys.readouterr().out.count("up to date") == len(EXTENSIONS)


@pytest.mark.parametrize("extension", EXTENSIONS, ids=IDS)
def test_the_digest_is_the_sha256_of_the_text_and_the_build_carries_it(extension):
    source = ROOT / extension["source"]
    text = source.read_text()
    digest = committed_digest(source)
    assert digest is not None and digest == source_digest(text) and len(digest) == 64
    assert source_digest(text.replace(digest, DIGEST_PLACEHOLDER)) == digest
    assert source_digest(text.replace("Compile without", "Compile with")) != digest
    module = importlib.import_module(extension["generator"])
    if module.NATIVE is not None:
        assert module.NATIVE.source_digest == digest


@pytest.mark.parametrize("extension", EXTENSIONS, ids=IDS)
def test_a_stale_build_is_refused_and_mmc_native_0_forces_the_interpreted_path(extension, tmp_path, monkeypatch,
                                                                               caplog):
    generator = importlib.import_module(extension["generator"])
    if generator.NATIVE is None:
        pytest.skip(f"{extension['name']} is not built here")
    source = ROOT / extension["source"]
    stale = tmp_path / source.name
    stale.write_text(source.read_text().replace(generator.NATIVE.source_digest, DIGEST_PLACEHOLDER))
    ext = generator.EXTENSION
    assert load_native(ext.module, stale, "it", ext.records()) is None
    assert f"another version of {source.name}" in caplog.text
    assert load_native(ext.module, source, "it", ext.records()) is generator.NATIVE
    monkeypatch.setenv("MMC_NATIVE", "0")
    assert ext.load() is None


def _resized_navigation() -> b.Extension:
    """The navigation extension with one more constant (a changed size)."""
    ext = navigation_kernel.EXTENSION
    n = navigation_kernel.N_CONSTS + 1
    kernel = b.Kernel("figure8", lambda v, ops: navigation_kernel.figure8_point(v, v[n], ops), n + 1)
    function = ext.functions[0]._replace(params=(b.Buffer("consts", n), b.Number("t")))
    return ext._replace(kernels=(kernel,), functions=(function,))


def test_a_changed_size_constant_or_binding_changes_the_digest_and_the_old_build_is_refused(tmp_path):
    base = navigation_kernel.EXTENSION.generate_c()
    resized = _resized_navigation().generate_c()
    assert "#define FIGURE8_IN 27" in resized and "#define FIGURE8_IN 26" in base
    digests = {committed_digest_of(base, tmp_path), committed_digest_of(resized, tmp_path)}
    # a changed constant (the accelerometer's limit) and a changed binding (a parameter's name)
    ext = estimator_kernel.EXTENSION
    step = ext.functions[0]
    bounded = step._replace(params=(*step.params[:3], b.Numbers("accel", 3, bound=300.0), step.params[4]))
    renamed = ext.functions[1]._replace(name="output_now", doc="output_now(state) -> tuple")
    for functions in ((bounded, *ext.functions[1:]), (step, renamed, *ext.functions[2:])):
        digests.add(committed_digest_of(ext._replace(functions=functions).generate_c(), tmp_path))
    digests.add(committed_digest_of(ext.generate_c(), tmp_path))
    assert len(digests) == 5
    if navigation_kernel.NATIVE is not None:
        path = tmp_path / "_native.c"
        path.write_text(resized)
        assert load_native(navigation_kernel.EXTENSION.module, path, "it") is None


def committed_digest_of(text: str, tmp_path: Path) -> str:
    path = tmp_path / "x.c"
    path.write_text(text)
    return committed_digest(path)


@pytest.mark.slow
@pytest.mark.parametrize("extension", EXTENSIONS, ids=IDS)
def test_generated_c_compiles_without_warnings(extension, tmp_path):
    compiler = _compiler()
    if compiler is None:
        pytest.skip("no C compiler")
    include = sysconfig.get_paths()["include"]
    out = tmp_path / (Path(extension["source"]).stem + ".so")
    result = subprocess.run([compiler, *FLAGS, "-fPIC", "-shared", f"-I{include}", str(ROOT / extension["source"]),
                             "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert out.exists()


def test_no_c_source_outside_the_generator():
    """The bindings are declared as data; the C is written by firmware_py/codegen alone."""
    pattern = re.compile(r"PyObject\s*\*|Py_buffer|PyErr_|#include <")
    offenders = []
    for package in ("firmware_py", "sitl", "gcs", "bench"):
        for path in (ROOT / package).rglob("*.py"):
            if "codegen" in path.relative_to(ROOT).parts:
                continue
            if pattern.search(path.read_text(encoding="utf-8")):
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []


@pytest.mark.skipif(law.NATIVE is None, reason="firmware_py.control._native is not built here")
def test_generated_argument_checks_name_the_function_and_argument():
    from firmware_py.control.controller import Controller
    from firmware_py.interface.airframe import reference_airframe

    consts, state = Controller(reference_airframe())._consts, law.initial_state()
    inputs = [0.004] + [0.0] * (law.N_INPUTS - 1)
    law.NATIVE.step(consts, state, *inputs)
    with pytest.raises(TypeError, match=r"step\(consts, state, \*inputs\) takes at least 2 arguments \(1 given\)"):
        law.NATIVE.step(consts)
    with pytest.raises(TypeError, match="step: an input must be a number, not str"):
        law.NATIVE.step(consts, state, "x", *inputs[1:])
    with pytest.raises(ValueError, match=f"step needs {law.N_INPUTS} inputs, got {law.N_INPUTS - 1}"):
        law.NATIVE.step(consts, state, *inputs[1:])
    with pytest.raises(ValueError, match=f"step: state must hold {law.N_STATE} doubles, not 3"):
        law.NATIVE.step(consts, array("d", [0.0] * 3), *inputs)
    with pytest.raises(TypeError, match="step: state must be a contiguous writable buffer of doubles, not bytes"):
        law.NATIVE.step(consts, bytes(8 * law.N_STATE), *inputs)
    with pytest.raises(TypeError, match="step: consts must be a contiguous buffer of doubles"):
        law.NATIVE.step(array("f", [0.0] * 2 * law.N_CONSTS), state, *inputs)
    if navigation_kernel.NATIVE is not None:
        with pytest.raises(TypeError, match=r"figure8\(consts, t\) takes 2 arguments \(3 given\)"):
            navigation_kernel.NATIVE.figure8(array("d", [0.0] * navigation_kernel.N_CONSTS), 1.0, 2.0)
        with pytest.raises(TypeError, match="figure8: t must be a number, not NoneType"):
            navigation_kernel.NATIVE.figure8(array("d", [0.0] * navigation_kernel.N_CONSTS), None)


def test_the_generator_refuses_inconsistent_declarations():
    ext = navigation_kernel.EXTENSION
    f = ext.functions[0]
    cases = [
        (f._replace(calls=(b.Call("figure8", (b.Part("consts"),)),)), "are 25 doubles, not 26"),
        (f._replace(calls=(b.Call("figure8", (b.Part("consts"), b.Part("t")),
                                              stores=(("consts", 0, b.Out("figure8", 0, 3)),)),)),
         "not a writable buffer"),
        (f._replace(result=b.Floats(b.Out("figure8", 10, 6))), "beyond 15 values"),
        (f._replace(calls=(b.Call("nothing", ()),)), "no kernel 'nothing'"),
        (f._replace(result=b.Float(b.Part("speed"))), "no parameter 'speed'"),
    ]
    for function, message in cases:
        with pytest.raises((ValueError, TypeError), match=message):
            ext._replace(functions=(function,)).generate_c()


def test_records_need_their_dataclass_fields_in_order():
    from firmware_py.interface.messages import ActuatorCommand

    ext = navigation_kernel.EXTENSION
    fields = {"mass_position_m": b.Floats(b.Out("figure8", 0, 2)),
              "rotor_speed_rad_s": b.Floats(b.Out("figure8", 2, 2))}
    function = ext.functions[0]._replace(result=b.Record(ActuatorCommand, fields))
    with pytest.raises(ValueError, match="needs the fields"):
        ext._replace(functions=(function,)).generate_c()
