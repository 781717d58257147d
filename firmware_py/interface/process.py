"""What the programs share at their edges: command-line types and options, signals, CPUs, children.

:func:`python_module` and :func:`child_env` start a child Python on the launcher's own
packages; :func:`die_with_parent` makes a child end with its launcher (Linux).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import math
import os
import signal
import sys
from pathlib import Path
from typing import Iterable

from .geodesy import Home
from .transport import LinkError

__all__ = [
    "SPIN_AUTO_S", "StopRequested", "add_link_options", "add_lockstep_options", "add_scenario_options", "child_env",
    "die_with_parent", "format_spin", "install_stop_handlers", "nonnegative_float", "parse_cpus", "parse_home",
    "parse_spin", "pin_cpus", "positive_float", "python_module", "scenario_conflicts", "write_stats",
]

log = logging.getLogger(__name__)


def parse_home(spec: str) -> Home:
    """``"lat,lon,alt"`` (degrees, degrees, metres AMSL) as a :class:`Home`."""
    try:
        lat, lon, alt = (float(v) for v in spec.split(","))
    except ValueError:
        raise ValueError(f"home must be 'lat,lon,alt', got {spec!r}") from None
    return Home(lat, lon, alt)


def positive_float(text: str) -> float:
    """argparse type: a finite positive number."""
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def parse_cpus(text: str) -> frozenset[int]:
    """argparse type: a CPU list such as ``0``, ``0,1`` or ``0-3`` (as ``taskset -c`` takes it)."""
    cpus = set()
    try:
        for part in text.split(","):
            first, _, last = part.partition("-")
            low, high = int(first), int(last or first)
            if not 0 <= low <= high:
                raise ValueError
            cpus.update(range(low, high + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a CPU list such as 0, 0,1 or 0-3, got {text!r}") from None
    return frozenset(cpus)


#: ``mmc-sitl --cpu``'s default: both programs of a pair on one CPU, picked by the instance.
CPU_PAIR = "pair"
#: ``mmc-sitl --cpu any``: the scheduler places the two programs.
CPU_ANY = "any"
#: ``mmc-sitl --cpu auto`` (the default): at ``--speedup 0`` with one pair and two CPUs or more, the
#: pair's CPU to start, and a CPU each with a busy-poll tried in timed trials (``--cpu-adapt``);
#: otherwise :data:`CPU_PAIR`.
CPU_AUTO = "auto"


def parse_placement(text: str) -> frozenset[int] | str:
    """argparse type of ``mmc-sitl --cpu``: :data:`CPU_AUTO`, :data:`CPU_PAIR`, :data:`CPU_ANY` or a CPU list
    (:func:`parse_cpus`)."""
    word = text.strip().lower()
    if word in (CPU_AUTO, CPU_PAIR, CPU_ANY):
        return word
    try:
        return parse_cpus(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be {CPU_AUTO}, {CPU_PAIR}, {CPU_ANY} or a CPU list such as 0, 0,1 or 0-3, "
                                         f"got {text!r}") from None


def pair_cpu(instance: int) -> int:
    """The CPU of instance ``instance``'s pair under ``--cpu pair``: the allowed CPUs from the last, in turn
    (instance 0 on the last: the first ones take most interrupts and other work)."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        allowed = [0]
    return allowed[(len(allowed) - 1 - instance) % len(allowed)]


def pin_cpus(cpus: Iterable[int] | None) -> None:
    """Restrict this process to ``cpus`` (None: leave the placement to the scheduler).

    The lockstep hands over twice per frame; within one CPU a hand-over is a context
    switch, across two it is the wake-up of an idle virtual CPU, which on the project's
    VMs goes through the host (200-240 µs per round trip while the host is busy, against 23
    within a CPU): ``mmc-sitl`` pins each pair to one CPU of its own by default (:func:`pair_cpu`).

    Raises
    ------
    LinkError
        If the CPUs do not exist, are not allowed to this process or the platform cannot pin.
    """
    if cpus is None:
        return
    wanted = sorted(cpus)
    try:
        os.sched_setaffinity(0, wanted)
    except (OSError, ValueError, AttributeError) as exc:
        raise LinkError(f"cannot pin to CPU {','.join(map(str, wanted))}: {getattr(exc, 'strerror', None) or exc}"
                        f" (CPUs allowed: {_allowed_cpus()})") from exc
    log.debug("pinned to CPU %s", ",".join(map(str, wanted)))


#: The busy-poll of ``--spin auto`` (the default): longer than a lockstep round trip at
#: ``--speedup 0`` (about 100 µs), short against a 4 ms frame.
SPIN_AUTO_S = 0.0002


def parse_spin(text: str) -> tuple[float, bool]:
    """argparse type of ``--spin``: ``auto`` or seconds >= 0, as ``(seconds, adaptive)``.

    ``auto`` busy-polls :data:`SPIN_AUTO_S` while the peer answers within it and a core is
    free (see :class:`DatagramEndpoint`); seconds busy-poll that long before every blocking receive.
    """
    if text.strip().lower() == "auto":
        return SPIN_AUTO_S, True
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise argparse.ArgumentTypeError(f"must be 'auto' or seconds within [0, 1], got {text!r}")
    return value, False


def format_spin(spin: tuple[float, bool]) -> str:
    """The ``--spin`` text of a :func:`parse_spin` value."""
    return "auto" if spin[1] else repr(spin[0])


def _allowed_cpus() -> str:
    try:
        return ",".join(map(str, sorted(os.sched_getaffinity(0))))
    except (OSError, AttributeError):
        return "unknown"


#: The options of the lockstep between vehicle and autopilot, declared once for the two
#: programs and for the launcher that passes them on (``mmc-sitl``): name, argparse
#: keywords, and the help as each program says it and as the launcher says it.
_LOCKSTEP_OPTIONS = (
    ("--peer-timeout", {"type": positive_float, "default": 1.5},
     "wall-clock seconds without the peer before giving up with an error (default 1.5)",
     "wall-clock seconds without the peer before either program gives up"),
    ("--start-timeout", {"type": positive_float, "default": 30.0},
     "wall-clock seconds to wait for the peer to appear",
     "wall-clock seconds the programs wait for each other at start"),
    ("--spin", {"type": parse_spin, "default": (SPIN_AUTO_S, True), "metavar": "auto|S"},
     ("busy-poll the socket before blocking: auto (default: 0.2 ms while the peer answers within it, as at "
      "--speedup 0, and a core is free), S seconds before every receive, 0 never"),
     ("busy-poll of each program's socket before blocking: auto (default: 0.2 ms while the peer answers within "
      "it, as at --speedup 0, and a core is free), S seconds before every receive, 0 never")),
    ("--cpu", {"type": parse_cpus},
     ("pin the program to these CPUs, e.g. 0 (give both programs the same ones: a hand-over between two CPUs "
      "costs a wake-up; default: the scheduler places them)"),
     ("where the two programs run: auto (default: as pair, and at --speedup 0 with one pair and two CPUs or "
      "more the vehicle and the autopilot on a CPU each, both busy-polling, tried from time to time and kept "
      "while faster), pair (both on one CPU, the last allowed one for instance 0, the one before for "
      "instance 1, ...: a hand-over within a CPU is a context switch, between two it wakes an idle CPU, which "
      "on virtual machines can take ten times longer; the other CPUs stay free for clients), any (the "
      "scheduler places them), or CPUs to pin both to, e.g. 0")),
)


def add_lockstep_options(parser: argparse.ArgumentParser, *, launcher: bool = False) -> None:
    """``--peer-timeout``, ``--start-timeout``, ``--spin`` and ``--cpu``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    launcher : bool
        Word the help for ``mmc-sitl``, which passes the options on to both programs.
    """
    for name, keywords, program_help, launcher_help in _LOCKSTEP_OPTIONS:
        if launcher and name == "--cpu":
            keywords = {"type": parse_placement, "default": CPU_AUTO, "metavar": "auto|pair|any|LIST"}
        parser.add_argument(name, **keywords, help=launcher_help if launcher else program_help)


def add_link_options(parser: argparse.ArgumentParser) -> None:
    """Sim-link options shared by ``mmc-vehicle`` and ``mmc-autopilot``."""
    parser.add_argument("-i", "--instance", type=int, default=0,
                        help="instance N: sim port 4560+N, system id 1+N")
    add_lockstep_options(parser)
    parser.add_argument("--cpu-adapt", type=_adapt, metavar="P,V,A",
                        help="start on CPU P (give the other program the same option) and try, in timed trials, "
                             "the vehicle on CPU V and the autopilot on CPU A with a busy-poll; keep the faster "
                             "(mmc-sitl --cpu auto; docs/protocol.md)")
    parser.add_argument("--stats-json", help="write the link counters and the outcome to this JSON file at exit")
    parser.add_argument("--test-drop-rate", type=float, default=0.0,
                        help="TEST ONLY: drop this fraction of outgoing sim-link datagrams")
    parser.add_argument("--test-drop-seed", type=int, default=1, help="TEST ONLY: seed of the dropped datagrams")


def _adapt(text: str) -> tuple[int, int, int]:
    """argparse type of ``--cpu-adapt`` (:func:`firmware_py.interface.placement.parse_adapt`)."""
    from .placement import parse_adapt

    try:
        return parse_adapt(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def adaptive_placement(args: argparse.Namespace, role: int, endpoint):
    """The :class:`~firmware_py.interface.placement.AdaptivePlacement` of ``--cpu-adapt`` for the program
    of ``role`` (0 the vehicle, 1 the autopilot) whose busy-poll ``endpoint.set_spin`` sets, or
    None; it moves the program to the pair's CPU at once.

    Raises
    ------
    LinkError
        If ``--cpu`` is given too, or a CPU is not allowed to this process.
    """
    if getattr(args, "cpu_adapt", None) is None:
        return None
    from .placement import AdaptivePlacement

    if args.cpu is not None:
        raise LinkError("--cpu-adapt places the program itself: it does not go with --cpu")
    pair, vehicle, autopilot = args.cpu_adapt
    allowed = set(os.sched_getaffinity(0))
    if not {pair, vehicle, autopilot} <= allowed:
        raise LinkError(f"--cpu-adapt {pair},{vehicle},{autopilot}: CPUs allowed here are {_allowed_cpus()}")
    return AdaptivePlacement(role, pair, (vehicle, autopilot), endpoint.set_spin, pin=pin_cpus)


def add_scenario_options(parser: argparse.ArgumentParser, *, launcher: bool = False) -> None:
    """``--scenario FILE`` and ``--record``, shared by ``mmc-vehicle``, ``mmc-autopilot`` and ``mmc-sitl``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    launcher : bool
        Word the help for ``mmc-sitl``, which gives both programs the scenario and each its
        half of the record.
    """
    parser.add_argument("--scenario", metavar="FILE",
                        help="fly this scenario (a JSON run description, firmware_py/interface/scenario.py): it "
                             "describes the airframe, conditions, wind, seed, sensors, controller and the flight, "
                             "which ends the run")
    parser.add_argument("--record", metavar="PREFIX" if launcher else "FILE",
                        help="with --scenario: write the flight record as PREFIX.vehicle.rec and "
                             "PREFIX.autopilot.rec" if launcher else
                             "with --scenario: write this program's half of the flight record to FILE")


def scenario_conflicts(args: argparse.Namespace, options: dict[str, object]) -> str | None:
    """The complaint about options that a scenario describes itself, if any was given with ``--scenario``.

    ``options`` maps an option (``"--airframe"``) to its default (given: it differs).
    """
    if not getattr(args, "scenario", None):
        return "--record needs --scenario" if getattr(args, "record", None) else None
    given = [name for name, default in options.items()
             if getattr(args, name.lstrip("-").replace("-", "_"), default) != default]
    if given:
        return f"--scenario describes the run: drop {', '.join(given)}"
    return None


def write_stats(path: str | None, payload: dict) -> None:
    """Write the outcome of a run as JSON (no-op without a path)."""
    if path:
        try:
            Path(path).write_text(json.dumps(payload, indent=1, sort_keys=True), encoding="utf-8")
        except OSError as exc:
            log.error("cannot write %s: %s", path, exc)


class StopRequested(Exception):
    """SIGTERM or SIGINT asked the program to stop (raised in the main thread)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def install_stop_handlers() -> None:
    """Make SIGTERM and SIGINT raise :class:`StopRequested` in the main thread."""
    def handler(signum, _frame):
        raise StopRequested(signum)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)



def python_module(module: str) -> list[str]:
    """Command line that runs ``module`` in a child Python (with :func:`child_env`).

    ``-P``: the child does not put its working directory first on its path, so a source
    tree that happens to be the working directory (without the compiled kernels) is not
    imported in place of the launcher's package.
    """
    return [sys.executable, "-P", "-m", module]


def child_env() -> dict[str, str]:
    """This environment, with the folder the launcher's packages came from first on PYTHONPATH.

    A child then runs the same code as its launcher: the installed package, an editable
    install, or a source tree run without installing.
    """
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *(p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p)])
    return env


def die_with_parent() -> None:
    """In a child before exec: get SIGTERM when the launcher dies (Linux; elsewhere nothing)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
