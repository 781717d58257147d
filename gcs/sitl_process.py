"""SITL processes for ground-station sessions: one ``mmc-sitl`` per flight, on ports of its own.

:func:`free_instance` picks an instance number whose UDP ports are free on loopback (sim
port 4560 + N, the autopilot's ground-station ports 14580 + N and 18570 + N), so that
several SITLs run side by side; :class:`SitlProcess` starts ``mmc-sitl`` on it with its
API link sent to a socket this process has bound, hands that socket to a
:class:`gcs.connection.Connection` (:meth:`SitlProcess.connection`) that notices at once
when the SITL dies, and stops the launcher and its children for sure (SIGTERM, then
SIGKILL, to both process groups; the children also get SIGTERM if this process dies).

A building block of the paper run and of campaigns of many runs; every socket is on
127.0.0.1.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Sequence

from firmware_py.interface.ids import API_LOCAL_PORT, GCS_LOCAL_PORT, SIM_PORT
from firmware_py.interface.process import child_env, die_with_parent, python_module

from .connection import Connection, GcsError

__all__ = ["SitlProcess", "free_instance", "instance_free", "port_free"]

log = logging.getLogger(__name__)

_LOOPBACK = "127.0.0.1"


def port_free(port: int) -> bool:
    """True if UDP ``port`` can be bound on loopback now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((_LOOPBACK, port))
        except OSError:
            return False
    return True


def instance_free(instance: int) -> bool:
    """True if SITL instance ``instance``'s sim and ground-station ports are free on loopback now."""
    return all(port_free(base + instance) for base in (SIM_PORT, GCS_LOCAL_PORT, API_LOCAL_PORT))


def free_instance(exclude: Sequence[int] = (), rng: random.Random | None = None) -> int:
    """A SITL instance number whose sim and ground-station ports are free on loopback.

    Raises
    ------
    GcsError
        If none is.
    """
    candidates = [i for i in range(10, 254) if i not in set(exclude)]
    (rng or random.Random()).shuffle(candidates)
    for instance in candidates:
        if instance_free(instance):
            return instance
    raise GcsError("no free SITL instance: UDP ports 4570-4813, 14590-14833 and 18580-18823 are all busy")


class SitlProcess:
    """One ``mmc-sitl`` (vehicle + autopilot) started for a ground-station session.

    Binds the session's UDP socket first (any free port), passes it to the SITL as its API
    port, so the vehicle's API link talks to this session only; the QGroundControl link is
    pointed at a second socket of ours that nobody reads. The SITL runs in lockstep at
    ``speedup`` (0: as fast as possible), ends by itself after ``duration_s`` of vehicle
    time, gets SIGTERM if this process dies, and is stopped by :meth:`stop` (SIGTERM, then
    SIGKILL, to the launcher and to its children's process group).

    Parameters
    ----------
    instance : int
        SITL instance (sim port 4560 + N, system id 1 + N).
    options : sequence of str
        More ``mmc-sitl`` options (``--condition``, ``--controller``, ``--sensors``, ...).
    log_path : path-like
        The SITL's stdout and stderr.
    speedup, duration_s : float
    command : sequence of str, optional
        The launcher (default: this Python's ``-m sitl.sitl_main``).
    api_port : int, optional
        Send the API link to this port instead (for a ground station in another process,
        which must bind it); then :meth:`connection` is not available.
    """

    def __init__(self, instance: int, options: Sequence[str] = (), *, log_path: str | Path, speedup: float = 0.0,
                 duration_s: float = 600.0, command: Sequence[str] | None = None,
                 api_port: int | None = None) -> None:
        self.instance = int(instance)
        self.system_id = 1 + self.instance
        self.log_path = Path(log_path)
        self.sock: socket.socket | None = None
        if api_port is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((_LOOPBACK, 0))
            api_port = self.sock.getsockname()[1]
        self.api_port = int(api_port)
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind((_LOOPBACK, 0))
        launcher = list(command) if command is not None else python_module("sitl.sitl_main")
        self.argv = launcher + ["-i", str(self.instance), "--speedup", repr(float(speedup)),
                                "--duration", repr(float(duration_s)), "--api-port", str(self.api_port),
                                "--gcs-port", str(self.sink.getsockname()[1]), *options]
        self._log = open(self.log_path, "wb")
        self.group: int | None = None
        log.info("starting SITL instance %d: %s", self.instance, " ".join(self.argv))
        try:
            self.process = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self._log, env=child_env(),
                                            stderr=subprocess.STDOUT, process_group=0,
                                            preexec_fn=die_with_parent)
        except OSError as exc:
            self._close_files()
            raise GcsError(f"cannot start the SITL ({self.argv[0]}): {exc}") from exc

    def alive(self) -> str | None:
        """None while the SITL runs, else how it ended (for :class:`Connection`'s ``alive``)."""
        code = self.process.poll()
        if code is None:
            return None
        return f"the SITL (instance {self.instance}) exited with status {code}; see {self.log_path}"

    def connection(self, recorder=None, stall_timeout_s: float = 5.0) -> Connection:
        """A session on this SITL's API link (owns the socket from then on)."""
        if self.sock is None:
            raise GcsError("this SITL's API socket is not ours (given api_port, or already in use)")
        conn = Connection(f"udpin:{_LOOPBACK}:{self.api_port}", sock=self.sock, recorder=recorder,
                          target_system=self.system_id, stall_timeout_s=stall_timeout_s, alive=self.alive)
        self.sock = None
        return conn

    def _children_group(self) -> int | None:
        """The process group of the vehicle and autopilot (printed by the launcher)."""
        if self.group is None:
            with contextlib.suppress(OSError):
                for line in self.log_path.read_text(errors="replace").splitlines():
                    if "process group" in line:
                        self.group = int(line.rsplit("process group", 1)[1].split()[0])
                        break
        return self.group

    def kill(self) -> None:
        """SIGKILL the launcher and the vehicle and autopilot at once (fault injection)."""
        group = self._children_group()
        for pgid in (group, self.process.pid):
            if pgid is not None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(pgid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5.0)

    def stop(self, grace_s: float = 5.0) -> int | None:
        """Stop the SITL and its children; returns the launcher's exit status."""
        group = self._children_group()
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.process.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=grace_s)
        if group is not None:
            deadline = time.monotonic() + grace_s
            while time.monotonic() < deadline:
                try:
                    os.killpg(group, 0)
                except (ProcessLookupError, PermissionError):
                    break
                time.sleep(0.05)
            else:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(group, signal.SIGKILL)
        self._close_files()
        return self.process.returncode

    def _close_files(self) -> None:
        for s in (self.sock, self.sink):
            if s is not None:
                s.close()
        self.sock = None
        self.sink = None
        self._log.close()

    def __enter__(self) -> "SitlProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
