"""The children of ``mmc-sitl``: one or more vehicle/autopilot pairs, watched and stopped.

``mmc-sitl --count N`` starts N pairs on PX4's multi-instance port scheme: instance
``i`` (the base ``-i`` plus 0 .. N-1) has its sim link on 4560 + i, system id 1 + i, its
offboard API link on 14540 + i and its ground-station link to 14550 (shared, as PX4's
instances share QGroundControl's port). Each pair runs its own lockstep in its own process
group (its vehicle's pid); when one program of a pair ends, its partner gets the time to
notice and end too, then SIGTERM, then SIGKILL, while the other pairs keep flying. A signal
to the launcher stops every pair at once.

Functional core: :func:`instance_args` derives one pair's options from the launcher's;
imperative shell: :class:`Pair` (the two children of one instance) and :func:`supervise`.
"""

from __future__ import annotations

import argparse
import copy
import logging
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from firmware_py.interface.ids import API_PORT, EXIT_ERROR, EXIT_OK, GCS_PORT

__all__ = ["GRACE_S", "Pair", "describe_status", "instance_args", "stop_all", "supervise"]

log = logging.getLogger("mmc-sitl")

#: Seconds between SIGTERM and SIGKILL for a child that does not stop.
GRACE_S = 3.0
_POLL_S = 0.05


def _numbered(path: str, instance: int) -> str:
    """``path`` with ``.i<instance>`` before its suffix (``run.traj`` -> ``run.i3.traj``)."""
    p = Path(path)
    return str(p.with_name(f"{p.stem}.i{instance}{p.suffix}"))


def instance_args(args: argparse.Namespace, k: int) -> argparse.Namespace:
    """The options of pair ``k`` (0 .. count-1) of the launcher's ``args``.

    Instance ``args.instance + k``; API port ``--api-port + k`` if given, else 14540 + i; the
    ground-station port as given (default 14550, shared). With more than one pair, each
    writes its own files: ``--log`` and ``--record`` get ``.i<instance>`` before the suffix
    and ``--log-dir`` a sub-folder ``i<instance>``.
    """
    out = copy.copy(args)
    out.instance = args.instance + k
    out.api_port = (args.api_port + k) if args.api_port is not None else API_PORT + out.instance
    out.gcs_port = args.gcs_port if args.gcs_port is not None else GCS_PORT
    if getattr(args, "count", 1) > 1:
        if args.log:
            out.log = _numbered(args.log, out.instance)
        if getattr(args, "record", None):
            out.record = f"{args.record}.i{out.instance}"
        if getattr(args, "log_dir", None):
            out.log_dir = str(Path(args.log_dir) / f"i{out.instance}")
    return out


def describe_status(code: int) -> str:
    """``exited with status 3`` or ``was killed by SIGKILL`` for a ``Popen.returncode``."""
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with status {code}"


class Pair:
    """The vehicle and autopilot of one instance, and where their ending stands.

    Parameters
    ----------
    instance : int
    children : dict
        ``{"vehicle": Popen, "autopilot": Popen}``.
    patience_s : float
        How long the partner of a program that ended gets to notice and end by itself.
    """

    def __init__(self, instance: int, children: dict[str, subprocess.Popen], patience_s: float) -> None:
        self.instance = instance
        self.children = children
        self.patience_s = patience_s
        self.first: str | None = None  # the program that ended first
        self._stage = 0  # 0 flying, 1 partner's patience, 2 after SIGTERM, 3 after SIGKILL, 4 done
        self._terminated: set[str] = set()  # the programs this launcher sent SIGTERM
        self._deadline = 0.0

    @property
    def done(self) -> bool:
        return self._stage == 4

    def alive(self) -> list[subprocess.Popen]:
        return [p for p in self.children.values() if p.poll() is None]

    def step(self, now: float, label: str) -> None:
        """Advance the pair's ending by the clock ``now`` (never blocks)."""
        if self._stage == 0:
            ended = [name for name, p in self.children.items() if p.poll() is not None]
            if not ended:
                return
            self.first = ended[0]
            log.info("%s%s %s", label, self.first, describe_status(self.children[self.first].returncode))
            self._stage, self._deadline = 1, now + self.patience_s
        alive = self.alive()
        if not alive:
            self._stage = 4
            return
        if now < self._deadline:
            return
        if self._stage == 3:
            for p in alive:
                log.error("%schild %d did not stop", label, p.pid)
            self._stage = 4
            return
        sig = signal.SIGTERM if self._stage == 1 else signal.SIGKILL
        for name, p in self.children.items():
            if p.poll() is None:
                p.send_signal(sig)
                if sig == signal.SIGTERM:
                    self._terminated.add(name)
        self._stage, self._deadline = self._stage + 1, now + GRACE_S

    def failure(self) -> tuple[str, int] | None:
        """The first program (vehicle before autopilot) with a non-zero status, and that status.

        A program this launcher ended with SIGTERM after its partner had ended with status 0
        has not failed: on a loaded machine the interpreter's exit after a completed run can
        outlast the patience, and SIGTERM then ends it before its handler is back.
        """
        clean = self.first is not None and self.children[self.first].returncode == 0
        for name in ("vehicle", "autopilot"):
            code = self.children[name].returncode
            if code == -signal.SIGTERM and clean and name in self._terminated:
                continue
            if code:
                return name, code
        return None


def stop_all(pairs: list[Pair]) -> None:
    """SIGTERM every child still running, SIGKILL after :data:`GRACE_S`; wait for them."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [p for pair in pairs for p in pair.alive()]
        if not alive:
            return
        for p in alive:
            p.send_signal(sig)
        deadline = time.monotonic() + GRACE_S
        while time.monotonic() < deadline and any(p.poll() is None for p in alive):
            time.sleep(_POLL_S)
    for pair in pairs:
        for p in pair.alive():
            log.error("child %d did not stop", p.pid)


def supervise(pairs: list[Pair], stop_requested: Callable[[], int | None]) -> int:
    """Watch the pairs until all have ended or ``stop_requested()`` gives a signal number.

    Returns the launcher's exit status: 0 after a signal or when every program ended with
    0, else the first failing program's status (in instance order; a child killed by a
    signal counts as :data:`EXIT_ERROR`).
    """
    several = len(pairs) > 1
    while stop_requested() is None:
        now = time.monotonic()
        for pair in pairs:
            if not pair.done:
                pair.step(now, f"instance {pair.instance}: " if several else "")
                if pair.done and several:
                    flying = [q.instance for q in pairs if not q.done]
                    log.info("instance %d stopped; still running: %s", pair.instance,
                             ", ".join(map(str, flying)) if flying else "none")
        if all(pair.done for pair in pairs):
            break
        time.sleep(_POLL_S)
    signum = stop_requested()
    if signum is not None:
        log.info("stopping (%s)", signal.Signals(signum).name)
        stop_all(pairs)
        return EXIT_OK
    for pair in pairs:
        failed = pair.failure()
        if failed:
            name, code = failed
            log.error("%s%s %s", f"instance {pair.instance}: " if several else "", name,
                      describe_status(code))
            return code if code > 0 else EXIT_ERROR
    return EXIT_OK
