"""The package graph is a DAG, gcs -> firmware_py <- sitl, and the light imports stay light (docs/architecture.md)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What the ground station may import from the flight software: the shared contract, the
#: dialect, the mission encoding and pre-flight planner, and the parameter declarations.
GCS_ALLOWED = (
    "firmware_py.interface",
    "firmware_py.mavlink.dialect",
    "firmware_py.mavlink.mission_items",
    "firmware_py.navigation.mission_plan",
    "firmware_py.params",
)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """Every module ``path`` imports, anywhere in it (relative imports resolved), with its line."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    if path.name == "__init__.py":
        package += ".__init__"
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:-node.level]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names = [f"{module}.{a.name}" for a in node.names]
            out += [(node.lineno, n) for n in names]
    return out


def _files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _violations(package: str, forbidden) -> list[str]:
    return [f"{path.relative_to(ROOT)}:{line}: imports {name}"
            for path in _files(package) for line, name in imports_of(path) if forbidden(name)]


def _top(name: str) -> str:
    return name.split(".")[0]


def test_the_flight_software_imports_neither_the_simulator_nor_the_ground_station():
    assert _files("firmware_py")
    assert _violations("firmware_py", lambda name: _top(name) in ("sitl", "gcs")) == []


def test_the_simulator_does_not_import_the_ground_station():
    assert _violations("sitl", lambda name: _top(name) == "gcs") == []


def test_the_ground_station_uses_only_the_contract_of_the_flight_software_and_not_the_plant():
    def forbidden(name: str) -> bool:
        if _top(name) == "sitl":
            return True
        return _top(name) == "firmware_py" and not any(name == a or name.startswith(a + ".") for a in GCS_ALLOWED)

    assert _violations("gcs", forbidden) == []


def test_the_scan_sees_relative_and_nested_imports(tmp_path, monkeypatch):
    """The checks above would fail on a violation (a nested relative import included)."""
    package = tmp_path / "firmware_py" / "control"
    package.mkdir(parents=True)
    (package / "x.py").write_text("def f():\n    from ..interface import messages\n    import sitl.plant\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _violations("firmware_py", lambda name: _top(name) == "sitl") == ["firmware_py/control/x.py:3: imports sitl.plant"]
    assert [n for _, n in imports_of(package / "x.py")] == ["firmware_py.interface.messages", "sitl.plant"]


def _loaded_after(statement: str) -> list[str]:
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.process
@pytest.mark.parametrize("statement", ["import gcs.connection", "import gcs.missions", "import gcs.recorder"])
def test_the_ground_station_client_loads_no_estimator_control_law_or_simulator(statement):
    loaded = _loaded_after(statement)
    heavy = [m for m in loaded if _top(m) == "sitl"
             or m.startswith(("firmware_py.estimation", "firmware_py.control", "firmware_py.commander",
                              "firmware_py.navigation", "firmware_py.autopilot"))]
    assert heavy == []


@pytest.mark.process
def test_the_autopilot_program_loads_no_simulator_module():
    loaded = _loaded_after("import firmware_py.autopilot_main, firmware_py.autopilot, firmware_py.mavlink.service")
    assert [m for m in loaded if _top(m) in ("sitl", "gcs")] == []
