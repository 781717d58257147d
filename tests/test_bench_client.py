"""The client benchmark's flight in a short form (bench/client.py; no speed is asserted).

``mmc-sitl --speedup 0`` and a separate client process, as ``python bench/client.py`` runs
them: the pymavlink script parses every message of the API link while it arms, takes off,
hovers one second of vehicle time and lands; the project's own client flies the same. The
benchmark kills what it started in ``finally``; its client has a wall-clock guard.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import client as bench_client  # noqa: E402

pytestmark = pytest.mark.process

#: What the API link streams by default (docs/gcs.md), each of which the flight must have seen.
_STREAMED = {"HEARTBEAT", "SYS_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
             "EXTENDED_SYS_STATE", "COMMAND_ACK"}


def test_the_pymavlink_client_flies_and_reads_every_stream():
    result = bench_client.run_once("pymavlink", hover_s=1.0, sitl_options=[], wall_guard_s=120.0)
    assert result["ok"], result.get("error")
    assert result["vehicle_s"] > 1.0 + 1.0  # take-off, the hover, landing
    assert _STREAMED <= set(result["messages"]), sorted(result["messages"])
    assert result["messages"].get("BAD_DATA", 0) == 0 and result["lost"] >= 0
    assert set(result["cores"]) == {"vehicle", "autopilot", "client"}


def test_the_projects_client_flies_the_same_flight():
    result = bench_client.run_once("gcs", hover_s=1.0, sitl_options=[], wall_guard_s=120.0)
    assert result["ok"], result.get("error")
    assert result["vehicle_s"] > 2.0 and result["messages"]["all"] > 0


def test_every_benchmark_line_names_the_hosts_load_and_speed(monkeypatch):
    import host

    monkeypatch.setattr(host, "reference_loop_s", lambda: 1.234)
    assert host.describe_host().endswith("; reference loop 1.23 s")
    assert host.describe_host(reference=False).startswith("load average ")
    assert "reference" not in host.describe_host(reference=False)
