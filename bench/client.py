"""Lockstep speed with a client attached: ``python bench/client.py`` (results in docs/performance.md).

Starts ``mmc-sitl --speedup 0`` on a free instance and, as a separate process, the client
flight of ``bench/client_flight.py`` on its API link (14540 + N): arm, take-off, a hover of
``--hover`` seconds of vehicle time, landing, every message read. The real-time factor is the
client's: vehicle time over wall time from the arm command to the disarm. Meanwhile the CPU
time of the vehicle, the autopilot and the client is sampled from /proc, so that the table
shows where the two cores go (CPU seconds per wall second of the flight: 1.0 is one core),
and the CPU milliseconds per vehicle second of each, user and system (the figure that stays
comparable on a shared machine).

``--clients pymavlink,mavsdk,gcs`` picks the clients, ``--repeat`` the runs of each (the
median is shown), ``--sitl`` passes options on to ``mmc-sitl`` (e.g. ``--sitl=--spin=0``),
``--profile DIR`` records a py-spy flame graph of each process of one run (py-spy must be
installed; not a dependency of the project).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_py.interface.process import child_env, python_module
from gcs.sitl_process import free_instance
from host import describe_host

PY = sys.executable
_TICKS = os.sysconf("SC_CLK_TCK")
_PIDS = re.compile(r"vehicle pid (\d+), autopilot pid (\d+)")


def free_port() -> int:
    """A loopback UDP port free a moment ago (the client binds it: ``udpin``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _py_spy() -> str:
    beside = Path(PY).with_name("py-spy")
    return str(beside) if beside.exists() else "py-spy"


def cpu_s(pid: int) -> tuple[float, float] | None:
    """User and system CPU seconds of process ``pid`` (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) / _TICKS, int(fields[12]) / _TICKS


def _children(launcher: subprocess.Popen, out_path: Path, timeout_s: float = 10.0) -> tuple[int, int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = _PIDS.search(out_path.read_text(errors="replace"))
        if found:
            return int(found.group(1)), int(found.group(2))
        if launcher.poll() is not None:
            break
        time.sleep(0.02)
    raise RuntimeError(f"mmc-sitl did not report its children:\n{out_path.read_text(errors='replace')}")


def run_once(client: str, hover_s: float, sitl_options: list[str], profile: Path | None = None,
             wall_guard_s: float = 300.0) -> dict:
    """One SITL and one client flight; the client's result plus the CPU use of the three processes."""
    instance, port = free_instance(), free_port()
    with tempfile.TemporaryDirectory() as tmp:
        out_path, result_path = Path(tmp) / "sitl.out", Path(tmp) / "client.json"
        with open(out_path, "wb") as out:
            launcher = subprocess.Popen([*python_module("sitl.sitl_main"), "-i", str(instance), "--speedup", "0",
                                         "--api-port", str(port), *sitl_options], stdout=out, stderr=subprocess.STDOUT, env=child_env(),
                                        start_new_session=True)
        pilot = None
        try:
            vehicle, autopilot = _children(launcher, out_path)
            pilot = subprocess.Popen([PY, str(ROOT / "bench" / "client_flight.py"), "--client", client, "--port",
                                      str(port), "--hover", repr(hover_s), "--json", str(result_path),
                                      "--wall-guard", repr(wall_guard_s)], cwd=ROOT, env=child_env(),
                                     start_new_session=True)
            pids = {"vehicle": vehicle, "autopilot": autopilot, "client": pilot.pid}
            spies = []
            if profile is not None:
                profile.mkdir(parents=True, exist_ok=True)
                for name, pid in pids.items():
                    spies.append(subprocess.Popen([_py_spy(), "record", "--pid", str(pid), "--rate", "250",
                                                   "--nonblocking", "--format", "raw",
                                                   "-o", str(profile / f"{client}-{name}.txt")],
                                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            samples = []
            while pilot.poll() is None:
                if launcher.poll() is not None:  # the SITL is gone: the client would only wait out its guard
                    raise RuntimeError(f"mmc-sitl exited with status {launcher.returncode} during the flight:\n"
                                       + out_path.read_text(errors="replace")[-2000:])
                samples.append((time.time(), {name: cpu_s(pid) for name, pid in pids.items()}))
                time.sleep(0.05)
            for spy in spies:
                spy.send_signal(signal.SIGINT)
            for spy in spies:
                spy.wait(30)
            result = json.loads(result_path.read_text())
        finally:
            for p in (pilot, launcher):
                if p is not None and p.poll() is None:
                    os.killpg(p.pid, signal.SIGINT if p is launcher else signal.SIGKILL)
            try:
                launcher.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(launcher.pid, signal.SIGKILL)
                launcher.wait(5)
    if result.get("ok"):
        window = [(t, c) for t, c in samples if result["wall_start"] <= t <= result["wall_start"] + result["wall_s"]]
        if len(window) >= 2:
            (t0, c0), (t1, c1) = window[0], window[-1]
            result["cores"], result["cpu_ms_per_vehicle_s"] = {}, {}
            for name in c0:
                if c0[name] is None or c1[name] is None:
                    continue
                user, system = c1[name][0] - c0[name][0], c1[name][1] - c0[name][1]
                result["cores"][name] = (user + system) / (t1 - t0)
                scale = 1e3 * result["wall_s"] / (t1 - t0) / result["vehicle_s"]
                result["cpu_ms_per_vehicle_s"][name] = {"user": user * scale, "system": system * scale}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="pymavlink,mavsdk,gcs", help="comma-separated clients to fly")
    parser.add_argument("--hover", type=float, default=30.0, help="hover, s of vehicle time")
    parser.add_argument("--repeat", type=int, default=3, help="runs per client (the median is shown)")
    parser.add_argument("--sitl", default="", help="more mmc-sitl options, one string (e.g. '--spin 0')")
    parser.add_argument("--profile", type=Path, help="py-spy recordings of the first run of each client here")
    parser.add_argument("--json", type=Path, help="also write every run's result here")
    args = parser.parse_args(argv)
    options = shlex.split(args.sitl)
    print(f"client benchmark: mmc-sitl --speedup 0 {args.sitl}; take-off, {args.hover:g} s hover, landing; "
          f"{describe_host()}", flush=True)
    everything = {}
    for client in args.clients.split(","):
        runs = []
        for k in range(args.repeat):
            runs.append(run_once(client, args.hover, options, args.profile if k == 0 else None))
        everything[client] = runs
        good = sorted((r for r in runs if r.get("ok")), key=lambda r: r["rtf"])
        failed = [r.get("error", "?") for r in runs if not r.get("ok")]
        if not good:
            print(f"[{client}] every run failed: {failed}")
            continue
        mid = good[len(good) // 2]
        cores = mid.get("cores", {})
        per_s = sum(mid["messages"].values()) / mid["vehicle_s"] if mid["messages"] else float("nan")
        print(f"[{client}] {mid['rtf']:.1f}x real time (median of {len(good)}: "
              f"{', '.join(format(r['rtf'], '.1f') for r in good)}); flight {mid['vehicle_s']:.1f} s vehicle in "
              f"{mid['wall_s']:.2f} s wall; {per_s:.0f} messages per vehicle second; cores used: "
              + ", ".join(f"{n} {v:.2f}" for n, v in cores.items() if v is not None)
              + "; CPU ms per vehicle second (user+system): "
              + ", ".join(f"{n} {c['user']:.1f}+{c['system']:.1f}" for n, c in mid.get("cpu_ms_per_vehicle_s",
                                                                                     {}).items())
              + (f"; {mid['lost']} frames lost" if "lost" in mid else "")
              + (f"; failed: {failed}" if failed else ""), flush=True)
    print(f"at the end: {describe_host()}")
    if args.json:
        args.json.write_text(json.dumps(everything, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
